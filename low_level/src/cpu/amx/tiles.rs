//! The tile kernels themselves: AMX's tile instructions over the blocks `super` plans (x86-64
//! Linux, where `detect` finds the units and the kernel grants them).

use std::arch::asm;
use std::arch::x86_64::*;

use std::mem::MaybeUninit;

use super::{Ctx, Pass, KB, T};
use crate::cpu::buffer::OutPtr;

/// CPUID leaf 7: AMX-TILE (EDX bit 24), AMX-BF16 (EDX bit 22); then Linux's
/// `arch_prctl(ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA)`, without which the first tile
/// instruction faults.
pub(super) fn detect() -> bool {
    if !std::arch::is_x86_feature_detected!("avx512f")
        || !std::arch::is_x86_feature_detected!("avx512bf16")
    {
        return false;
    }
    let leaf7 = __cpuid_count(7, 0);
    if (leaf7.edx >> 24) & 1 == 0 || (leaf7.edx >> 22) & 1 == 0 {
        return false;
    }
    const SYS_ARCH_PRCTL: i64 = 158;
    const ARCH_REQ_XCOMP_PERM: i64 = 0x1023;
    const XFEATURE_XTILEDATA: i64 = 18;
    let ret: i64;
    // SAFETY: a plain system call; it only changes this process's XSAVE permissions.
    unsafe {
        asm!(
            "syscall",
            inlateout("rax") SYS_ARCH_PRCTL => ret,
            in("rdi") ARCH_REQ_XCOMP_PERM,
            in("rsi") XFEATURE_XTILEDATA,
            lateout("rcx") _,
            lateout("r11") _,
            options(nostack),
        );
    }
    ret == 0
}

/// Palette 1 with eight 16-row, 64-byte tiles: 0-3 accumulate, 4-5 hold weight rows,
/// 6-7 input rows.
#[repr(C, align(64))]
struct TileConfig {
    palette: u8,
    start_row: u8,
    reserved: [u8; 14],
    colsb: [u16; 16],
    rows: [u8; 16],
}

const CONFIG: TileConfig = TileConfig {
    palette: 1,
    start_row: 0,
    reserved: [0; 14],
    colsb: [64, 64, 64, 64, 64, 64, 64, 64, 0, 0, 0, 0, 0, 0, 0, 0],
    rows: [16, 16, 16, 16, 16, 16, 16, 16, 0, 0, 0, 0, 0, 0, 0, 0],
};

/// Loads tile `$t` from `$p` with a row stride of `$s` bytes.
macro_rules! load {
    ($t:literal, $p:expr, $s:expr) => {
        asm!(concat!("tileloadd tmm", $t, ", [{0} + {1}*1]"), in(reg) $p, in(reg) $s,
             options(nostack, readonly))
    };
}
macro_rules! store {
    ($t:literal, $p:expr) => {
        asm!(concat!("tilestored [{0} + {1}*1], tmm", $t), in(reg) $p, in(reg) 64usize,
             options(nostack))
    };
}
/// One k block of a 2 x 2 block of accumulators: `tmm0..3 += A_i · B_j` for the A tiles at
/// `$a0`, `$a1` (row stride `$astride` bytes) and the B tiles at `$b0`, `$b1` (64-byte
/// rows), skipping the second row or column of tiles where there is none.
macro_rules! dot_2x2 {
    ($a0:expr, $a1:expr, $astride:expr, $b0:expr, $b1:expr, $two_i:expr, $two_j:expr) => {
        load!("4", $a0, $astride);
        load!("6", $b0, 64usize);
        dot!("0", "4", "6");
        if $two_j {
            load!("7", $b1, 64usize);
            dot!("1", "4", "7");
        }
        if $two_i {
            load!("5", $a1, $astride);
            dot!("2", "5", "6");
            if $two_j {
                dot!("3", "5", "7");
            }
        }
    };
}
/// The four accumulators, stored one after another at `$p` (tiles of 256 f32).
macro_rules! store_acc {
    ($p:expr) => {
        store!("0", $p);
        store!("1", $p.add(T * T));
        store!("2", $p.add(2 * T * T));
        store!("3", $p.add(3 * T * T));
    };
}
/// `tmm$c += tmm$a · tmm$b` over bf16 pairs.
macro_rules! dot {
    ($c:literal, $a:literal, $b:literal) => {
        asm!(
            concat!("tdpbf16ps tmm", $c, ", tmm", $a, ", tmm", $b),
            options(nostack, nomem)
        )
    };
}

