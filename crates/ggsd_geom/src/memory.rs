//! Buffers whose size follows from the caller's arguments: allocated fallibly (an impossible size
//! is a [`GeomError::Memory`], never an abort of the process), large zeroed ones backed by
//! transparent huge pages where the OS offers them.
//!
//! The fusion sums are `N × C` `f32` (410 MB for 200k points × 512 channels) and are first
//! touched at random rows. With 4 KiB pages that is ~100k page faults per scene and a TLB miss per
//! row; with 2 MiB pages, ~200 faults. NumPy does the same for its large arrays (`madvise` on
//! allocations ≥ 4 MiB). Linux only (`MADV_HUGEPAGE`, effective when THP is `always` or
//! `madvise`); elsewhere, and when the advice fails, the buffer is an ordinary zeroed allocation.

use std::alloc::{alloc_zeroed, Layout};

use crate::error::{GeomError, Result};

/// Buffers smaller than this are left alone (the advice would not pay for the system call).
const MIN_ADVISED_BYTES: usize = 8 << 20;

/// The [`GeomError::Memory`] for `len` values of `T` asked for by argument `name`.
fn too_large<T>(name: &'static str, what: &str, len: usize) -> GeomError {
    let size = std::mem::size_of::<T>();
    let bytes = len
        .checked_mul(size)
        .map_or_else(|| "more than usize::MAX".to_owned(), |b| b.to_string());
    GeomError::memory(
        name,
        format!("{what} of {len} values × {size} bytes ({bytes} bytes)"),
    )
}

/// `vec![value; len]`, or [`GeomError::Memory`] naming `name` (the argument `len` comes from)
/// and `what` when the allocation fails or its size overflows.
pub(crate) fn try_filled<T: Clone>(
    name: &'static str,
    what: &str,
    len: usize,
    value: T,
) -> Result<Vec<T>> {
    let mut buffer = Vec::new();
    buffer
        .try_reserve_exact(len)
        .map_err(|_| too_large::<T>(name, what, len))?;
    buffer.resize(len, value);
    Ok(buffer)
}

/// An empty `Vec` with room for `len` values (see [`try_filled`]).
pub(crate) fn try_with_capacity<T>(name: &'static str, what: &str, len: usize) -> Result<Vec<T>> {
    let mut buffer = Vec::new();
    buffer
        .try_reserve_exact(len)
        .map_err(|_| too_large::<T>(name, what, len))?;
    Ok(buffer)
}

/// A zeroed `Vec` of `len` elements, advised to be backed by huge pages; its pages are only
/// address space until first touched (`calloc`), so a buffer larger than what is used costs
/// nothing for the rest. [`GeomError::Memory`] (naming `name` and `what`) when it cannot be had.
pub(crate) fn zeroed<T: bytemuck::Zeroable>(
    name: &'static str,
    what: &str,
    len: usize,
) -> Result<Vec<T>> {
    if len == 0 || std::mem::size_of::<T>() == 0 {
        // No allocation needed (and `alloc_zeroed` must not be called with a zero size).
        return Ok(std::iter::repeat_with(T::zeroed).take(len).collect());
    }
    let layout = Layout::array::<T>(len).map_err(|_| too_large::<T>(name, what, len))?;
    #[allow(unsafe_code)]
    // SAFETY: `layout` has a non-zero size (checked above: `len > 0` and `T` is not zero-sized),
    // as `alloc_zeroed` requires.
    let pointer = unsafe { alloc_zeroed(layout) }.cast::<T>();
    if pointer.is_null() {
        return Err(too_large::<T>(name, what, len));
    }
    // Length = capacity on purpose: the whole allocation is initialised (zeroed).
    #[allow(unsafe_code, clippy::same_length_and_capacity)]
    // SAFETY: `pointer` is non-null and was allocated by the global allocator (which `Vec` uses)
    // with `Layout::array::<T>(len)`: the alignment of `T` and a size of exactly
    // `len * size_of::<T>()` bytes, i.e. capacity `len`, as `Vec::from_raw_parts` requires. The
    // length `len` does not exceed that capacity, and all `len` values are initialised: the
    // memory is zeroed and an all-zero bit pattern is a valid `T` (`T: Zeroable`). Ownership of
    // the allocation passes to the `Vec`, which frees it with the same layout.
    let buffer = unsafe { Vec::from_raw_parts(pointer, len, len) };
    advise_huge_pages(&buffer);
    Ok(buffer)
}

