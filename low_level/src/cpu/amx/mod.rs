//! Inference matmul `y = x Wᵀ + b` for bf16 weights on the CPU's AMX tile units.
//!
//! candle has no bf16 CPU gemm, so a bf16 checkpoint's weights were widened to f32 on every
//! call and multiplied at f32 speed; the 3.3B preset's prefix, too large to keep a widened
//! copy of, ran that way at ~0.1 TFLOP/s. Sapphire Rapids and later cores multiply bf16 tiles
//! (`TDPBF16PS`: a 16x16 f32 block += a 16x32 by 32x16 bf16 product) at up to 1024 FLOP per
//! cycle, which is what torch uses for lerobot's bf16 PI0.
//!
//! The weight is read where it lies, `[n, k]` row-major bf16 (PyTorch's `[out, in]`), or from
//! the B tiles it was laid out as once at load ([`TiledWeight`], held in place of the rows, so
//! no copy is kept either way). For a few input rows (a denoising step's 51) sixteen of its
//! rows at one k block are read in place as an A tile, the activations (f32) are rounded to
//! bf16 per call and laid out as B tiles (pairs of consecutive k for each of 16 rows), and each
//! tile product is a block of `yᵀ`, transposed into `y` when its k sum is complete. For more
//! rows (the prefix, the vision tower) the roles swap: the activations' rows are the A tiles,
//! each block of weight rows is laid out as B tiles once per pass (or was at load), and each
//! tile product is a block of `y` that the tile unit stores where it belongs. Every tile buffer
//! is 64-byte aligned (`Aligned`). Products of bf16 values are exact in f32 and the sums run in
//! f32, so the result is the f32 product of the bf16-rounded inputs up to summation order,
//! which is fixed: each output block is one task's chain over k, whatever the thread count.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, CustomOp2, Layout, Shape, Tensor};
use half::bf16;
use rayon::prelude::*;

use crate::cpu::buffer::{assume_init, bias_values, check_width, uninit_vec, Aligned, OutPtr};
use crate::error::Result;

/// Rows (and f32 columns) of a tile.
const T: usize = 16;
/// k values in one tile's row: 64 bytes of bf16.
const KB: usize = 32;
/// The B tiles of one k pass over every row block stay under this many bytes, so they are
/// read from L2 by every weight block of the pass.
const PASS_BYTES: usize = 768 << 10;
/// Outputs larger than this many bytes are made in column slices (see `matmul`).
const SLICE_BYTES: usize = 8 << 20;
/// At most this many k blocks per pass: a task's weight tiles for a pass (64 KB) stay in L2
/// while it walks the input blocks, and the partial sums go out and back in less often
/// (measured against 8 and 16 in `docs/perf.md`).
const PASS_KBS: usize = 32;
/// Weight blocks (of 32 rows) per task, which takes them through every pass: their partial
/// sums between passes (408 KB at the 3.3B prefix's 816 rows) stay in the thread's L2 beside
/// a pass's input tiles, and the threads do not wait for each other between passes.
const GROUP_BLOCKS: usize = 4;
/// k blocks per pass where the input rows are the A tiles (`weight_rows`): the pass's two
/// weight tiles per k block (16 KB) and an input block's pair of row tiles (16 KB) stay in
/// the 48 KB L1 between their uses, so of the four tiles each step loads only the input's come
/// from L2 (`docs/perf.md` has the measurement against larger passes).
const ROWS_PASS_KBS: usize = 8;
/// Weight blocks per task in `weight_rows`: a pass's input tiles, read from L3 once per task,
/// serve twice as many weight blocks from L2 as `GROUP_BLOCKS`; the partial sums (816 KB at 816
/// rows) and the pass's input tiles (408 KB) still fit the 2 MB L2.
const ROWS_GROUP_BLOCKS: usize = 8;
/// Multiply-adds under which a matmul stays on the calling thread.
const PAR_MIN_FMAS: usize = 1 << 22;

/// Whether this CPU and OS run the AMX kernel: AMX-TILE and AMX-BF16, AVX-512F and AVX512-BF16
/// (for the input's conversion), and the OS's permission to use tile data in this process
/// (Linux wants it asked for). `PI0_AMX=0` turns the kernel off, to compare against the
/// widening path in one binary.
pub fn available() -> bool {
    static AVAILABLE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *AVAILABLE.get_or_init(|| {
        if std::env::var("PI0_AMX").is_ok_and(|v| v == "0") {
            return false;
        }
        imp::detect()
    })
}

/// A bf16 weight as the tile kernel takes it: its `[n, k]` rows where they lie, or laid out
/// once as B tiles ([`TiledWeight`]).
#[derive(Clone, Copy)]
pub enum Weight<'a> {
    Rows(&'a Tensor),
    Tiled(&'a TiledWeight),
}

impl<'a> From<&'a Tensor> for Weight<'a> {
    fn from(w: &'a Tensor) -> Self {
        Weight::Rows(w)
    }
}

impl<'a> From<&'a TiledWeight> for Weight<'a> {
    fn from(w: &'a TiledWeight) -> Self {
        Weight::Tiled(w)
    }
}

/// A weight laid out once, at load, as the B tiles that the products over many input rows
/// (the prefix, the vision tower) would otherwise lay out from its `[n, k]` rows on every
/// pass: that layout was 7.8% of a 3.3B bf16 chunk (`docs/perf.md`). Held in place of a bf16
/// weight's rows (`Linear::tile_in_place`) it costs no memory; [`TiledWeight::to_tensor`] gives
/// the rows back.
pub struct TiledWeight {
    n: usize,
    k: usize,
    /// Tile `(i, kb)` (weight rows `16 i ..`, k block `kb`) at `(i * kbs + kb) * 256`: its row
    /// `r` holds, for each of the 16 rows, the pair of k values `32 kb + 2r, 32 kb + 2r + 1`.
    /// Zero past `n` rows and `k` columns.
    tiles: Aligned<u32>,
}

impl std::fmt::Debug for TiledWeight {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "TiledWeight({}x{}, bf16 tiles)", self.n, self.k)
    }
}

