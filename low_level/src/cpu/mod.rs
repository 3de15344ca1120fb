//! The project's CPU kernels, on plain buffers and candle custom ops. They know nothing of π0:
//! the model (`crate::model`) calls them as ops, and `crate::exec` decides which weights get
//! which layout. Every entry point asks `crate::device::native` first; other devices take
//! candle's composed ops.

pub mod amx;
pub mod amx_train;
pub mod buffer;
pub mod ops;
pub mod packed;
pub mod packed_attention;
pub mod stages;