/// Weight rows `32 b .. 32 b + 32` against every input row over one pass's k blocks.
///
/// # Safety
/// AMX-TILE, AMX-BF16 and AVX-512F must be present and tile data permitted (`detect`);
/// no other task may write this block's columns of `out` or tiles of `part`.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn weight_block(ctx: &Ctx, pass: &Pass, b: usize, out: OutPtr, part: OutPtr) {
    let (i0, two_i) = (2 * b, 2 * b + 1 < ctx.nt);
    let ntiles = if two_i { 2 } else { 1 };
    let in_place = ctx.in_place;
    let (wtiles, wstride) = if in_place {
        (ctx.w.as_ptr().wrapping_add(i0 * T * ctx.k), ctx.k)
    } else {
        A_TILES.with_borrow_mut(|a| super::a_tiles(ctx, i0, ntiles, pass.k0, pass.k1, a));
        (A_TILES.with_borrow(|a| a.as_ptr()), 32)
    };
    let wtile = |di: usize, kb: usize| {
        if in_place {
            wtiles.wrapping_add(di * T * ctx.k + kb * 32)
        } else {
            wtiles.wrapping_add(((kb - pass.k0) * ntiles + di) * T * 32)
        }
    };
    let wbytes = wstride * 2;
    assert!(!in_place || ctx.w.len() >= (i0 + ntiles) * T * ctx.k);
    let js = ctx.kbs;
    assert!(ctx.xt.len() == ctx.mt * js * T * T && pass.k1 <= ctx.kbs);
    let xtile = |j: usize, kb: usize| ctx.xt.as_ptr().wrapping_add((j * js + kb) * T * T);
    assert!(pass.first && pass.last || (i0 + ntiles - pass.part_i0) * ctx.mt * T * T <= part.1);
    let ptile = |i: usize, j: usize| {
        part.0
            .wrapping_add(((i - pass.part_i0) * ctx.mt + j) * T * T)
    };
    let mut acc = Acc([0f32; 4 * T * T]);
    // SAFETY (all tile instructions below): the config describes 16 x 64-byte tiles; every
    // weight tile is 16 rows of 64 bytes inside the weight's block rows (asserted) or one
    // tile of this thread's `A_TILES` (filled above for this block and pass, and not
    // touched again until this call returns), every input tile one tile of
    // `ctx.xt`, every partial tile one tile of `part`, which holds the task's group of
    // weight tiles' (asserted) where it is used.
    unsafe {
        asm!("ldtilecfg [{0}]", in(reg) &CONFIG as *const TileConfig, options(nostack, readonly));
        for j0 in (0..ctx.mt).step_by(2) {
            let two_j = j0 + 1 < ctx.mt;
            if pass.first {
                asm!(
                    "tilezero tmm0",
                    "tilezero tmm1",
                    "tilezero tmm2",
                    "tilezero tmm3",
                    options(nostack, nomem)
                );
            } else {
                load!("0", ptile(i0, j0), 64usize);
                if two_j {
                    load!("1", ptile(i0, j0 + 1), 64usize);
                }
                if two_i {
                    load!("2", ptile(i0 + 1, j0), 64usize);
                }
                if two_i && two_j {
                    load!("3", ptile(i0 + 1, j0 + 1), 64usize);
                }
            }
            for kb in pass.k0..pass.k1 {
                dot_2x2!(
                    wtile(0, kb),
                    wtile(1, kb),
                    wbytes,
                    xtile(j0, kb),
                    xtile(j0 + 1, kb),
                    two_i,
                    two_j
                );
            }
            if !pass.last {
                store!("0", ptile(i0, j0));
                if two_j {
                    store!("1", ptile(i0, j0 + 1));
                }
                if two_i {
                    store!("2", ptile(i0 + 1, j0));
                }
                if two_i && two_j {
                    store!("3", ptile(i0 + 1, j0 + 1));
                }
                continue;
            }
            let a = acc.0.as_mut_ptr();
            store_acc!(a);
            write_acc(ctx, &acc, i0, two_i, j0, two_j, out);
        }
        asm!("tilerelease", options(nostack, nomem));
    }
}