impl TiledWeight {
    /// The tiles of a 2-D `[n, k]` weight (f32 values are rounded to bf16, as the kernel
    /// rounds its inputs); `None` where the tile kernel does not run (no AMX, a device other
    /// than this CPU's kernels).
    pub fn new(weight: &Tensor) -> Result<Option<Self>> {
        if !available() || !crate::device::native(weight.device()) {
            return Ok(None);
        }
        let (n, k) = weight.dims2()?;
        if n == 0 || k == 0 {
            return Ok(None);
        }
        let w = weight.to_dtype(candle_core::DType::BF16)?.contiguous()?;
        let (storage, layout) = w.storage_and_layout();
        let (candle_core::Storage::Cpu(CpuStorage::BF16(values)), Some((a, b))) =
            (&*storage, layout.contiguous_offsets())
        else {
            return Ok(None);
        };
        let w = &values[a..b];
        let (nt, kbs) = (n.div_ceil(T), k.div_ceil(KB));
        let stride = kbs * T * T;
        let fill = |(i, dst): (usize, &mut [MaybeUninit<u32>])| {
            for (kb, tile) in dst.chunks_exact_mut(T * T).enumerate() {
                // SAFETY: `available()` saw AVX-512F/BW; the tile lies in `dst`.
                unsafe { imp::weight_tile(w, k, n, i * T, kb, tile) }
            }
        };
        // SAFETY: `weight_tile` stores all 256 words of every tile.
        let tiles = unsafe {
            Aligned::with_init(nt * stride, |out| {
                out.par_chunks_mut(stride).enumerate().for_each(fill)
            })
        };
        Ok(Some(TiledWeight { n, k, tiles }))
    }

    /// `(n, k)`, the `[out, in]` shape of the weight.
    pub fn dims(&self) -> (usize, usize) {
        (self.n, self.k)
    }

    /// Bytes the tiles take.
    pub fn size_bytes(&self) -> usize {
        self.tiles.len() * 4
    }

    /// The `[n, k]` bf16 rows back (for saving and listing parameters; not a fast path).
    pub fn to_tensor(&self, device: &candle_core::Device) -> Result<Tensor> {
        let (n, k, kbs) = (self.n, self.k, self.k.div_ceil(KB));
        let mut w = vec![bf16::ZERO; n * k];
        w.par_chunks_mut(T * k).enumerate().for_each(|(i, rows)| {
            for kb in 0..kbs {
                let tile = &self.tiles[(i * kbs + kb) * T * T..][..T * T];
                for (c, row) in rows.chunks_exact_mut(k).enumerate() {
                    for r in 0..T {
                        let word = tile[r * T + c];
                        for (h, bits) in [word as u16, (word >> 16) as u16].into_iter().enumerate()
                        {
                            let kk = kb * KB + 2 * r + h;
                            if kk < k {
                                row[kk] = bf16::from_bits(bits);
                            }
                        }
                    }
                }
            }
        });
        Ok(Tensor::from_vec(w, (n, k), device)?)
    }
}

/// `x Wᵀ + b` for f32 `x` of shape `(..., k)` and a bf16 `[n, k]` weight, on AMX; `None` where
/// this path does not apply (no AMX, other dtypes or devices, inputs with a graph).
pub fn linear<'a>(
    x: &Tensor,
    weight: impl Into<Weight<'a>>,
    bias: Option<&Tensor>,
) -> Result<Option<Tensor>> {
    let weight = weight.into();
    let Some((n, k)) = applies(x, weight)? else {
        return Ok(None);
    };
    let op = Products {
        n,
        k,
        bias: bias_values(bias, n)?,
        epilogue: Epilogue::None,
    };
    op.apply(x, &[weight])
}

/// Gemma's MLP input `gelu_tanh(x W_gᵀ) * (x W_uᵀ)` for f32 `x` `(..., k)` and bf16 `[n, k]`
/// gate and up weights, on AMX; `None` where [`linear`] would not apply. Both products share
/// the input's tiles and are made in column slices whose GeGLU goes straight into the output,
/// so neither product is written out whole, copied in from slices, and read back by a separate
/// GeGLU: over the 3.3B backbone's 816 x 2048 x 16384 that was 320 MB of memory traffic per
/// layer.
pub fn geglu_linear<'a>(
    x: &Tensor,
    gate: impl Into<Weight<'a>>,
    up: impl Into<Weight<'a>>,
) -> Result<Option<Tensor>> {
    let (gate, up) = (gate.into(), up.into());
    let (Some(g), Some(u)) = (applies(x, gate)?, applies(x, up)?) else {
        return Ok(None);
    };
    if g != u {
        return Ok(None);
    }
    let op = Products {
        n: g.0,
        k: g.1,
        bias: None,
        epilogue: Epilogue::Geglu,
    };
    op.apply(x, &[gate, up])
}

/// SigLIP's MLP input `gelu_tanh(x Wᵀ + b)` in the same way: the GELU of each column slice
/// goes straight into the output (the 3.3B vision tower's 768 x 1152 x 4304, 13 MB, was made
/// in slices, copied in, and read back by the GELU).
pub fn gelu_linear<'a>(
    x: &Tensor,
    weight: impl Into<Weight<'a>>,
    bias: Option<&Tensor>,
) -> Result<Option<Tensor>> {
    let weight = weight.into();
    let Some((n, k)) = applies(x, weight)? else {
        return Ok(None);
    };
    let op = Products {
        n,
        k,
        bias: bias_values(bias, n)?,
        epilogue: Epilogue::Gelu,
    };
    op.apply(x, &[weight])
}

/// The weight's `(n, k)` where the tile kernel takes `x` and `weight`: AMX here, an f32 input
/// that records no graph and a contiguous bf16 weight (or its tiles), both on the CPU, neither
/// size zero.
/// An input of the wrong width is an error.
fn applies(x: &Tensor, weight: Weight) -> Result<Option<(usize, usize)>> {
    use candle_core::DType;
    if !available() || x.dtype() != DType::F32 || !crate::device::native(x.device()) || x.track_op()
    {
        return Ok(None);
    }
    let (n, k) = match weight {
        Weight::Tiled(t) => t.dims(),
        Weight::Rows(w) => {
            if w.dtype() != DType::BF16 || !crate::device::native(w.device()) || !w.is_contiguous()
            {
                return Ok(None);
            }
            w.dims2()?
        }
    };
    if n == 0 || k == 0 {
        return Ok(None);
    }
    check_width(x, k)?;
    Ok(Some((n, k)))
}

