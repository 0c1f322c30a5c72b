//! Access to custom ops' CPU inputs, and their outputs' buffers.

use candle_core::{CpuStorage, Layout};
use rayon::prelude::*;

/// The f32 values of a contiguous input; `what` names it in the error.
pub(crate) fn contiguous_f32<'a>(
    storage: &'a CpuStorage,
    layout: &Layout,
    what: &str,
) -> candle_core::Result<&'a [f32]> {
    let Some((start, end)) = layout.contiguous_offsets() else {
        candle_core::bail!("{what} must be contiguous")
    };
    match storage {
        CpuStorage::F32(values) => Ok(&values[start..end]),
        _ => candle_core::bail!("{what} must be f32"),
    }
}

/// A vector of `len` values whose blocks of `block` values `fill(index, values)` writes on
/// rayon's pool. Each block is zeroed by the thread that fills it, so the buffer is not zeroed
/// on the calling thread first (for the sizes of a training step, a serial pass as long as the
/// parallel work that follows it).
#[allow(unsafe_code)]
pub(crate) fn par_filled(
    len: usize,
    block: usize,
    fill: impl Fn(usize, &mut [f32]) + Sync,
) -> Vec<f32> {
    let mut out: Vec<f32> = Vec::with_capacity(len);
    out.spare_capacity_mut()[..len]
        .par_chunks_mut(block.max(1))
        .enumerate()
        .for_each(|(index, values)| {
            for v in values.iter_mut() {
                v.write(0.0);
            }
            // SAFETY: every element of `values` was initialised just above, and
            // `MaybeUninit<f32>` has the layout of `f32`.
            let values = unsafe { &mut *(std::ptr::from_mut(values) as *mut [f32]) };
            fill(index, values);
        });
    // SAFETY: the blocks cover `0..len` and every one of them was initialised above (a panic
    // in `fill` unwinds out of `for_each` before this line).
    unsafe { out.set_len(len) };
    out
}
