//! Where each weight of a loaded model runs on this CPU, decided once at load.
//!
//! The action expert and the suffix projections always get f32 panels (`cpu::packed`): they
//! multiply the same weights by ~51 rows at every denoising step. The vision tower and the
//! backbone get them too when all their panels together stay under the larger of 256 MiB and
//! 15% of the weights' bytes; the budget keeps the 3.3B preset's, whose hundreds of rows
//! candle's gemm multiplies faster than the panels, on their rows. On CPUs with AMX large bf16
//! weights go to the tile kernel (`cpu::amx`) instead, and a stack's small bf16 weights with
//! them: the backbone's laid out as tiles in place of their rows (it only ever multiplies the
//! prefix's many rows), the expert's read where they lie, and a bf16 model's f32 vision tower
//! gets bf16 tile copies. Where a part's weights are on the tiles, so are its attention
//! products, rounded to bf16 as lerobot's bf16 model multiplies them. Every stack whose
//! projections all have panels then runs as one parallel region (`exec::fused_stack`).
//!
//! No layout records a gradient: inputs that do take candle's matmul over rows rebuilt by
//! `Linear::weight`. The measurements behind each rule are in `docs/perf.md`.

use std::sync::Arc;

use candle_core::DType;

use crate::error::Result;
use crate::exec::fused_stack::FusedStack;
use crate::model::gemma::GemmaStack;
use crate::model::nn::Linear;
use crate::model::Pi0Model;

/// The layout decisions for one model.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InferencePlan {
    /// Any weight is stored in bf16 (the tile units may take part of the model).
    pub any_bf16: bool,
    /// The bytes the vision tower's and backbone's panels may take, with the expert's.
    pub budget_bytes: usize,
    /// The backbone's large weights go to the tile units (and its small bf16 ones with them).
    pub backbone_tiles: bool,
    /// The same for the action expert.
    pub expert_tiles: bool,
}

impl InferencePlan {
    /// The plan for `model` on its device; `None` where the device or this CPU runs none of
    /// the project's kernels (a GPU, `--portable-ops`, a CPU without AVX-512).
    pub fn for_model(model: &Pi0Model) -> Result<Option<InferencePlan>> {
        if !crate::device::native(model.device()) || !crate::cpu::packed::available() {
            return Ok(None);
        }
        let params = model.params()?;
        let weight_bytes: usize = params
            .iter()
            .map(|(_, t)| t.elem_count() * t.dtype().size_in_bytes())
            .sum();
        let any_bf16 = params.iter().any(|(_, t)| t.dtype() == DType::BF16);
        // A stack whose large weights go to the tile units sends its single-head K/V
        // projections there too: at the 3.3B preset's row counts the tiles beat f32 panels at
        // every size, while the small preset, all of whose weights are small, stays on panels.
        let on_tiles = |stack: &GemmaStack| {
            stack
                .layers
                .first()
                .is_some_and(|l| !l.q_proj.packs_in_f32())
        };
        Ok(Some(InferencePlan {
            any_bf16,
            budget_bytes: (256usize << 20).max(weight_bytes / 100 * 15),
            backbone_tiles: on_tiles(&model.lm),
            expert_tiles: on_tiles(&model.expert),
        }))
    }

    /// Lays `model`'s weights out as planned, in place of their rows, and installs the fused
    /// stack. Returns the bytes of the panels and tile copies added.
    pub fn apply(&self, model: &mut Pi0Model) -> Result<usize> {
        let mut added = 0;
        if self.any_bf16 {
            let mut vision_tiles = 0;
            for l in model.vision.linears_mut() {
                vision_tiles += l.pack_tiles()?;
            }
            added += vision_tiles;
            if vision_tiles > 0 {
                model.vision.set_bf16_attention(true);
            }
            if self.backbone_tiles {
                model.lm.set_bf16_attention(true);
            }
            for l in model.lm.linears_mut() {
                if self.backbone_tiles || !l.packs_in_f32() {
                    l.tile_in_place()?;
                }
            }
            if self.expert_tiles {
                model.expert.set_bf16_attention(true);
            }
        }
        let bf16 = |l: &Linear| l.weight_dtype() == DType::BF16;
        let expert_tiles = self.expert_tiles;
        let expert = model
            .expert
            .linears_mut()
            .into_iter()
            .filter(|l| !(expert_tiles && bf16(l)));
        for l in expert.chain(model.suffix.linears_mut()) {
            added += l.pack()?;
        }
        let backbone_tiles = self.backbone_tiles;
        let mut rest: Vec<&mut Linear> = model.vision.linears_mut();
        rest.extend(
            model
                .lm
                .linears_mut()
                .into_iter()
                .filter(|l| !(backbone_tiles && bf16(l))),
        );
        if added + rest.iter().map(|l| l.pack_bytes()).sum::<usize>() <= self.budget_bytes {
            for l in rest {
                added += l.pack()?;
            }
        }
        model.set_stack_executor(Arc::new(FusedStack));
        Ok(added)
    }
}

/// Plans and applies in one go, as loading a policy does; a model already laid out (its stack
/// executor installed) is left as it is. Returns the bytes added.
pub fn prepare(model: &mut Pi0Model) -> Result<usize> {
    if model.stack_executor().is_some() {
        return Ok(0);
    }
    match InferencePlan::for_model(model)? {
        Some(plan) => plan.apply(model),
        None => Ok(0),
    }
}