/// What is done to a column slice of the products before it goes into the output.
#[derive(Clone, Copy, PartialEq, Eq)]
enum Epilogue {
    /// Nothing: `x Wᵀ + b`.
    None,
    /// `gelu_tanh(x Wᵀ + b)`.
    Gelu,
    /// `gelu_tanh(x W_gᵀ) * (x W_uᵀ)`, two weights.
    Geglu,
}

/// [`linear`] and [`gelu_linear`] (two operands) and [`geglu_linear`] (three).
#[derive(Clone)]
struct Products {
    n: usize,
    k: usize,
    bias: Option<Vec<f32>>,
    epilogue: Epilogue,
}

/// [`Products`] whose weights are tiles, which candle's ops carry as part of the op rather than
/// as tensors.
struct TiledProducts<'a> {
    op: Products,
    tiled: Vec<&'a TiledWeight>,
}

impl candle_core::CustomOp1 for TiledProducts<'_> {
    fn name(&self) -> &'static str {
        self.op.name()
    }
    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
        let weights: Vec<WeightRef> = self
            .tiled
            .iter()
            .map(|t| WeightRef::Tiled(&t.tiles))
            .collect();
        self.op.products((s1, l1), &weights)
    }
}

impl Products {
    /// The products of `x` with `weights` (all rows, or all tiles).
    fn apply(self, x: &Tensor, weights: &[Weight]) -> Result<Option<Tensor>> {
        let x = x.contiguous()?;
        let y = match weights {
            [Weight::Rows(w)] => x.apply_op2_no_bwd(w, &self)?,
            [Weight::Rows(g), Weight::Rows(u)] => x.apply_op3_no_bwd(g, u, &self)?,
            _ => {
                let mut tiled = Vec::with_capacity(weights.len());
                for w in weights {
                    let Weight::Tiled(t) = w else {
                        return Ok(None);
                    };
                    tiled.push(*t);
                }
                x.apply_op1_no_bwd(&TiledProducts { op: self, tiled })?
            }
        };
        Ok(Some(y))
    }

    fn name(&self) -> &'static str {
        match self.epilogue {
            Epilogue::None => "pi0-amx-linear",
            Epilogue::Gelu => "pi0-amx-gelu-linear",
            Epilogue::Geglu => "pi0-amx-geglu-linear",
        }
    }

    /// `x` and one or two weights, each storage with its layout.
    fn run(
        &self,
        xs: (&CpuStorage, &Layout),
        ws: &[(&CpuStorage, &Layout)],
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (n, k) = (self.n, self.k);
        let mut weights = Vec::with_capacity(ws.len());
        for (s, l) in ws {
            let (CpuStorage::BF16(w), Some((a, b))) = (s, l.contiguous_offsets()) else {
                candle_core::bail!("amx linear: contiguous bf16 weights only")
            };
            if b - a != n * k {
                candle_core::bail!("amx linear: weight of {} values, not {n}x{k}", b - a)
            }
            weights.push(WeightRef::Rows(&w[a..b]));
        }
        self.products(xs, &weights)
    }

    /// `x` and the weights' rows or tiles.
    fn products(
        &self,
        xs: (&CpuStorage, &Layout),
        weights: &[WeightRef],
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        crate::device::guard_cpu_kernel("amx linear")?;
        let (CpuStorage::F32(x), l1) = xs else {
            candle_core::bail!("amx linear: f32 input only")
        };
        let Some((xa, xb)) = l1.contiguous_offsets() else {
            candle_core::bail!("amx linear: the input must be contiguous")
        };
        let (n, k) = (self.n, self.k);
        let x = &x[xa..xb];
        let m = x.len() / k;
        // Every element is written once by `products`; zeroing a buffer this size first cost
        // more than the transposes.
        let mut y: Vec<MaybeUninit<f32>> = uninit_vec(m * n);
        products(
            x,
            m,
            k,
            weights,
            n,
            self.bias.as_deref(),
            self.epilogue,
            &mut y,
        );
        // SAFETY: `products` has written all m * n outputs (the last pass of `weight_columns`
        // stores every output tile, whose rows and columns cover its output, and every slice is
        // copied into place); `MaybeUninit<f32>` has f32's layout.
        let y = unsafe { assume_init(y) };
        let mut dims = l1.dims().to_vec();
        if let Some(last) = dims.last_mut() {
            *last = n;
        }
        Ok((CpuStorage::F32(y), Shape::from(dims)))
    }
}

impl CustomOp2 for Products {
    fn name(&self) -> &'static str {
        Products::name(self)
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        self.run((s1, l1), &[(s2, l2)])
    }
}

impl candle_core::CustomOp3 for Products {
    fn name(&self) -> &'static str {
        Products::name(self)
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        self.run((s1, l1), &[(s2, l2), (s3, l3)])
    }
}

