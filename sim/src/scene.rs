//! The MJCF of the tabletop world, written per layout: a table, a 6-joint arm modelled on the
//! UR5e with a parallel-jaw gripper, the paper's two cameras, receptacles and the layout's
//! objects. Render settings are the fast ones (no shadows, no multisampling, no reflectance):
//! Mesa's software renderer is ~10x slower with MuJoCo's defaults.

use std::fmt::Write;

use crate::objects::{ReceptacleKind, Shape};
use crate::task::{Layout, SUPPLY_FLOOR};

/// The arm's joints, base to tool, with the UR5e's limits (rad).
pub const ARM_JOINTS: [(&str, f64); 6] = [
    ("shoulder_pan", std::f64::consts::TAU),
    ("shoulder_lift", std::f64::consts::TAU),
    ("elbow", std::f64::consts::PI),
    ("wrist_1", std::f64::consts::TAU),
    ("wrist_2", std::f64::consts::TAU),
    ("wrist_3", std::f64::consts::TAU),
];
/// The UR5e's joint speed limit (rad/s); the expert keeps its trajectories under it.
pub const ARM_MAX_VELOCITY: f64 = std::f64::consts::PI;
/// Start pose: gripper above the middle of the table, pointing down.
pub const HOME: [f64; 6] = [0.0, 1.35, -1.95, -0.9708, 0.0, 0.0];
/// Travel of each finger's slide joint from open (0) to closed.
pub const FINGER_TRAVEL: f64 = 0.055;
/// Physics step (s); a control tick at 20 Hz is `world::SUBSTEPS` of them.
pub const PHYSICS_DT: f64 = 0.002;
/// The offscreen buffer is square, sized to the largest camera image we render (π0's 224).
pub const MAX_IMAGE_SIZE: u32 = 224;
/// The cameras an observation holds by default: the paper's base and wrist views, as every
/// dataset and checkpoint made before [`TABLE_CAMERA`] has them.
pub const CAMERAS: [&str; 2] = ["base_0_rgb", "wrist_0_rgb"];
/// A second base camera framed on the table's working area (openpi's naming: the next index of
/// a base view). The first one sees about as much floor, wall and pedestal as table, and the
/// arm hides its near edge; this one looks back at the arm from across the table.
pub const TABLE_CAMERA: &str = "base_1_rgb";
/// Every camera of the scene, by name; observations may hold any subset.
pub const ALL_CAMERAS: [&str; 3] = [CAMERAS[0], CAMERAS[1], TABLE_CAMERA];
/// Body and site names the world looks up.
pub const GRASP_SITE: &str = "grasp";
pub const FINGER_GEOMS: [&str; 2] = ["finger_left_pad", "finger_right_pad"];