/// Weight tiles `2 b, 2 b + 1` against every input block over one pass, with the roles of
/// [`weight_block`]'s tiles swapped ([`super::weight_rows`]): the input's row tiles are the
/// A tiles, this block's weight rows are laid out as B tiles for the pass, and the four
/// accumulators `y[j][i]` start from the bias (or the pass before's partial sums) and are
/// stored into `y` by the tile unit, through `acc` only at ragged edges.
///
/// # Safety
/// AMX-TILE, AMX-BF16 and AVX-512F must be present and tile data permitted (`detect`);
/// no other task may write this block's columns of `out` or tiles of `part`.
#[target_feature(enable = "avx512f,avx512bw")]
pub(super) unsafe fn rows_weight_block(
    ctx: &super::RowsWeightCtx,
    pass: &Pass,
    b: usize,
    out: OutPtr,
    part: OutPtr,
) {
    let (i0, two_i) = (2 * b, 2 * b + 1 < ctx.nt);
    let ntiles = if two_i { 2 } else { 1 };
    let js = ctx.kbs;
    assert!(ctx.xr.len() == ctx.mt * js * T * T && pass.k1 <= ctx.kbs);
    assert!(out.1 == ctx.m * ctx.n);
    assert!(pass.first && pass.last || (i0 + ntiles - pass.part_i0) * ctx.mt * T * T <= part.1);
    // Tile (di, kb) of this block: where the tiles were laid out at load, at its place
    // among them; otherwise laid out now for this pass, in this thread's `W_TILES`.
    let (wtiles, tiled) = match ctx.w {
        super::WeightRef::Tiled(t) => {
            assert!(t.len() == ctx.nt * ctx.kbs * T * T);
            (t.as_ptr(), true)
        }
        super::WeightRef::Rows(w) => {
            assert!(w.len() == ctx.n * ctx.k);
            W_TILES.with_borrow_mut(|wt| {
                wt.resize_zeroed((pass.k1 - pass.k0) * ntiles * T * T);
                for kb in pass.k0..pass.k1 {
                    for di in 0..ntiles {
                        let at = ((kb - pass.k0) * ntiles + di) * T * T;
                        let tile: &mut [u32] = &mut wt[at..at + T * T];
                        // SAFETY: AVX-512F/BW (this function's features); the tile lies in
                        // `wt`, whose words `weight_tile` only writes.
                        unsafe {
                            let tile = &mut *(tile as *mut [u32] as *mut [MaybeUninit<u32>]);
                            weight_tile(w, ctx.k, ctx.n, (i0 + di) * T, kb, tile)
                        };
                    }
                }
            });
            (W_TILES.with_borrow(|wt| wt.as_ptr()), false)
        }
    };
    let wtile = |di: usize, kb: usize| match tiled {
        true => wtiles.wrapping_add(((i0 + di) * ctx.kbs + kb) * T * T),
        false => wtiles.wrapping_add(((kb - pass.k0) * ntiles + di) * T * T),
    };
    let xtile = |j: usize, kb: usize| ctx.xr.as_ptr().wrapping_add((j * js + kb) * T * T);
    let ptile = |i: usize, j: usize| {
        part.0
            .wrapping_add(((i - pass.part_i0) * ctx.mt + j) * T * T)
    };
    // The bias of each weight tile as a tile of 16 equal rows, for the first pass to load.
    let mut bias = Acc([0f32; 4 * T * T]);
    if let (Some(bv), true) = (ctx.bias, pass.first) {
        for di in 0..ntiles {
            let n0 = (i0 + di) * T;
            let cols = (ctx.n - n0).min(T);
            for r in 0..T {
                bias.0[(di * T + r) * T..][..cols].copy_from_slice(&bv[n0..n0 + cols]);
            }
        }
    }
    let bias_tile = |di: usize| bias.0.as_ptr().wrapping_add(di * T * T);
    let ybytes = ctx.n * 4;
    let mut acc = Acc([0f32; 4 * T * T]);
    // SAFETY (all tile instructions below): the config describes 16 x 64-byte tiles; every
    // A tile is one tile of `ctx.xr` (asserted), every B tile one tile of the tiled weight
    // (asserted) or of this thread's `W_TILES` (filled above for this block and pass, and
    // not touched again until this call returns), every partial tile one tile of `part`, which holds the task's group of
    // weight tiles' (asserted); a tile stored into `out` covers 16 whole rows of 16 columns
    // of `y` inside it (checked per tile), the others go to `acc`.
    unsafe {
        asm!("ldtilecfg [{0}]", in(reg) &CONFIG as *const TileConfig, options(nostack, readonly));
        for j0 in (0..ctx.mt).step_by(2) {
            let two_j = j0 + 1 < ctx.mt;
            // Accumulator t is y block (j0 + t / 2, i0 + t % 2).
            if !pass.first {
                load!("0", ptile(i0, j0), 64usize);
                if two_i {
                    load!("1", ptile(i0 + 1, j0), 64usize);
                }
                if two_j {
                    load!("2", ptile(i0, j0 + 1), 64usize);
                }
                if two_i && two_j {
                    load!("3", ptile(i0 + 1, j0 + 1), 64usize);
                }
            } else if ctx.bias.is_some() {
                load!("0", bias_tile(0), 64usize);
                load!("1", bias_tile(1), 64usize);
                load!("2", bias_tile(0), 64usize);
                load!("3", bias_tile(1), 64usize);
            } else {
                asm!(
                    "tilezero tmm0",
                    "tilezero tmm1",
                    "tilezero tmm2",
                    "tilezero tmm3",
                    options(nostack, nomem)
                );
            }
            for kb in pass.k0..pass.k1 {
                dot_2x2!(
                    xtile(j0, kb),
                    xtile(j0 + 1, kb),
                    64usize,
                    wtile(0, kb),
                    wtile(1, kb),
                    two_j,
                    two_i
                );
            }
            if !pass.last {
                store!("0", ptile(i0, j0));
                if two_i {
                    store!("1", ptile(i0 + 1, j0));
                }
                if two_j {
                    store!("2", ptile(i0, j0 + 1));
                }
                if two_i && two_j {
                    store!("3", ptile(i0 + 1, j0 + 1));
                }
                continue;
            }
            // Where a y block lies whole in y, the tile unit stores it there.
            let whole = |i: usize, j: usize| (j + 1) * T <= ctx.m && (i + 1) * T <= ctx.n;
            let at = |i: usize, j: usize| out.0.wrapping_add(j * T * ctx.n + i * T);
            let mut ragged = false;
            macro_rules! put {
                ($t:literal, $i:expr, $j:expr, $slot:expr) => {
                    if whole($i, $j) {
                        asm!(concat!("tilestored [{0} + {1}*1], tmm", $t), in(reg) at($i, $j),
                             in(reg) ybytes, options(nostack));
                    } else {
                        store!($t, acc.0.as_mut_ptr().add($slot * T * T));
                        ragged = true;
                    }
                };
            }
            put!("0", i0, j0, 0);
            if two_i {
                put!("1", i0 + 1, j0, 1);
            }
            if two_j {
                put!("2", i0, j0 + 1, 2);
            }
            if two_i && two_j {
                put!("3", i0 + 1, j0 + 1, 3);
            }
            if ragged {
                for (t, (di, dj)) in [(0, 0), (1, 0), (0, 1), (1, 1)].into_iter().enumerate() {
                    let (i, j) = (i0 + di, j0 + dj);
                    if (di == 1 && !two_i) || (dj == 1 && !two_j) || whole(i, j) {
                        continue;
                    }
                    let (rows, cols) = ((ctx.m - j * T).min(T), (ctx.n - i * T).min(T));
                    for r in 0..rows {
                        let src = &acc.0[(t * T + r) * T..][..cols];
                        let dst = at(i, j).add(r * ctx.n);
                        std::ptr::copy_nonoverlapping(src.as_ptr(), dst, cols);
                    }
                }
            }
        }
        asm!("tilerelease", options(nostack, nomem));
    }
}