/// `y[m, n] = x[m, k] w[n, k]ᵀ + b` for one weight, or the epilogue's function of it or of two
/// weights' products. The k range is walked in passes whose B tiles fit `PASS_BYTES`; within a
/// pass, blocks of 32 weight rows are spread over the threads, and each walks every block of 32
/// input rows with four accumulator tiles. Between passes the partial sums wait in `yᵀ`-ordered
/// tiles.
#[allow(clippy::too_many_arguments)]
fn products(
    x: &[f32],
    m: usize,
    k: usize,
    weights: &[WeightRef],
    n: usize,
    bias: Option<&[f32]>,
    epilogue: Epilogue,
    y: &mut [MaybeUninit<f32>],
) {
    assert!(
        available(),
        "the AMX matmul was called where AMX is not available"
    );
    let two = epilogue == Epilogue::Geglu;
    assert!(weights.len() == if two { 2 } else { 1 });
    let (mt, kbs) = (m.div_ceil(T), k.div_ceil(KB));
    let tiled = weights.iter().any(|w| matches!(w, WeightRef::Tiled(_)));
    assert!(x.len() == m * k && y.len() == m * n);
    assert!(weights.iter().all(|w| match w {
        WeightRef::Rows(w) => w.len() == n * k,
        WeightRef::Tiled(t) => t.len() == n.div_ceil(T) * kbs * T * T,
    }));
    assert!(bias.is_none_or(|b| b.len() == n));
    if m == 0 || n == 0 {
        return;
    }
    // Past four input blocks the weights are the B tiles and the input rows the A tiles, so
    // each tile product is a block of `y` itself, stored by the tile unit where it belongs.
    // Weights laid out as B tiles at load are always multiplied that way.
    let xt = match mt > IN_PLACE_MAX_BLOCKS || tiled {
        true => InputTiles::Rows(row_tiles(x, m, k, mt, kbs)),
        false => InputTiles::Cols(b_tiles(Input::Rows(x), m, k, mt, kbs)),
    };
    // A wide output is made in column slices, each into a buffer of its own and then copied
    // into `y` row by row: written in place, 16 rows at a time at a row stride as large as the
    // 3.3B backbone's MLP input has, the tile stores thrash (`docs/perf.md`). The epilogues work
    // on those slices too, so that no whole product is written and read back.
    let cols = ((SLICE_BYTES / (m * 4)).max(2 * T) / (2 * T) * (2 * T)).min(n);
    if cols == n && epilogue == Epilogue::None {
        weight_columns(&xt, m, k, weights[0], n, bias, y);
        return;
    }
    // Aligned, so the tile unit stores whole rows of lines into them (`weight_rows`).
    let mut parts: Vec<Aligned<MaybeUninit<f32>>> =
        weights.iter().map(|_| Aligned::uninit(m * cols)).collect();
    for n0 in (0..n).step_by(cols) {
        let nc = cols.min(n - n0);
        let bias = bias.map(|b| &b[n0..n0 + nc]);
        for (w, part) in weights.iter().zip(parts.iter_mut()) {
            let w = w.columns(n0, nc, k);
            weight_columns(&xt, m, k, w, nc, bias, &mut part[..m * nc]);
        }
        // SAFETY: `weight_columns` wrote all m * nc values of each slice; `MaybeUninit<f32>`
        // has f32's layout.
        let mut done: Vec<&mut [f32]> = parts
            .iter_mut()
            .map(|p| unsafe { std::slice::from_raw_parts_mut(p.as_mut_ptr().cast(), m * nc) })
            .collect();
        let last = done.pop().expect("one weight at least");
        let gate: Option<&[f32]> = done.pop().map(|g| &*g);
        let row = |(r, (out, u)): (usize, (&mut [MaybeUninit<f32>], &mut [f32]))| {
            match (epilogue, gate) {
                (Epilogue::Geglu, Some(g)) => {
                    crate::cpu::ops::geglu_into_up(&g[r * nc..(r + 1) * nc], u)
                }
                (Epilogue::Gelu, _) => crate::cpu::ops::gelu_in_place(u),
                _ => {}
            }
            // SAFETY: `MaybeUninit<f32>` has f32's layout.
            let u: &[MaybeUninit<f32>] =
                unsafe { std::slice::from_raw_parts(u.as_ptr().cast(), u.len()) };
            out[n0..n0 + nc].copy_from_slice(u);
        };
        if m * nc >= 1 << 16 && rayon::current_num_threads() > 1 {
            y.par_chunks_mut(n)
                .zip(last.par_chunks_mut(nc))
                .enumerate()
                .for_each(row);
        } else {
            y.chunks_mut(n)
                .zip(last.chunks_mut(nc))
                .enumerate()
                .for_each(row);
        }
    }
}

/// A weight's values in [`products`]: `[n, k]` rows, or B tiles laid out at load
/// ([`TiledWeight::tiles`]).
#[derive(Clone, Copy)]
enum WeightRef<'a> {
    Rows(&'a [bf16]),
    Tiled(&'a [u32]),
}

impl<'a> WeightRef<'a> {
    /// Output columns (weight rows) `n0 .. n0 + nc` of a weight of `k` columns; `n0` is a
    /// multiple of the tile's 16 rows.
    fn columns(self, n0: usize, nc: usize, k: usize) -> WeightRef<'a> {
        match self {
            WeightRef::Rows(w) => WeightRef::Rows(&w[n0 * k..(n0 + nc) * k]),
            WeightRef::Tiled(t) => {
                assert!(n0.is_multiple_of(T));
                let per_row = k.div_ceil(KB) * T * T;
                WeightRef::Tiled(&t[n0 / T * per_row..(n0 + nc).div_ceil(T) * per_row])
            }
        }
    }
}

/// The input of [`products`] as tiles: B tiles for the products that read the weight tiles
/// in place (`Ctx::xt`), A tiles (`row_tiles`) for the others.
enum InputTiles {
    Cols(Aligned<u32>),
    Rows(Aligned<u32>),
}

/// Input blocks up to which the weight tiles are A tiles, read in place where whole tiles lie
/// there; past them the weights are laid out as B tiles per block and pass (`weight_rows`).
const IN_PLACE_MAX_BLOCKS: usize = 4;

/// [`products`] for the input's tiles `xt` and output columns that need no slicing.
fn weight_columns(
    xt: &InputTiles,
    m: usize,
    k: usize,
    w: WeightRef,
    n: usize,
    bias: Option<&[f32]>,
    y: &mut [MaybeUninit<f32>],
) {
    let (xt, w) = match (xt, w) {
        (InputTiles::Rows(xr), w) => return weight_rows(xr, m, k, w, n, bias, y),
        (InputTiles::Cols(xt), WeightRef::Rows(w)) => (xt, w),
        (InputTiles::Cols(_), WeightRef::Tiled(_)) => {
            unreachable!("tiled weights take the input's rows as A tiles (`products`)")
        }
    };
    let (mt, nt, kbs) = (m.div_ceil(T), n.div_ceil(T), k.div_ceil(KB));
    let ctx = Ctx {
        w,
        k,
        xt,
        mt,
        nt,
        kbs,
        m,
        n,
        bias,
        // These products have at most `IN_PLACE_MAX_BLOCKS` input blocks (`products`): the
        // weight tiles are read in place (at the weight's row stride) rather than copied, if
        // whole tiles lie there.
        in_place: k.is_multiple_of(KB) && n.is_multiple_of(T),
    };
    // Weight tiles read in place are not held for a pass, so only the input's tiles bound it:
    // the expert's products then take one pass, their partial sums never leaving the tiles.
    let per_pass = match ctx.in_place {
        true => PASS_BYTES / (mt * TILE_BYTES),
        false => (PASS_BYTES / (mt * TILE_BYTES)).min(PASS_KBS),
    }
    .clamp(1, kbs);
    let out = OutPtr(y.as_mut_ptr().cast(), y.len());
    let parallel = m * n * k >= PAR_MIN_FMAS;
    weight_block_groups(
        kbs,
        per_pass,
        GROUP_BLOCKS,
        mt,
        nt,
        parallel,
        |pass, b, part| {
            // SAFETY: `available()` saw AMX-TILE, AMX-BF16 and AVX-512F and got the OS's permission
            // (asserted by `products`); the tasks write disjoint tiles of `y` (their own weight
            // blocks' columns) and partial tiles of their own thread.
            unsafe { imp::weight_block(&ctx, pass, b, out, part) }
        },
    );
}

