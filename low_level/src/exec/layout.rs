//! The inference layouts of a linear layer's weight, which `plan` chooses: f32 panels for the
//! CPU's packed kernel, bf16 tiles for the AMX units (in place of the rows, or as a copy of an
//! f32 weight), or the rows candle multiplies. `model::nn::Linear::forward` reads whichever is
//! there; `Linear::weight` rebuilds the rows from any of them.

use std::sync::Arc;

use candle_core::{DType, Tensor};

use crate::cpu::amx::TiledWeight;
use crate::cpu::packed::PackedWeight;
use crate::error::Result;
use crate::model::nn::{Linear, Weight};

/// bf16 weights of fewer values are still packed in f32 where AMX is there: at the small
/// preset's sizes the tile kernel's per-call work (rounding the input, transposing the output)
/// costs more than it saves (`docs/perf.md`).
const AMX_MIN_WEIGHT: usize = 1 << 20;

/// Whether `Linear::pack` lays this weight out in f32 panels: on the CPU, unless it is a bf16
/// weight the AMX kernel multiplies in place (no copy, and faster at these sizes). bf16
/// weights left unpacked (by `InferencePlan`'s budget) go to AMX too.
fn packs_in_f32(weight: &Tensor) -> bool {
    crate::device::native(weight.device())
        && !(weight.dtype() == DType::BF16
            && weight.elem_count() >= AMX_MIN_WEIGHT
            && crate::cpu::amx::available())
}

impl Linear {
    /// Whether `pack` would lay the weight out in f32 panels (rather than leave a large bf16
    /// weight to the tile kernel).
    pub fn packs_in_f32(&self) -> bool {
        match &self.weight {
            Weight::Rows(w) => packs_in_f32(w),
            Weight::Tiled(_) => false,
            Weight::Panels(..) => true,
        }
    }

    /// Lays the weight out for `packed`'s CPU kernel in f32 panels, in place of its rows (which
    /// are dropped, unless something else holds them; `weight` rebuilds them), where this CPU
    /// runs it; returns the bytes the panels take. Inputs the kernel does not take (a graph
    /// recorded) then multiply rebuilt rows, per call.
    pub fn pack(&mut self) -> Result<usize> {
        if self.pack_bytes() == 0 {
            return Ok(0);
        }
        let Weight::Rows(w) = &self.weight else {
            return Ok(0);
        };
        let Some(p) = PackedWeight::new(w, self.bias.as_ref())? else {
            return Ok(0);
        };
        let bytes = p.size_bytes();
        self.weight = Weight::Panels(Arc::new(p), w.dtype());
        Ok(bytes)
    }

    /// What `pack` would add, in bytes (0 where it would do nothing).
    pub fn pack_bytes(&self) -> usize {
        let Weight::Rows(w) = &self.weight else {
            return 0;
        };
        if self.tiles.is_some() || !packs_in_f32(w) || !crate::cpu::packed::available() {
            return 0;
        }
        let (n, k) = self.weight_dims();
        (n.div_ceil(32) * 32 * k + n) * 4
    }

    /// Gives a large f32 weight a bf16 copy, laid out as the AMX kernel's tiles, where this CPU
    /// has them; returns the bytes added. For bf16 models, whose vision tower lerobot keeps in
    /// f32: its matmuls then round their inputs to bf16 as the backbone's do, at tile speed.
    pub fn pack_tiles(&mut self) -> Result<usize> {
        let Weight::Rows(w) = &self.weight else {
            return Ok(0);
        };
        if self.tiles.is_some() || w.dtype() != DType::F32 || w.elem_count() < AMX_MIN_WEIGHT {
            return Ok(0);
        }
        self.tiles = TiledWeight::new(w)?.map(Arc::new);
        Ok(self.tiles.as_ref().map_or(0, |t| t.size_bytes()))
    }

    /// Lays a bf16 weight out as the AMX kernel's tiles in place of its rows, where this CPU
    /// has the tile units: the products over many rows (the prefix) then skip laying each
    /// block of the weight out on every pass. No memory is added (the rows are dropped, unless
    /// something else holds them); `weight` rebuilds them. Returns whether it was done.
    pub fn tile_in_place(&mut self) -> Result<bool> {
        let Weight::Rows(w) = &self.weight else {
            return Ok(false);
        };
        if w.dtype() != DType::BF16 {
            return Ok(false);
        }
        match TiledWeight::new(w)? {
            Some(t) => {
                self.weight = Weight::Tiled(Arc::new(t));
                Ok(true)
            }
            None => Ok(false),
        }
    }
}