/// Weight rows `row0 .. row0 + 16` (those below `n`) of `w` (`[n, k]` bf16) at k block
/// `kb` as one B tile in `dst`: its row `r` holds, for each of the 16 weight rows, the
/// pair of k values `2r, 2r + 1` (the transpose of the 16 x 16 pairs), zero past `n` rows
/// and `k` columns.
///
/// # Safety
/// AVX-512F and AVX-512BW must be present.
#[target_feature(enable = "avx512f,avx512bw")]
pub(super) unsafe fn weight_tile(
    w: &[half::bf16],
    k: usize,
    n: usize,
    row0: usize,
    kb: usize,
    dst: &mut [MaybeUninit<u32>],
) {
    let k0 = kb * KB;
    let kn = (k - k0).min(KB);
    let rows = (n - row0).min(T);
    assert!(k0 < k && (row0 + rows) * k <= w.len() && dst.len() == T * T);
    let mask: __mmask32 = if kn == KB { u32::MAX } else { (1u32 << kn) - 1 };
    let mut r = [_mm512_setzero_ps(); T];
    for (c, v) in r.iter_mut().enumerate().take(rows) {
        // SAFETY: row row0 + c has k values from (row0 + c) * k inside `w` (asserted); the
        // mask stops at its k - k0 values past k0.
        unsafe {
            let p = w.as_ptr().add((row0 + c) * k + k0) as *const i16;
            *v = _mm512_castsi512_ps(_mm512_maskz_loadu_epi16(mask, p));
        }
    }
    let r = transpose(r);
    for (q, v) in r.iter().enumerate() {
        // SAFETY: `dst` holds 256 words (asserted).
        unsafe { _mm512_storeu_ps(dst.as_mut_ptr().add(q * T) as *mut f32, *v) };
    }
}