/// Runs `block(pass, b, part)` for every weight block `b` (of 32 rows, `nt` tiles in all) and
/// every pass over the `kbs` k blocks, `per_pass` at a time, across the pool where `parallel`.
/// Each task takes a group of up to `group_blocks` weight blocks through every pass, so the
/// group's partial sums (`part`, `mt` tiles per weight tile) stay in the thread's L2 between
/// passes.
fn weight_block_groups(
    kbs: usize,
    per_pass: usize,
    group_blocks: usize,
    mt: usize,
    nt: usize,
    parallel: bool,
    block: impl Fn(&Pass, usize, OutPtr) + Sync,
) {
    let passes: Vec<(usize, usize)> = (0..kbs)
        .step_by(per_pass)
        .map(|k0| (k0, (k0 + per_pass).min(kbs)))
        .collect();
    let blocks = nt.div_ceil(2);
    // A product of few blocks (the backbone's single-head K/V projections, 8) still goes to
    // every thread.
    let threads = if parallel {
        rayon::current_num_threads()
    } else {
        1
    };
    let group_blocks = group_blocks.min(blocks.div_ceil(threads));
    let groups = blocks.div_ceil(group_blocks);
    let run = |g: usize| {
        let (b0, b1) = (g * group_blocks, ((g + 1) * group_blocks).min(blocks));
        PARTIAL.with_borrow_mut(|partial| {
            let tiles = if passes.len() > 1 {
                2 * (b1 - b0) * mt
            } else {
                0
            };
            // Every partial tile a later pass reads was stored by the first pass.
            partial.resize_zeroed(tiles * T * T);
            let part = OutPtr(partial.as_mut_ptr(), tiles * T * T);
            for (i, &(k0, k1)) in passes.iter().enumerate() {
                let pass = Pass {
                    k0,
                    k1,
                    first: i == 0,
                    last: i + 1 == passes.len(),
                    part_i0: 2 * b0,
                };
                for b in b0..b1 {
                    block(&pass, b, part);
                }
            }
        })
    };
    if groups > 1 && threads > 1 {
        (0..groups).into_par_iter().for_each(run);
    } else {
        (0..groups).for_each(run);
    }
}

thread_local! {
    /// A task's partial sums between passes (`weight_block_groups`), kept between calls so they
    /// are allocated once per thread.
    static PARTIAL: std::cell::RefCell<Aligned<f32>> = const { std::cell::RefCell::new(Aligned::new()) };
}

/// What every weight block of a [`weight_rows`] call shares.
struct RowsWeightCtx<'a> {
    /// The weight, `n` rows of `k` values or their B tiles.
    w: WeightRef<'a>,
    k: usize,
    /// The input's A tiles (`row_tiles`).
    xr: &'a [u32],
    mt: usize,
    nt: usize,
    kbs: usize,
    m: usize,
    n: usize,
    bias: Option<&'a [f32]>,
}

/// `y = x wᵀ + b` with the roles of the tiles swapped: the input's rows are the A tiles (laid
/// out once per call) and each block of 32 weight rows is laid out as B tiles for each pass
/// (unless it was at load), so the four accumulators are blocks of `y` that the tile unit
/// stores into `y` itself. Reading
/// `yᵀ` accumulators back for a transpose between tile products, as `weight_block` does, held
/// a stand-alone tile loop to a fifth to a half of its speed (any vector work between the tile
/// products does); over the 3.3B backbone's 816 x 2048 x 2048 the old kernel ran at ~0.5
/// TFLOP/s per core, where the same tile loop runs from L2 at ~1.3-1.6 (`docs/perf.md`).
fn weight_rows(
    xr: &[u32],
    m: usize,
    k: usize,
    w: WeightRef,
    n: usize,
    bias: Option<&[f32]>,
    y: &mut [MaybeUninit<f32>],
) {
    let (mt, nt, kbs) = (m.div_ceil(T), n.div_ceil(T), k.div_ceil(KB));
    let ctx = RowsWeightCtx {
        w,
        k,
        xr,
        mt,
        nt,
        kbs,
        m,
        n,
        bias,
    };
    let per_pass = (PASS_BYTES / (mt * TILE_BYTES)).clamp(1, ROWS_PASS_KBS.min(kbs));
    let out = OutPtr(y.as_mut_ptr().cast(), y.len());
    let parallel = m * n * k >= PAR_MIN_FMAS;
    weight_block_groups(
        kbs,
        per_pass,
        ROWS_GROUP_BLOCKS,
        mt,
        nt,
        parallel,
        |pass, b, part| {
            // SAFETY: `available()` saw AMX-TILE, AMX-BF16 and AVX-512F and got the OS's permission
            // (asserted by `products`); the tasks write disjoint blocks of `y` (their own weight
            // blocks' columns) and partial tiles of their own thread.
            unsafe { imp::rows_weight_block(&ctx, pass, b, out, part) }
        },
    );
}

/// The input as A tiles for [`weight_rows`]: tile `(j, kb)` at `j * kbs + kb`
/// holds rows `16 j ..` of `x` at k block `kb`, rounded to bf16 as in `b_tiles`, zero past `m`
/// rows and `k` columns.
fn row_tiles(x: &[f32], m: usize, k: usize, mt: usize, kbs: usize) -> Aligned<u32> {
    let tile_words = T * T;
    let stride = kbs * tile_words;
    let fill = |(j, tiles): (usize, &mut [MaybeUninit<u32>])| {
        let rows = T.min(m - j * T);
        for (kb, dst) in tiles.chunks_exact_mut(tile_words).enumerate() {
            imp::row_tile(x, k, j * T, rows, kb, dst);
        }
    };
    let par = m * k >= 1 << 16 && rayon::current_num_threads() > 1;
    // SAFETY: `row_tile` stores all 256 words of every tile.
    unsafe {
        Aligned::with_init(mt * stride, |out| match par {
            true => out.par_chunks_mut(stride).enumerate().for_each(fill),
            false => out.chunks_mut(stride).enumerate().for_each(fill),
        })
    }
}