/// [`zeroed`], with every page faulted in now, in address order (in parallel, fixed chunks).
///
/// For buffers that are first written in random order (the fusion sums, row by row in pixel
/// order): faulting the pages in in address order costs several times less than in the random
/// order of the writes that follow (`docs/benchmarks.md`).
///
/// Each 4 KiB page gets one write of zero (the kernel zeroes a page when it faults it in, so
/// writing all of it again would double the traffic); with huge pages only the first write of
/// each 2 MiB faults, and the rest are single cache lines.
pub(crate) fn zeroed_resident<T: bytemuck::Zeroable + Send + Sync>(
    name: &'static str,
    what: &str,
    len: usize,
) -> Result<Vec<T>> {
    use rayon::prelude::*;
    const PAGE_BYTES: usize = 4096;
    // 2 MiB: one huge page per task.
    const CHUNK_BYTES: usize = 2 << 20;
    let size = std::mem::size_of::<T>().max(1);
    let (step, chunk) = ((PAGE_BYTES / size).max(1), (CHUNK_BYTES / size).max(1));
    let mut buffer = zeroed(name, what, len)?;
    crate::parallel::install(|| {
        buffer.par_chunks_mut(chunk).for_each(|chunk| {
            // Opaque to the optimiser, which could otherwise drop stores of zeros into memory
            // it knows came zeroed from the allocator.
            let chunk = std::hint::black_box(chunk);
            for value in chunk.iter_mut().step_by(step) {
                *value = T::zeroed();
            }
        });
    });
    Ok(buffer)
}

#[cfg(target_os = "linux")]
#[allow(unsafe_code)]
fn advise_huge_pages<T>(buffer: &[T]) {
    // The smallest page size Linux uses; on kernels with larger pages an unaligned range makes
    // madvise fail with EINVAL, which is harmless (see below).
    const PAGE: usize = 4096;
    let bytes = std::mem::size_of_val(buffer);
    if bytes < MIN_ADVISED_BYTES {
        return;
    }
    let start = buffer.as_ptr() as usize;
    let first = start.div_ceil(PAGE) * PAGE;
    let end = (start + bytes) / PAGE * PAGE;
    if end <= first {
        return;
    }
    // SAFETY: `first..end` is a page-aligned sub-range of `buffer`, a live allocation borrowed
    // for the duration of the call. `MADV_HUGEPAGE` only changes how the kernel backs the range
    // with physical pages; it neither reads nor writes the memory, and the contents are preserved
    // (untouched pages still read as zero, collapsed pages keep their values), so no Rust
    // invariant of `buffer` or of any other allocation sharing those pages can be affected. The
    // call takes no Rust references. Its result is ignored on purpose: on failure (THP disabled,
    // EINVAL) the mapping is unchanged.
    unsafe {
        libc::madvise(first as *mut libc::c_void, end - first, libc::MADV_HUGEPAGE);
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge_pages<T>(_buffer: &[T]) {}

#[cfg(test)]
mod tests {
    #[test]
    fn zeroed_is_zero_at_every_size() {
        for len in [0, 1, 4097, (super::MIN_ADVISED_BYTES / 4) + 3] {
            let buffer: Vec<f32> = super::zeroed("len", "a buffer", len).unwrap();
            assert_eq!(buffer.len(), len);
            assert!(buffer.iter().all(|&x| x == 0.0));
            let resident: Vec<f32> = super::zeroed_resident("len", "a buffer", len).unwrap();
            assert_eq!(resident.len(), len);
            assert!(resident.iter().all(|&x| x == 0.0));
        }
    }

    #[test]
    fn impossible_sizes_are_errors() {
        // Overflowing usize, and more bytes than any address space holds.
        for len in [usize::MAX / 2, 1 << 61, 1 << 50] {
            let err = super::zeroed::<f32>("num_points", "sums", len).unwrap_err();
            assert!(
                err.to_string()
                    .starts_with("num_points: cannot allocate sums"),
                "{err}"
            );
            assert!(super::try_filled("n", "x", len, 0_u32).is_err());
            assert!(super::try_with_capacity::<u64>("n", "x", len).is_err());
        }
    }
}
