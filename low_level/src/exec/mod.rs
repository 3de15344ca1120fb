//! How a loaded model is executed fast on this CPU: [`plan::InferencePlan`] chooses each
//! weight's layout (f32 panels, bf16 tiles, or candle's rows) and installs the fused Gemma
//! stack where every projection has panels. The model's own forward (`crate::model`) stays the
//! one definition; the fused path is proven equal to it by `fused_stack`'s tests.

pub mod fused_stack;
pub mod layout;
pub mod plan;

pub use plan::{prepare, InferencePlan};