/// How an f32 operand of `m` rows over the `k` a product sums over lies in memory.
#[derive(Clone, Copy)]
pub(crate) enum Input<'a> {
    /// `[m, k]` row-major, as a layer's activations.
    Rows(&'a [f32]),
    /// `[k, m]` row-major, the operand's transpose as stored: for a weight gradient the sum runs
    /// over the batch's rows, which are the stored rows of both `dy` and `x`.
    Cols(&'a [f32]),
}

/// `y[m, n] = a[m, k] b[n, k]ᵀ` for training, with the roles of [`products`]'s operands
/// swapped: the rows of `a` (activations or gradients, rounded to bf16) are the A tiles, and
/// `b` is laid out as B tiles, so each tile product is a block of `y` itself, copied out as it
/// is instead of transposed. Both operands are converted per call, from either layout, which
/// spares the backward pass the transposes of `y = x wᵀ`'s fixed roles.
pub(crate) fn matmul_nt(
    a: Input,
    m: usize,
    k: usize,
    b: Input,
    n: usize,
    y: &mut [MaybeUninit<f32>],
) {
    assert!(
        available(),
        "the AMX matmul was called where AMX is not available"
    );
    let (Input::Rows(asl) | Input::Cols(asl), Input::Rows(bsl) | Input::Cols(bsl)) = (a, b);
    assert!(asl.len() == m * k && bsl.len() == n * k && y.len() == m * n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        y.fill(MaybeUninit::new(0.0));
        return;
    }
    let (mt, nt, kbs) = (m.div_ceil(T), n.div_ceil(T), k.div_ceil(KB));
    let at = a_rows(a, m, k, mt, kbs);
    let bt = b_tiles(b, n, k, nt, kbs);
    let ctx = RowsCtx {
        a: &at,
        bt: &bt,
        mt,
        nt,
        kbs,
        m,
        n,
    };
    let out = OutPtr(y.as_mut_ptr().cast(), y.len());
    let blocks = mt.div_ceil(2);
    let run = |i: usize| {
        // SAFETY: `available()` saw AMX-TILE, AMX-BF16 and AVX-512F and got the OS's
        // permission (asserted above); the tasks write disjoint rows of `y`.
        unsafe { imp::rows_block(&ctx, i, out) }
    };
    if m * n * k >= PAR_MIN_FMAS && blocks > 1 && rayon::current_num_threads() > 1 {
        (0..blocks).into_par_iter().for_each(run);
    } else {
        (0..blocks).for_each(run);
    }
}

/// What every row block of one [`matmul_nt`] call shares.
struct RowsCtx<'a> {
    /// `a` in bf16, `mt * 16` rows of `kbs * 32` values, zero past `m` and `k`.
    a: &'a [bf16],
    /// `b`'s B tiles, as [`Ctx::xt`].
    bt: &'a [u32],
    mt: usize,
    nt: usize,
    kbs: usize,
    m: usize,
    n: usize,
}

/// An operand as bf16 rows padded to whole tiles (`mt * 16` rows of `kbs * 32`, zeros past
/// `m` and `k`), from either layout.
fn a_rows(a: Input, m: usize, k: usize, mt: usize, kbs: usize) -> Aligned<bf16> {
    let ld = kbs * KB;
    // SAFETY: the conversion below writes every value of the first m rows' k columns, and
    // `fill` the rest.
    unsafe { Aligned::with_init(mt * T * ld, |out| fill_a_rows(a, m, k, ld, out)) }
}

fn fill_a_rows(a: Input, m: usize, k: usize, ld: usize, out: &mut [MaybeUninit<bf16>]) {
    let zero = MaybeUninit::new(bf16::ZERO);
    // Only the padding is zeroed: a memset of the whole buffer cost as much as the conversion.
    for row in out.chunks_exact_mut(ld).take(m) {
        row[k..].fill(zero);
    }
    out[m * ld..].fill(zero);
    let par = m * k >= 1 << 16 && rayon::current_num_threads() > 1;
    match a {
        Input::Rows(x) => {
            let run = |(src, dst): (&[f32], &mut [MaybeUninit<bf16>])| {
                // SAFETY: `available()` saw AVX-512F and AVX512-BF16; both are k long.
                unsafe { imp::round_bf16(src, &mut dst[..k]) }
            };
            if par {
                x.par_chunks_exact(k)
                    .zip(out.par_chunks_exact_mut(ld))
                    .with_min_len(64)
                    .for_each(run);
            } else {
                x.chunks_exact(k)
                    .zip(out.chunks_exact_mut(ld))
                    .for_each(run);
            }
        }
        Input::Cols(xt) => {
            // `xt` is `[k, m]`: output row r is its column r.
            let run = |(j, dst): (usize, &mut [MaybeUninit<bf16>])| {
                let c0 = j * T;
                if c0 >= m {
                    return;
                }
                let cs = (m - c0).min(T);
                for r0 in (0..k).step_by(T) {
                    let rs = (k - r0).min(T);
                    // SAFETY: `available()` saw AVX-512F/BW/VL and AVX512-BF16; the block lies
                    // in `xt` and output rows c0 .. c0 + cs (of `ld` values) in `dst`.
                    unsafe {
                        imp::transpose_block(xt, m, r0, rs, c0, cs, dst.as_mut_ptr().cast(), ld)
                    }
                }
            };
            if par {
                out.par_chunks_mut(T * ld).enumerate().for_each(run);
            } else {
                out.chunks_mut(T * ld).enumerate().for_each(run);
            }
        }
    }
    // Rows below m have their k values converted and the rest zeroed; the rows past m are
    // zeroed.
}

/// Bytes of one tile.
const TILE_BYTES: usize = T * 64;

/// What every weight block of one call shares.
struct Ctx<'a> {
    /// The weight, `n` rows of `k` values.
    w: &'a [bf16],
    k: usize,
    /// The input's B tiles: for row block `j` and k block `kb`, tile `j * kbs + kb`, whose row
    /// `r` holds, for each of the block's 16 input rows, the pair of k values `2r, 2r + 1`.
    xt: &'a [u32],
    mt: usize,
    nt: usize,
    kbs: usize,
    m: usize,
    n: usize,
    bias: Option<&'a [f32]>,
    /// The weight's tiles are loaded where they lie, not copied per pass (`a_tiles`).
    in_place: bool,
}