/// Rows `row0 .. row0 + rows` of `x` (row stride `k`) at k block `kb` as one A tile in
/// `dst`, rounded to bf16 as in [`input_tile`]: 16 rows of 32 values, zero past `rows`
/// and `k`.
pub(super) fn row_tile(
    x: &[f32],
    k: usize,
    row0: usize,
    rows: usize,
    kb: usize,
    dst: &mut [MaybeUninit<u32>],
) {
    let k0 = kb * KB;
    assert!(rows <= T && k0 < k && (row0 + rows) * k <= x.len() && dst.len() == T * T);
    // SAFETY: `available()` (which gates every caller) saw AVX-512F and AVX512-BF16; the
    // bounds are asserted above.
    unsafe { row_tile_avx512(x, k, row0, rows, k0, dst) }
}

#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn row_tile_avx512(
    x: &[f32],
    k: usize,
    row0: usize,
    rows: usize,
    k0: usize,
    dst: &mut [MaybeUninit<u32>],
) {
    // SAFETY: as the caller's bounds.
    let r = unsafe { rounded_rows(x, k, row0, rows, k0) };
    for (c, v) in r.iter().enumerate() {
        // SAFETY: `dst` holds 256 words (asserted by the caller).
        unsafe { _mm512_storeu_ps(dst.as_mut_ptr().add(c * T) as *mut f32, *v) };
    }
}

/// Rows `row0 .. row0 + rows` of `x` at k block `k0`, each row's 32 values rounded to bf16
/// pairs in one vector (zero past `rows` and `k`): an A tile as it is, a B tile transposed.
///
/// # Safety
/// Rows `row0 .. row0 + rows` of `k` values lie inside `x`, `k0 < k`, and the CPU has
/// AVX-512F and AVX512-BF16.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn rounded_rows(x: &[f32], k: usize, row0: usize, rows: usize, k0: usize) -> [__m512; T] {
    let kn = (k - k0).min(KB);
    let bits = |n: usize| -> __mmask16 {
        if n >= 16 {
            0xffff
        } else {
            ((1u32 << n) - 1) as __mmask16
        }
    };
    let (m0, m1) = (bits(kn), bits(kn.saturating_sub(16)));
    let mut r = [_mm512_setzero_ps(); T];
    for (c, v) in r.iter_mut().enumerate().take(rows) {
        // SAFETY: row row0 + c has k values from (row0 + c) * k inside `x` (the caller's
        // contract); the masks stop at its k - k0 values past k0.
        unsafe {
            let p = x.as_ptr().add((row0 + c) * k + k0);
            let a = _mm512_maskz_loadu_ps(m0, p);
            let b = _mm512_maskz_loadu_ps(m1, p.add(16.min(kn)));
            *v = std::mem::transmute::<__m512bh, __m512>(_mm512_cvtne2ps_pbh(b, a));
        }
    }
    r
}

/// The four accumulator tiles of weight tiles `i0, i0 + 1` by input tiles `j0, j0 + 1`,
/// as stored in `acc`, into `out` (those that exist).
///
/// # Safety
/// As [`write_block`].
#[target_feature(enable = "avx512f")]
unsafe fn write_acc(
    ctx: &Ctx,
    acc: &Acc,
    i0: usize,
    two_i: bool,
    j0: usize,
    two_j: bool,
    out: OutPtr,
) {
    for (t, (di, dj)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
        if (dj == 1 && !two_j) || (di == 1 && !two_i) {
            continue;
        }
        // SAFETY: the caller's contract.
        unsafe {
            write_block(
                ctx,
                &acc.0[t * T * T..(t + 1) * T * T],
                i0 + di,
                j0 + dj,
                out,
            )
        };
    }
}

