//! The buffers the CPU kernels share: uninitialised vectors for outputs written in full,
//! 64-byte aligned scratch for the tile units, an output pointer that parallel tasks write
//! disjoint parts of, and the checks of a linear layer's bias and input width.

use std::mem::MaybeUninit;

use candle_core::Tensor;
use half::bf16;

use crate::error::{Error, Result};

/// An uninitialised vector of `len` values, for outputs that are written in full.
pub(crate) fn uninit_vec<E>(len: usize) -> Vec<MaybeUninit<E>> {
    let mut v = Vec::with_capacity(len);
    // SAFETY: `MaybeUninit` elements need no initialisation.
    unsafe { v.set_len(len) };
    v
}

/// # Safety
/// Every element of `v` must have been written (as `matmul` writes all of its outputs).
pub(crate) unsafe fn init_vec<E>(v: Vec<MaybeUninit<E>>) -> Vec<E> {
    // SAFETY: the caller's contract.
    unsafe { assume_init(v) }
}

/// The tile rows' alignment: 64 bytes.
#[repr(C, align(64))]
#[derive(Clone, Copy)]
struct Line([u8; 64]);

/// Values for which every bit pattern, zero included, is a valid value.
pub(crate) trait Plain: Copy {}
impl Plain for u32 {}
impl Plain for f32 {}
impl Plain for bf16 {}
impl<E: Copy> Plain for MaybeUninit<E> {}

/// `len` values in 64-byte aligned memory: the tile kernels' operands and partial sums. A tile
/// whose rows straddle cache lines is loaded as 32 lines instead of 16: with the 16-byte
/// alignment `Vec` gets from malloc, the tile loop of a 816 x 480 x 2048 product ran at 0.71
/// TFLOP/s per core, and at 1.77 with its operands aligned (`tmp` test of this change).
pub(crate) struct Aligned<E> {
    lines: Vec<MaybeUninit<Line>>,
    len: usize,
    _values: std::marker::PhantomData<E>,
}

impl<E: Plain> Aligned<E> {
    /// An empty buffer (for the thread-local scratch buffers).
    pub(crate) const fn new() -> Self {
        Aligned {
            lines: Vec::new(),
            len: 0,
            _values: std::marker::PhantomData,
        }
    }

    fn lines_for(len: usize) -> usize {
        (len * std::mem::size_of::<E>()).div_ceil(64)
    }

    /// Makes this `len` values long, reallocating (zeroed) only to grow: a scratch buffer's
    /// values are its users' to overwrite.
    pub(crate) fn resize_zeroed(&mut self, len: usize) {
        if Self::lines_for(len) > self.lines.len() {
            self.lines = vec![MaybeUninit::new(Line([0; 64])); Self::lines_for(len)];
        }
        self.len = len;
    }

    /// # Safety
    /// `init` must write each of the `len` values.
    pub(crate) unsafe fn with_init(len: usize, init: impl FnOnce(&mut [MaybeUninit<E>])) -> Self {
        let mut a = Aligned {
            lines: uninit_vec(Self::lines_for(len)),
            len,
            _values: std::marker::PhantomData,
        };
        // SAFETY: the lines hold at least `len` values of E, which needs no more alignment
        // than 64; `MaybeUninit` values need no initialisation.
        init(unsafe { std::slice::from_raw_parts_mut(a.lines.as_mut_ptr().cast(), len) });
        a
    }
}

impl<E: Copy> Aligned<MaybeUninit<E>> {
    /// `len` values to be written: buffers a kernel fills in full.
    pub(crate) fn uninit(len: usize) -> Self {
        Aligned {
            lines: uninit_vec(Self::lines_for(len)),
            len,
            _values: std::marker::PhantomData,
        }
    }
}

impl<E: Plain> std::ops::Deref for Aligned<E> {
    type Target = [E];
    fn deref(&self) -> &[E] {
        // SAFETY: every value was written (`with_init`'s contract) or zeroed; E is plain.
        unsafe { std::slice::from_raw_parts(self.lines.as_ptr().cast(), self.len) }
    }
}

impl<E: Plain> std::ops::DerefMut for Aligned<E> {
    fn deref_mut(&mut self) -> &mut [E] {
        // SAFETY: as for `deref`.
        unsafe { std::slice::from_raw_parts_mut(self.lines.as_mut_ptr().cast(), self.len) }
    }
}

/// # Safety
/// Every element of `v` must be initialised.
pub(crate) unsafe fn assume_init<E>(v: Vec<MaybeUninit<E>>) -> Vec<E> {
    let mut v = std::mem::ManuallyDrop::new(v);
    let (ptr, len, cap) = (v.as_mut_ptr(), v.len(), v.capacity());
    // SAFETY: same allocation, length and capacity; `MaybeUninit<E>` has `E`'s layout, and the
    // caller vouches that every element is initialised.
    unsafe { Vec::from_raw_parts(ptr.cast::<E>(), len, cap) }
}

/// An output buffer shared by parallel tasks (panels, weight blocks, row blocks of heads), each
/// writing only its own elements, so they reach it through raw pointers (no two `&mut` slices
/// of it exist at once): the pointer and the buffer's length.
#[derive(Clone, Copy)]
pub(crate) struct OutPtr(pub(crate) *mut f32, pub(crate) usize);

// SAFETY: the tasks sharing it write disjoint elements.
unsafe impl Send for OutPtr {}
// SAFETY: as above.
unsafe impl Sync for OutPtr {}

/// A place in the output and how many values follow it.
#[derive(Clone, Copy)]
pub(crate) struct OutAt(pub(crate) *mut f32, pub(crate) usize);

impl OutPtr {
    pub(crate) fn at(&self, start: usize) -> OutAt {
        assert!(start <= self.1, "output offset {start} past {}", self.1);
        OutAt(self.0.wrapping_add(start), self.1 - start)
    }
}

/// A linear layer's bias as f32 values, checked against its `n` outputs (for `packed` and
/// `amx`).
pub(crate) fn bias_values(bias: Option<&Tensor>, n: usize) -> Result<Option<Vec<f32>>> {
    let Some(b) = bias else { return Ok(None) };
    let b: Vec<f32> = b.to_dtype(candle_core::DType::F32)?.to_vec1()?;
    if b.len() != n {
        return Err(Error::Input(format!(
            "bias of {} values for a weight of {n} outputs",
            b.len()
        )));
    }
    Ok(Some(b))
}

/// That `x`'s last dimension is a linear layer's `k` inputs.
pub(crate) fn check_width(x: &Tensor, k: usize) -> Result<()> {
    let dims = x.dims();
    if dims.last() != Some(&k) {
        return Err(Error::Input(format!(
            "linear layer expects inputs of width {k}, got shape {dims:?}"
        )));
    }
    Ok(())
}