/// The complete scene for one layout.
pub fn mjcf(layout: &Layout) -> String {
    let mut x = String::with_capacity(16 * 1024);
    let _ = write!(
        x,
        r#"<mujoco model="pi0_tabletop_{task}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{dt}" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    <global offwidth="{buf}" offheight="{buf}"/>
    <quality shadowsize="0" offsamples="0"/>
    <headlight ambient="0.35 0.35 0.35" diffuse="0.45 0.45 0.45" specular="0 0 0"/>
    <map znear="0.01"/>
  </visual>
  <default>
    <geom solref="0.004 1" solimp="0.95 0.99 0.001"/>
    <default class="arm">
      <joint armature="0.1" damping="2" frictionloss="0.1"/>
      <geom type="capsule" rgba="0.62 0.66 0.70 1" contype="0" conaffinity="0" group="1"/>
      <position kp="1500" kv="120" forcerange="-150 150"/>
    </default>
    <default class="finger">
      <joint type="slide" damping="5" armature="0.01" range="0 {travel}"/>
      <geom type="box" rgba="0.15 0.15 0.17 1" friction="1.5 0.05 0.001" condim="6" group="1"/>
      <position kp="400" kv="20" forcerange="-25 25" ctrlrange="0 {travel}"/>
    </default>
    <default class="object">
      <geom friction="1.2 0.01 0.0001" condim="4" group="1"/>
    </default>
    <default class="fixture">
      <geom type="box" group="1"/>
    </default>
  </default>
  <worldbody>
    <light pos="0.2 0.2 1.6" dir="-0.1 0.2 -1" diffuse="0.55 0.55 0.55" castshadow="false"/>
    <geom name="floor" type="plane" pos="0 0 -0.75" size="3 3 0.1" rgba="0.32 0.33 0.36 1"/>
    <geom name="back_wall" type="box" pos="0 1.6 0.2" size="3 0.02 1.2" rgba="0.78 0.78 0.74 1"/>
    <body name="table" pos="0 0.50 0">
      <geom name="table_top" class="fixture" pos="0 0 -0.02" size="0.62 0.42 0.02" rgba="0.66 0.56 0.44 1"/>
      <geom class="fixture" pos="0 0 -0.39" size="0.05 0.05 0.35" rgba="0.3 0.3 0.3 1"/>
    </body>
    <geom name="pedestal" class="fixture" pos="0 0 -0.38" size="0.09 0.09 0.37" rgba="0.25 0.25 0.27 1"/>
    <camera name="base_0_rgb" {base_cam} fovy="62"/>
    <camera name="{table_name}" {table_cam} fovy="{table_fovy}"/>
"#,
        task = layout.task.name(),
        dt = PHYSICS_DT,
        buf = MAX_IMAGE_SIZE,
        travel = FINGER_TRAVEL,
        base_cam = look_at([0.16, -0.08, 1.10], [-0.01, 0.47, 0.0]),
        table_name = TABLE_CAMERA,
        // Chosen by measurement among framings that keep both receptacles in view
        // (`sim/examples/object_pixels.rs`, docs/vlm-pretraining.md).
        table_cam = look_at([0.0, 0.85, 0.70], [0.0, 0.38, 0.0]),
        table_fovy = 60,
    );
    arm(&mut x);
    for r in &layout.receptacles {
        receptacle(&mut x, r.kind, r.pos);
    }
    for (i, o) in layout.objects.iter().enumerate() {
        let (s, c) = ((o.yaw / 2.0).sin(), (o.yaw / 2.0).cos());
        let [r, g, b] = o.colour.rgb();
        let _ = writeln!(
            x,
            r#"    <body name="obj{i}" pos="{:.4} {:.4} {:.4}" quat="{c:.6} 0 0 {s:.6}">
      <freejoint name="obj{i}_joint"/>
      <geom name="obj{i}_geom" class="object" {} mass="{}" rgba="{r} {g} {b} 1"/>
    </body>"#,
            o.pos[0],
            o.pos[1],
            o.pos[2],
            shape_attrs(o.shape()),
            o.kind.mass(),
        );
    }
    let _ = write!(
        x,
        r#"  </worldbody>
  <contact>
    <exclude body1="base_link" body2="shoulder_link"/>
  </contact>
  <equality>
    <joint joint1="finger_left" joint2="finger_right" polycoef="0 1 0 0 0" solref="0.005 1"/>
  </equality>
  <actuator>
"#
    );
    for (name, range) in ARM_JOINTS {
        let _ = writeln!(
            x,
            r#"    <position name="{name}" class="arm" joint="{name}" ctrlrange="{:.4} {:.4}"/>"#,
            -range, range
        );
    }
    let _ = write!(
        x,
        r#"    <position name="gripper" class="finger" joint="finger_left"/>
  </actuator>
</mujoco>
"#
    );
    x
}