/// Rows `32 i .. 32 i + 32` of `y = a bᵀ` ([`super::matmul_nt`]): for each pair of
/// column tiles, four accumulators over every k block, copied into `y` row by row.
///
/// # Safety
/// AMX-TILE, AMX-BF16 and AVX-512F must be present and tile data permitted (`detect`);
/// no other task may write these rows of `out`.
#[target_feature(enable = "avx512f")]
pub(super) unsafe fn rows_block(ctx: &super::RowsCtx, i: usize, out: OutPtr) {
    let (i0, two_i) = (2 * i, 2 * i + 1 < ctx.mt);
    let lda = ctx.kbs * KB;
    let js = ctx.kbs;
    assert!(ctx.a.len() == ctx.mt * T * lda && ctx.bt.len() == ctx.nt * js * T * T);
    assert!(out.1 == ctx.m * ctx.n);
    let atile = |di: usize, kb: usize| ctx.a.as_ptr().wrapping_add((i0 + di) * T * lda + kb * KB);
    let btile = |j: usize, kb: usize| ctx.bt.as_ptr().wrapping_add((j * js + kb) * T * T);
    let abytes = lda * 2;
    let mut acc = Acc([0f32; 4 * T * T]);
    // SAFETY (all tile instructions below): the config describes 16 x 64-byte tiles; every
    // A tile is 16 rows of 64 bytes inside the padded `a` (asserted), every B tile one tile
    // of `bt`; the tile stores go to `acc`, and its rows to this task's rows of `y`, masked
    // at `n` columns and stopped at `m` rows.
    unsafe {
        asm!("ldtilecfg [{0}]", in(reg) &CONFIG as *const TileConfig, options(nostack, readonly));
        for j0 in (0..ctx.nt).step_by(2) {
            let two_j = j0 + 1 < ctx.nt;
            asm!(
                "tilezero tmm0",
                "tilezero tmm1",
                "tilezero tmm2",
                "tilezero tmm3",
                options(nostack, nomem)
            );
            for kb in 0..ctx.kbs {
                dot_2x2!(
                    atile(0, kb),
                    atile(1, kb),
                    abytes,
                    btile(j0, kb),
                    btile(j0 + 1, kb),
                    two_i,
                    two_j
                );
            }
            let a = acc.0.as_mut_ptr();
            store_acc!(a);
            for (t, (di, dj)) in [(0, 0), (0, 1), (1, 0), (1, 1)].into_iter().enumerate() {
                if (dj == 1 && !two_j) || (di == 1 && !two_i) {
                    continue;
                }
                let (r0, c0) = ((i0 + di) * T, (j0 + dj) * T);
                let (rows, cols) = ((ctx.m - r0).min(T), (ctx.n - c0).min(T));
                let mask: __mmask16 = if cols == T {
                    0xffff
                } else {
                    ((1u32 << cols) - 1) as __mmask16
                };
                let tile = a.add(t * T * T);
                for r in 0..rows {
                    let v = _mm512_loadu_ps(tile.add(r * T));
                    _mm512_mask_storeu_ps(out.0.add((r0 + r) * ctx.n + c0), mask, v);
                }
            }
        }
        asm!("tilerelease", options(nostack, nomem));
    }
}

thread_local! {
    /// The weight block of the pass a thread is working on (`a_tiles`), kept between
    /// calls so it is allocated once per thread.
    static A_TILES: std::cell::RefCell<super::Aligned<half::bf16>> = const { std::cell::RefCell::new(super::Aligned::new()) };
    /// The same as B tiles (`rows_weight_block`).
    static W_TILES: std::cell::RefCell<super::Aligned<u32>> = const { std::cell::RefCell::new(super::Aligned::new()) };
}

/// Four accumulator tiles stored for the transpose, cache-line aligned for the tile stores.
#[repr(C, align(64))]
struct Acc([f32; 4 * T * T]);

/// The `yᵀ` tile of weight block `i` and input block `j`, transposed into `y` with the bias.
#[target_feature(enable = "avx512f")]
unsafe fn write_block(ctx: &Ctx, tile: &[f32], i: usize, j: usize, out: OutPtr) {
    let (n0, m0) = (i * T, j * T);
    let cols = (ctx.n - n0).min(T);
    let rows = (ctx.m - m0).min(T);
    assert!(tile.len() == T * T && (m0 + rows - 1) * ctx.n + n0 + cols <= out.1);
    let mask: __mmask16 = if cols == T {
        0xffff
    } else {
        ((1u32 << cols) - 1) as __mmask16
    };
    // SAFETY: the tile is 256 values; the bias has n values and the mask stops at `cols`;
    // row m0 + c < m of y has its columns n0..n0 + cols inside `out` (asserted) and they
    // belong to this task.
    unsafe {
        let r: [__m512; T] = std::array::from_fn(|q| _mm512_loadu_ps(tile.as_ptr().add(q * T)));
        let r = transpose(r);
        let bias = match ctx.bias {
            Some(b) => _mm512_maskz_loadu_ps(mask, b.as_ptr().add(n0)),
            None => _mm512_setzero_ps(),
        };
        for (c, v) in r.iter().enumerate().take(rows) {
            _mm512_mask_storeu_ps(
                out.0.add((m0 + c) * ctx.n + n0),
                mask,
                _mm512_add_ps(*v, bias),
            );
        }
    }
}

