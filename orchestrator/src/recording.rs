//! The simulated robot's LeRobot dataset layout, shared by `pi0 collect` and `pi0 dagger`.

use low_level::lerobot::dataset::DatasetSpec;

/// UR5e-in-sim frames at the control rate, both cameras at `image_size`, the six joints and the
/// gripper as state and action; `expert_horizon` > 0 for relabelled (DAgger) datasets.
pub fn dataset_spec(image_size: u32, expert_horizon: usize) -> DatasetSpec {
    let joints = action_names();
    DatasetSpec {
        robot_type: "ur5e_sim".into(),
        fps: sim::CONTROL_HZ as u32,
        cameras: sim::scene::CAMERAS.iter().map(|c| c.to_string()).collect(),
        image_size: (image_size, image_size),
        state_names: joints.clone(),
        action_names: joints,
        expert_horizon,
        video: None,
    }
}

/// The six joints and the gripper: the names of the state's and the action's dims.
pub fn action_names() -> Vec<String> {
    sim::scene::ARM_JOINTS
        .iter()
        .map(|(n, _)| n.to_string())
        .chain(["gripper".to_string()])
        .collect()
}