/// The arm: UR5e link lengths (0.1625, 0.425, 0.3922, 0.1333, 0.0997, 0.0996 m) in a chain
/// whose zero pose points the arm along +y, towards the table.
fn arm(x: &mut String) {
    let _ = write!(
        x,
        r#"    <body name="base_link" pos="0 0 0" childclass="arm">
      <geom type="cylinder" size="0.075 0.045" pos="0 0 0.045" rgba="0.2 0.2 0.22 1"/>
      <body name="shoulder_link" pos="0 0 0.1625" gravcomp="1">
        <inertial pos="0 0 0" mass="3.7" diaginertia="0.0103 0.0103 0.0067"/>
        <joint name="shoulder_pan" axis="0 0 1" range="-{tau} {tau}"/>
        <geom type="cylinder" size="0.06 0.07" pos="0 0 -0.03"/>
        <body name="upper_arm_link" pos="-0.138 0 0" gravcomp="1">
          <inertial pos="0 0.21 0" mass="8.4" diaginertia="0.133 0.0151 0.133"/>
          <joint name="shoulder_lift" axis="1 0 0" range="-{tau} {tau}"/>
          <geom size="0.056" fromto="0 0 0 0 0.425 0"/>
          <geom type="cylinder" size="0.06 0.065" euler="0 1.5708 0"/>
          <body name="forearm_link" pos="0.131 0.425 0" gravcomp="1">
            <inertial pos="0 0.2 0" mass="2.3" diaginertia="0.031 0.004 0.031"/>
            <joint name="elbow" axis="1 0 0" range="-{pi} {pi}"/>
            <geom size="0.045" fromto="0 0 0 0 0.3922 0"/>
            <geom type="cylinder" size="0.05 0.06" euler="0 1.5708 0"/>
            <body name="wrist_1_link" pos="-0.1333 0.3922 0" gravcomp="1">
              <inertial pos="0 0 0" mass="1.2" diaginertia="0.0025 0.0025 0.0021"/>
              <joint name="wrist_1" axis="1 0 0" range="-{tau} {tau}"/>
              <geom type="cylinder" size="0.042 0.05" euler="0 1.5708 0"/>
              <body name="wrist_2_link" pos="0 0 -0.0997" gravcomp="1">
                <inertial pos="0 0 0" mass="1.2" diaginertia="0.0025 0.0025 0.0021"/>
                <joint name="wrist_2" axis="0 0 1" range="-{tau} {tau}"/>
                <geom type="cylinder" size="0.042 0.05"/>
                <body name="wrist_3_link" pos="0 0.0996 0" gravcomp="1">
                  <inertial pos="0 0.02 0" mass="0.5" diaginertia="0.0004 0.0004 0.0004"/>
                  <joint name="wrist_3" axis="0 1 0" range="-{tau} {tau}"/>
                  <geom type="cylinder" size="0.04 0.02" pos="0 -0.01 0" euler="1.5708 0 0" rgba="0.2 0.2 0.22 1"/>
"#,
        tau = std::f64::consts::TAU,
        pi = std::f64::consts::PI,
    );
    gripper(x);
    let _ = write!(
        x,
        r#"                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
"#
    );
}

/// A parallel-jaw gripper along the tool axis (+y of the wrist's last link), with the wrist
/// camera behind the palm. Fingers slide along x; each pad is a box with high friction.
fn gripper(x: &mut String) {
    let open = FINGER_TRAVEL + 0.008;
    let _ = write!(
        x,
        r#"                  <body name="gripper" pos="0 0.01 0" gravcomp="1">
                    <inertial pos="0 0.05 0" mass="0.6" diaginertia="0.001 0.001 0.001"/>
                    <geom class="finger" name="palm" size="0.075 0.022 0.028" pos="0 0.022 0" contype="1" conaffinity="1" rgba="0.22 0.22 0.25 1"/>
                    <camera name="wrist_0_rgb" {wrist_cam} fovy="80"/>
                    <site name="{grasp}" pos="0 0.135 0" size="0.006" group="4" rgba="1 0 0 1"/>
                    <body name="finger_left" pos="{open:.4} 0.044 0" childclass="finger" gravcomp="1">
                      <inertial pos="0 0.05 0" mass="0.05" diaginertia="0.0001 0.0001 0.0001"/>
                      <joint name="finger_left" axis="-1 0 0"/>
                      <geom name="finger_left_pad" size="0.007 0.052 0.014" pos="0 0.052 0"/>
                    </body>
                    <body name="finger_right" pos="-{open:.4} 0.044 0" childclass="finger" gravcomp="1">
                      <inertial pos="0 0.05 0" mass="0.05" diaginertia="0.0001 0.0001 0.0001"/>
                      <joint name="finger_right" axis="1 0 0"/>
                      <geom name="finger_right_pad" size="0.007 0.052 0.014" pos="0 0.052 0"/>
                    </body>
                  </body>
"#,
        grasp = crate::scene::GRASP_SITE,
        // Looking down the tool axis from behind the palm, tilted towards the fingertips.
        wrist_cam = look_at_up([0.0, 0.0, -0.085], [0.0, 0.22, 0.0], [0.0, 0.0, -1.0]),
    );
}

