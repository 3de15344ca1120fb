//! What turns a robot's observation into the model's inputs and the model's output into the
//! robot's actions, as openpi's transforms do: state/action normalization with a checkpoint's
//! statistics, image resize-with-pad and scaling, and prompt tokenization.

pub mod normalize;
pub mod preprocess;
pub mod tokenize;