/// Rows `row0 .. row0 + rows` of `x` (row stride `k`) at k block `kb` as one B tile in
/// `dst`: each row's 32 values rounded to bf16 are 16 pairs, and the tile is the transpose
/// of those 16 x 16 pairs.
pub(super) fn input_tile(
    x: &[f32],
    k: usize,
    row0: usize,
    rows: usize,
    kb: usize,
    dst: &mut [MaybeUninit<u32>],
) {
    let k0 = kb * KB;
    assert!(rows <= T && k0 < k && (row0 + rows) * k <= x.len() && dst.len() == T * T);
    // SAFETY: `available()` (which gates every caller) saw AVX-512F and AVX512-BF16; the
    // bounds are asserted above.
    unsafe { input_tile_avx512(x, k, row0, rows, k0, dst) }
}

#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn input_tile_avx512(
    x: &[f32],
    k: usize,
    row0: usize,
    rows: usize,
    k0: usize,
    dst: &mut [MaybeUninit<u32>],
) {
    // SAFETY: as the caller's bounds.
    let r = unsafe { rounded_rows(x, k, row0, rows, k0) };
    let r = transpose(r);
    for (q, v) in r.iter().enumerate() {
        // SAFETY: `dst` holds 256 words (asserted by the caller).
        unsafe { _mm512_storeu_ps(dst.as_mut_ptr().add(q * T) as *mut f32, *v) };
    }
}

/// Rows `row0 .. row0 + rows` of `x` at k block `kb` as one B tile, where `x` is stored
/// transposed (`xt`, `[k, m]` row-major): the tile's row `r` holds, for each of the 16
/// rows, the k values `2r, 2r + 1`, which are two rows of `xt` interleaved.
#[allow(clippy::too_many_arguments)]
pub(super) fn input_tile_cols(
    xt: &[f32],
    m: usize,
    k: usize,
    row0: usize,
    rows: usize,
    kb: usize,
    dst: &mut [MaybeUninit<u32>],
) {
    let k0 = kb * KB;
    assert!(rows <= T && row0 + rows <= m && k0 < k && xt.len() == k * m && dst.len() == T * T);
    // SAFETY: `available()` (which gates every caller) saw AVX-512F/BW and AVX512-BF16;
    // the bounds are asserted above.
    unsafe { input_tile_cols_avx512(xt, m, k, row0, rows, k0, dst) }
}

#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn input_tile_cols_avx512(
    xt: &[f32],
    m: usize,
    k: usize,
    row0: usize,
    rows: usize,
    k0: usize,
    dst: &mut [MaybeUninit<u32>],
) {
    let mask: __mmask16 = if rows == T {
        0xffff
    } else {
        ((1u32 << rows) - 1) as __mmask16
    };
    // bf16 lane 2c takes element c of the first row, lane 2c + 1 element c of the second
    // (which `cvtne2ps_pbh` put at 16 + c).
    let idx: [i16; 32] = std::array::from_fn(|l| ((l % 2) * 16 + l / 2) as i16);
    // SAFETY: a 64-byte load of a 32-element i16 array.
    let idx = unsafe { _mm512_loadu_si512(idx.as_ptr().cast()) };
    let zero = _mm512_setzero_ps();
    for r in 0..T {
        let (ka, kb) = (k0 + 2 * r, k0 + 2 * r + 1);
        // SAFETY: rows ka, kb < k of xt hold m values, of which row0 .. row0 + rows are
        // asserted in bounds; the mask stops there.
        let (a, b) = unsafe {
            (
                if ka < k {
                    _mm512_maskz_loadu_ps(mask, xt.as_ptr().add(ka * m + row0))
                } else {
                    zero
                },
                if kb < k {
                    _mm512_maskz_loadu_ps(mask, xt.as_ptr().add(kb * m + row0))
                } else {
                    zero
                },
            )
        };
        let pairs = std::mem::transmute::<__m512bh, __m512i>(_mm512_cvtne2ps_pbh(b, a));
        let v = _mm512_permutexvar_epi16(idx, pairs);
        // SAFETY: `dst` holds 256 words (asserted by the caller); row r is words 16r..16r+16.
        unsafe { _mm512_storeu_si512(dst.as_mut_ptr().add(r * T).cast(), v) };
    }
}

