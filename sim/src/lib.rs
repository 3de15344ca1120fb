//! The simulated tabletop world of pi0: a MuJoCo scene with a UR5e-like arm, the paper's two
//! cameras, and the three language-following tasks (bussing, table setting, grocery bagging).
//! This crate knows no ML: it speaks joint positions, images and privileged task state.

pub mod bench;
pub mod camera;
pub mod error;
pub mod expert;
pub mod objects;
pub mod scene;
pub mod task;
pub mod world;

pub use camera::{Pinhole, PixelBox};
pub use error::SimError;
pub use objects::{Colour, ObjectKind, ReceptacleKind};
pub use task::{Command, Destination, Layout, Outcome, Spot, TaskKind, TaskState};
pub use world::{Image, Observation, World, ACTION_DIM, CONTROL_HZ, STATE_DIM};