/// The k blocks one pass covers; the first starts the sums from zero, the last writes `y`.
struct Pass {
    k0: usize,
    k1: usize,
    first: bool,
    last: bool,
    /// The first weight tile whose partial sums the task's buffer holds.
    part_i0: usize,
}

/// Weight rows `i0 * T ..` (two tiles' worth where there are) over k blocks `k0..k1`, as A
/// tiles `[kb - k0][tile]` of 16 rows by 32 values, zero past the weight's rows and k. Read in
/// place, sixteen rows at a large power-of-two stride fall in one L1 set; the copy, made once
/// per task and pass, is worth it where many input blocks reuse it.
fn a_tiles(ctx: &Ctx, i0: usize, tiles: usize, k0: usize, k1: usize, out: &mut Aligned<bf16>) {
    let tile = T * KB;
    let len = (k1 - k0) * tiles * tile;
    let (a, b) = ((k0 * KB).min(ctx.k), (k1 * KB).min(ctx.k));
    out.resize_zeroed(len);
    // Whole rows and whole k blocks overwrite every value; otherwise the rest must be zero.
    if (i0 + tiles) * T > ctx.n || b - a < (k1 - k0) * KB {
        out[..len].fill(bf16::ZERO);
    }
    for di in 0..tiles {
        for r in 0..T {
            let row = (i0 + di) * T + r;
            if row >= ctx.n {
                break;
            }
            let src = &ctx.w[row * ctx.k + a..row * ctx.k + b];
            let (whole, rest) = src.as_chunks::<KB>();
            // Fixed-size copies: a memmove call per 64 bytes cost more than the bytes.
            for (kb, piece) in whole.iter().enumerate() {
                let at = (kb * tiles + di) * tile + r * KB;
                let dst: &mut [bf16; KB] = (&mut out[at..at + KB]).try_into().expect("KB values");
                *dst = *piece;
            }
            if !rest.is_empty() {
                let at = (whole.len() * tiles + di) * tile + r * KB;
                out[at..at + rest.len()].copy_from_slice(rest);
            }
        }
    }
}

/// The input as B tiles (see `Ctx::xt`), rounded to bf16 (to nearest even, as torch does;
/// subnormals become zero, as in the tile unit itself), zero past `m` rows and `k` columns.
/// Row blocks are independent, so large inputs are converted on every thread.
fn b_tiles(x: Input, m: usize, k: usize, mt: usize, kbs: usize) -> Aligned<u32> {
    let tile_words = T * T;
    let stride = kbs * tile_words;
    let fill = |(j, tiles): (usize, &mut [MaybeUninit<u32>])| {
        let rows = T.min(m - j * T);
        for (kb, dst) in tiles.chunks_exact_mut(tile_words).enumerate() {
            match x {
                Input::Rows(x) => imp::input_tile(x, k, j * T, rows, kb, dst),
                Input::Cols(xt) => imp::input_tile_cols(xt, m, k, j * T, rows, kb, dst),
            }
        }
    };
    let par = m * k >= 1 << 16 && rayon::current_num_threads() > 1;
    // SAFETY: `input_tile` stores all 256 words of every tile.
    unsafe {
        Aligned::with_init(mt * stride, |out| match par {
            true => out.par_chunks_mut(stride).enumerate().for_each(fill),
            false => out.chunks_mut(stride).enumerate().for_each(fill),
        })
    }
}

#[cfg(all(target_arch = "x86_64", target_os = "linux"))]
#[path = "tiles.rs"]
mod imp;
#[cfg(not(all(target_arch = "x86_64", target_os = "linux")))]
#[path = "no_tiles.rs"]
mod imp;

#[cfg(test)]
mod tests {
    use candle_core::{DType, Device, Tensor};

    use super::*;

    /// The fused MLP input is bit for bit the two products and the GeGLU kernel after them:
    /// the same k sums per output, whether sliced or not.
    #[test]
    fn the_fused_geglu_input_equals_its_two_products_and_the_geglu() {
        if !available() {
            return;
        }
        let dev = Device::Cpu;
        // The suffix's unsliced shape (weights in place), and one made in two column slices,
        // the second ragged, with ragged k and n.
        for (m, k, n) in [(51, 1024, 4096), (300, 96, 7000)] {
            let x = Tensor::randn(0f32, 1.0, (1, m, k), &dev).unwrap();
            let w = || {
                Tensor::randn(0f32, 0.05, (n, k), &dev)
                    .unwrap()
                    .to_dtype(DType::BF16)
                    .unwrap()
            };
            let (wg, wu) = (w(), w());
            let got = geglu_linear(&x, &wg, &wu).unwrap().unwrap();
            let g = linear(&x, &wg, None).unwrap().unwrap();
            let u = linear(&x, &wu, None).unwrap().unwrap();
            let want = crate::cpu::ops::geglu(&g, &u).unwrap();
            assert_eq!(got.dims(), &[1, m, n]);
            let d = crate::compare::max_abs_diff("geglu", &got, &want).unwrap();
            assert_eq!(d, 0.0, "{m}x{k}x{n}");
        }
        let x = Tensor::zeros((2, 5), DType::F32, &dev).unwrap();
        let w = Tensor::zeros((4, 8), DType::BF16, &dev).unwrap();
        let err = geglu_linear(&x, &w, &w).unwrap_err().to_string();
        assert!(err.contains("width 8"), "{err}");
    }

    /// The same for SigLIP's MLP input: the product with its bias, then the GELU kernel.
    #[test]
    fn the_fused_gelu_input_equals_its_product_and_the_gelu() {
        if !available() {
            return;
        }
        let dev = Device::Cpu;
        // Unsliced, and the vision tower's 3-camera shape (two column slices, the second
        // ragged), with and without bias.
        for (m, k, n, with_bias) in [
            (51, 128, 512, true),
            (768, 1152, 4304, true),
            (300, 96, 7000, false),
        ] {
            let x = Tensor::randn(0f32, 1.0, (1, m, k), &dev).unwrap();
            let w = Tensor::randn(0f32, 0.05, (n, k), &dev)
                .unwrap()
                .to_dtype(DType::BF16)
                .unwrap();
            let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            let bias = with_bias.then_some(&b);
            let got = gelu_linear(&x, &w, bias).unwrap().unwrap();
            let want = crate::cpu::ops::gelu_tanh(&linear(&x, &w, bias).unwrap().unwrap()).unwrap();
            assert_eq!(got.dims(), &[1, m, n]);
            let d = crate::compare::max_abs_diff("gelu", &got, &want).unwrap();
            assert_eq!(d, 0.0, "{m}x{k}x{n}");
        }
        let x = Tensor::zeros((2, 8), DType::F32, &dev).unwrap();
        let w = Tensor::zeros((4, 8), DType::BF16, &dev).unwrap();
        let short = Tensor::zeros(3, DType::F32, &dev).unwrap();
        let err = gelu_linear(&x, &w, Some(&short)).unwrap_err().to_string();
        assert!(err.contains("bias of 3 values"), "{err}");
    }

