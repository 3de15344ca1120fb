//! The simulated robot's LeRobot dataset layout, shared by `pi0 collect` and `pi0 dagger`.

use low_level::lerobot::dataset::DatasetSpec;

/// UR5e-in-sim frames at the control rate, `cameras` at `image_size`, the six joints and the
/// gripper as state and action; `expert_horizon` > 0 for relabelled (DAgger) datasets.
pub fn dataset_spec(image_size: u32, expert_horizon: usize, cameras: &[String]) -> DatasetSpec {
    let joints = action_names();
    DatasetSpec {
        robot_type: "ur5e_sim".into(),
        fps: sim::CONTROL_HZ as u32,
        cameras: cameras.to_vec(),
        image_size: (image_size, image_size),
        state_names: joints.clone(),
        action_names: joints,
        expert_horizon,
        video: None,
    }
}

/// The `--cameras` value of the commands that record: the default pair, as every dataset and
/// checkpoint before `base_1_rgb` has them.
pub const DEFAULT_CAMERAS: &str = "base_0_rgb,wrist_0_rgb";

/// A `--cameras` list checked against the scene's: at least one, each once, each the scene's.
pub fn cameras(list: &[String]) -> anyhow::Result<Vec<String>> {
    anyhow::ensure!(!list.is_empty(), "--cameras names no camera");
    for (i, c) in list.iter().enumerate() {
        anyhow::ensure!(
            sim::scene::ALL_CAMERAS.contains(&c.as_str()),
            "--cameras: {c:?} is not a camera of the scene ({})",
            sim::scene::ALL_CAMERAS.join(", ")
        );
        anyhow::ensure!(!list[..i].contains(c), "--cameras names {c:?} twice");
    }
    Ok(list.to_vec())
}

/// The six joints and the gripper: the names of the state's and the action's dims.
pub fn action_names() -> Vec<String> {
    sim::scene::ARM_JOINTS
        .iter()
        .map(|(n, _)| n.to_string())
        .chain(["gripper".to_string()])
        .collect()
}
