//! Where there are no tile units: `detect` says so, and nothing else is reached.

use super::{Ctx, Pass};
use crate::cpu::buffer::OutPtr;

pub(super) fn detect() -> bool {
    false
}
pub(super) unsafe fn weight_block(_: &Ctx, _: &Pass, _: usize, _: OutPtr, _: OutPtr) {
    unreachable!("the AMX kernel is only reached where `detect` found AMX")
}
pub(super) unsafe fn rows_weight_block(
    _: &super::RowsWeightCtx,
    _: &Pass,
    _: usize,
    _: OutPtr,
    _: OutPtr,
) {
    unreachable!("the AMX kernel is only reached where `detect` found AMX")
}
pub(super) fn row_tile(
    _: &[f32],
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: &mut [std::mem::MaybeUninit<u32>],
) {
    unreachable!("the AMX kernel is only reached where `detect` found AMX")
}
pub(super) unsafe fn weight_tile(
    _: &[half::bf16],
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: &mut [std::mem::MaybeUninit<u32>],
) {
    unreachable!("the AMX kernel is only reached where `detect` found AMX")
}
pub(super) fn input_tile(
    _: &[f32],
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: &mut [std::mem::MaybeUninit<u32>],
) {
    unreachable!("the AMX kernel is only reached where `detect` found AMX")
}
#[allow(clippy::too_many_arguments)]
pub(super) fn input_tile_cols(
    _: &[f32],
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: &mut [std::mem::MaybeUninit<u32>],
) {
    unreachable!("the AMX kernel is only reached where `detect` found AMX")
}
pub(super) unsafe fn rows_block(_: &super::RowsCtx, _: usize, _: OutPtr) {
    unreachable!("the AMX kernel is only reached where `detect` found AMX")
}
pub(super) unsafe fn round_bf16(_: &[f32], _: &mut [std::mem::MaybeUninit<half::bf16>]) {
    unreachable!("the AMX kernel is only reached where `detect` found AMX")
}
#[allow(clippy::too_many_arguments)]
pub(super) unsafe fn transpose_block(
    _: &[f32],
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: usize,
    _: *mut i16,
    _: usize,
) {
    unreachable!("the AMX kernel is only reached where `detect` found AMX")
}