    /// Every edge of the tiling (ragged rows, ragged k and n, one
    /// and two tiles each way, several k passes, with and without bias) against candle's f32
    /// matmul of the bf16-rounded operands.
    #[test]
    fn amx_linear_matches_the_f32_product_of_the_rounded_operands() {
        if !available() {
            eprintln!("no AMX on this CPU: the bf16 tile kernel is not used, nothing to test");
            return;
        }
        let dev = Device::Cpu;
        for (m, k, n, with_bias) in [
            (1, 32, 16, false),
            (7, 17, 33, true),
            (51, 128, 512, false),
            (51, 1024, 48, true),
            // Weight tiles read in place: the expert's down projection in one pass, and a k
            // long enough to need three passes all the same.
            (51, 4096, 96, true),
            (60, 16_384, 32, false),
            (16, 64, 16, true),
            (33, 588, 40, true),
            (144, 256, 1024, false),
            // 400 input rows need 25 tiles of B per k block: this one takes several passes.
            (400, 2048, 64, true),
            // An output over `SLICE_BYTES`, made in column slices, the last one ragged, and
            // each in several passes.
            (40, 1100, 52_500, true),
            // Past four input blocks (`weight_rows`): ragged input rows, k blocks and weight
            // tiles (an odd count of them, the last one partial) with a bias, and column slices.
            (333, 1000, 100, true),
            (100, 300, 30_000, true),
        ] {
            let x = Tensor::randn(0f32, 1.0, (1, m, k), &dev).unwrap();
            let w = Tensor::randn(0f32, 1.0, (n, k), &dev)
                .unwrap()
                .to_dtype(DType::BF16)
                .unwrap();
            let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            let got = linear(&x, &w, with_bias.then_some(&b)).unwrap().unwrap();
            let xr = x
                .to_dtype(DType::BF16)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap();
            let wf = w.to_dtype(DType::F32).unwrap();
            let mut want = xr
                .reshape((m, k))
                .unwrap()
                .matmul(&wf.t().unwrap())
                .unwrap();
            if with_bias {
                want = want.broadcast_add(&b).unwrap();
            }
            assert_eq!(got.dims(), &[1, m, n]);
            let got = got.reshape((m, n)).unwrap();
            let diff = crate::compare::max_abs_diff("amx", &got, &want).unwrap();
            assert!(diff < 1e-4 * (k as f32).sqrt(), "{m}x{k}x{n}: {diff}");
        }
        let w = Tensor::zeros((4, 8), DType::BF16, &dev).unwrap();
        let bad = Tensor::zeros((2, 5), DType::F32, &dev).unwrap();
        let err = linear(&bad, &w, None).unwrap_err().to_string();
        assert!(err.contains("width 8"), "{err}");
    }

    /// A weight laid out as tiles at load gives the products of its rows, bit for bit where
    /// those take the same roles (past four input blocks), within rounding elsewhere, for the
    /// plain product and both epilogues; and its rows come back unchanged.
    #[test]
    fn tiled_weights_give_the_products_of_their_rows() {
        if !available() {
            eprintln!("no AMX on this CPU: nothing to test");
            return;
        }
        let dev = Device::Cpu;
        for (m, k, n) in [
            (333, 1000, 100),
            (100, 300, 30_000),
            (80, 64, 48),
            (7, 17, 33),
            (51, 1024, 96),
        ] {
            let x = Tensor::randn(0f32, 1.0, (m, k), &dev).unwrap();
            let wf = Tensor::randn(0f32, 1.0, (n, k), &dev).unwrap();
            let w = wf.to_dtype(DType::BF16).unwrap();
            let u = Tensor::randn(0f32, 1.0, (n, k), &dev)
                .unwrap()
                .to_dtype(DType::BF16)
                .unwrap();
            let b = Tensor::randn(0f32, 1.0, n, &dev).unwrap();
            let tw = TiledWeight::new(&w).unwrap().unwrap();
            let tu = TiledWeight::new(&u).unwrap().unwrap();
            assert_eq!(tw.dims(), (n, k));
            assert_eq!(
                tw.to_tensor(&dev).unwrap().to_vec2::<bf16>().unwrap(),
                w.to_vec2::<bf16>().unwrap()
            );
            let from_f32 = TiledWeight::new(&wf).unwrap().unwrap();
            assert_eq!(
                from_f32.tiles[..],
                tw.tiles[..],
                "f32 weights are rounded to bf16"
            );
            let pairs = [
                (linear(&x, &w, Some(&b)), linear(&x, &tw, Some(&b))),
                (
                    gelu_linear(&x, &w, Some(&b)),
                    gelu_linear(&x, &tw, Some(&b)),
                ),
                (geglu_linear(&x, &w, &u), geglu_linear(&x, &tw, &tu)),
            ];
            for (i, (rows, tiles)) in pairs.into_iter().enumerate() {
                let (rows, tiles) = (rows.unwrap().unwrap(), tiles.unwrap().unwrap());
                assert_eq!(tiles.dims(), &[m, n]);
                let diff = crate::compare::max_abs_diff("tiled", &tiles, &rows).unwrap();
                let tol = if m > IN_PLACE_MAX_BLOCKS * T {
                    0.0
                } else {
                    1e-4 * (k as f32).sqrt()
                };
                assert!(diff <= tol, "{m}x{k}x{n}, product {i}: {diff}");
            }
        }
        let w = Tensor::zeros((32, 64), DType::BF16, &dev).unwrap();
        let tw = TiledWeight::new(&w).unwrap().unwrap();
        let bad = Tensor::zeros((2, 5), DType::F32, &dev).unwrap();
        let err = linear(&bad, &tw, None).unwrap_err().to_string();
        assert!(err.contains("width 64"), "{err}");
    }
}
