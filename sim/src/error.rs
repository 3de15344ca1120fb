use thiserror::Error;

/// Everything the world can refuse; each message says what was wrong and what is accepted.
#[derive(Debug, Error)]
pub enum SimError {
    #[error("unknown task {0:?}: expected one of bussing, table_setting, grocery_bagging")]
    UnknownTask(String),
    #[error(
        "action has {got} values, expected {expected} (6 joint positions in rad + gripper 0..1)"
    )]
    ActionLength { got: usize, expected: usize },
    #[error("action[{index}] is {value}: every action value must be finite")]
    ActionNotFinite { index: usize, value: f32 },
    #[error("camera image {width}x{height} is larger than the offscreen buffer {max}x{max}")]
    ImageTooLarge { width: u32, height: u32, max: u32 },
    #[error("camera image size must be at least 1x1, got {width}x{height}")]
    ImageEmpty { width: u32, height: u32 },
    #[error("unknown camera {0:?}: the cameras are base_0_rgb, wrist_0_rgb and base_1_rgb")]
    UnknownCamera(String),
    #[error("unknown object {name:?}: this layout has {known}")]
    UnknownObject { name: String, known: String },
    #[error("{text:?} is not a command of task {task}; commands look like \"{examples}\"")]
    UnknownCommand {
        text: String,
        task: &'static str,
        examples: String,
    },
    #[error("MuJoCo rejected the scene: {0}")]
    Model(String),
    #[error("offscreen rendering failed: {0} (is Mesa's EGL installed? run scripts/setup.sh)")]
    Render(String),
    #[error("{0}")]
    Scene(String),
    #[error("writing {path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}