/// `src` rounded to bf16, 16 values at a time.
///
/// # Safety
/// AVX-512F and AVX512-BF16 must be present; `dst` must be as long as `src`.
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx512vl")]
pub(super) unsafe fn round_bf16(src: &[f32], dst: &mut [MaybeUninit<half::bf16>]) {
    assert!(src.len() == dst.len());
    let (sp, dp) = (src.as_ptr(), dst.as_mut_ptr() as *mut i16);
    for i in (0..src.len()).step_by(T) {
        let n = (src.len() - i).min(T);
        let mask: __mmask16 = if n == T {
            0xffff
        } else {
            ((1u32 << n) - 1) as __mmask16
        };
        // SAFETY: the mask stops the load and the store at the slices' ends.
        unsafe {
            let v = _mm512_maskz_loadu_ps(mask, sp.add(i));
            let b: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(v));
            _mm256_mask_storeu_epi16(dp.add(i), mask, b);
        }
    }
}

/// Rows `r0 .. r0 + rs`, columns `c0 .. c0 + cs` (each at most 16) of the `[_, cols]`
/// row-major `src`, transposed and rounded to bf16 into `dst`, which points at output row
/// `c0` of a result whose rows are `ld` values apart.
///
/// # Safety
/// AVX-512F/BW/VL and AVX512-BF16 must be present; the block must lie in `src` and output
/// rows `c0 .. c0 + cs` in `dst`.
#[allow(clippy::too_many_arguments)]
#[target_feature(enable = "avx512f,avx512bf16,avx512bw,avx512vl")]
pub(super) unsafe fn transpose_block(
    src: &[f32],
    cols: usize,
    r0: usize,
    rs: usize,
    c0: usize,
    cs: usize,
    dst: *mut i16,
    ld: usize,
) {
    assert!(rs <= T && cs <= T && (r0 + rs - 1) * cols + c0 + cs <= src.len());
    let bits = |n: usize| -> __mmask16 {
        if n >= T {
            0xffff
        } else {
            ((1u32 << n) - 1) as __mmask16
        }
    };
    let (cmask, rmask) = (bits(cs), bits(rs));
    let mut v = [_mm512_setzero_ps(); T];
    for (r, row) in v.iter_mut().enumerate().take(rs) {
        // SAFETY: row r0 + r has columns c0 .. c0 + cs inside `src` (asserted).
        *row = unsafe { _mm512_maskz_loadu_ps(cmask, src.as_ptr().add((r0 + r) * cols + c0)) };
    }
    let t = transpose(v);
    for (c, col) in t.iter().enumerate().take(cs) {
        // SAFETY: output row c (of this block's cs) has values r0 .. r0 + rs in `dst` (the
        // caller's contract); the mask stops at rs of them.
        unsafe {
            let b: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(*col));
            _mm256_mask_storeu_epi16(dst.add(c * ld + r0), rmask, b);
        }
    }
}

/// The lanes a round of `transpose` takes from each of a row pair: round `b` exchanges the
/// elements whose row and column differ in bit `b`.
const fn swap_lanes(bit: usize, upper: bool) -> [i32; T] {
    let mut out = [0i32; T];
    let mut c = 0;
    while c < T {
        out[c] = match (c & bit == 0, upper) {
            (true, false) => c as i32,
            (false, false) => (T + c - bit) as i32,
            (true, true) => (c + bit) as i32,
            (false, true) => (T + c) as i32,
        };
        c += 1;
    }
    out
}

const SWAPS: [([i32; T], [i32; T]); 4] = [
    (swap_lanes(1, false), swap_lanes(1, true)),
    (swap_lanes(2, false), swap_lanes(2, true)),
    (swap_lanes(4, false), swap_lanes(4, true)),
    (swap_lanes(8, false), swap_lanes(8, true)),
];

/// In-register 16x16 transpose: four rounds of one two-source permute per row.
#[inline]
#[target_feature(enable = "avx512f")]
fn transpose(mut r: [__m512; T]) -> [__m512; T] {
    for (round, (lo, hi)) in SWAPS.iter().enumerate() {
        let bit = 1 << round;
        // SAFETY: loads of two 16-lane constant arrays.
        let (lo, hi) = unsafe {
            (
                _mm512_loadu_si512(lo.as_ptr().cast()),
                _mm512_loadu_si512(hi.as_ptr().cast()),
            )
        };
        for row in 0..T {
            if row & bit == 0 {
                let (a, b) = (r[row], r[row | bit]);
                r[row] = _mm512_permutex2var_ps(a, lo, b);
                r[row | bit] = _mm512_permutex2var_ps(a, hi, b);
            }
        }
    }
    r
}