/// A static receptacle: a floor slab plus four walls, or a flat mat.
fn receptacle(x: &mut String, kind: ReceptacleKind, pos: [f64; 2]) {
    let ([hx, hy], wall) = kind.inner_half_and_wall();
    let [r, g, b] = kind.rgb();
    let name = kind.name().replace(' ', "_");
    let t = 0.008; // wall and floor thickness
    let floor = if kind == ReceptacleKind::SupplyBin {
        SUPPLY_FLOOR
    } else {
        0.004
    };
    let _ = writeln!(
        x,
        r#"    <body name="{name}" pos="{:.4} {:.4} 0" childclass="fixture">
      <geom name="{name}_floor" size="{:.4} {:.4} {:.4}" pos="0 0 {:.4}" rgba="{r} {g} {b} 1"/>"#,
        pos[0],
        pos[1],
        hx + t,
        hy + t,
        floor / 2.0,
        floor / 2.0,
    );
    if wall > 0.0 {
        let h = wall / 2.0;
        for (px, py, sx, sy) in [
            (hx + t / 2.0, 0.0, t / 2.0, hy + t),
            (-hx - t / 2.0, 0.0, t / 2.0, hy + t),
            (0.0, hy + t / 2.0, hx + t, t / 2.0),
            (0.0, -hy - t / 2.0, hx + t, t / 2.0),
        ] {
            let _ = writeln!(
                x,
                r#"      <geom size="{sx:.4} {sy:.4} {h:.4}" pos="{px:.4} {py:.4} {h:.4}" rgba="{} {} {} 1"/>"#,
                r * 0.85,
                g * 0.85,
                b * 0.85
            );
        }
    }
    x.push_str("    </body>\n");
}

fn shape_attrs(shape: Shape) -> String {
    match shape {
        Shape::Box { half } => format!(r#"type="box" size="{} {} {}""#, half[0], half[1], half[2]),
        Shape::Cylinder {
            radius,
            half_height,
        } => format!(r#"type="cylinder" size="{radius} {half_height}""#),
        // Lying along x.
        Shape::Capsule {
            radius,
            half_length,
        } => format!(r#"type="capsule" size="{radius} {half_length}" euler="0 1.5708 0""#),
        Shape::Sphere { radius } => format!(r#"type="sphere" size="{radius}""#),
    }
}

/// `pos` and `xyaxes` of a camera at `eye` looking at `target`, with world +z as up.
fn look_at(eye: [f64; 3], target: [f64; 3]) -> String {
    look_at_up(eye, target, [0.0, 0.0, 1.0])
}

fn look_at_up(eye: [f64; 3], target: [f64; 3], up: [f64; 3]) -> String {
    let f = normalize(sub(target, eye));
    let right = normalize(cross(f, up));
    let cam_up = cross(right, f);
    format!(
        r#"pos="{:.4} {:.4} {:.4}" xyaxes="{:.5} {:.5} {:.5} {:.5} {:.5} {:.5}""#,
        eye[0], eye[1], eye[2], right[0], right[1], right[2], cam_up[0], cam_up[1], cam_up[2]
    )
}

fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn normalize(a: [f64; 3]) -> [f64; 3] {
    let n = (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt();
    [a[0] / n, a[1] / n, a[2] / n]
}
