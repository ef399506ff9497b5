//! Large zero-initialised buffers, backed by transparent huge pages where the OS offers them.
//!
//! The fusion sums are `N × C` `f32` (410 MB for 200k points × 512 channels) and are first
//! touched at random rows. With 4 KiB pages that is ~100k page faults per scene and a TLB miss per
//! row; with 2 MiB pages, ~200 faults. NumPy does the same for its large arrays (`madvise` on
//! allocations ≥ 4 MiB), so the NumPy reference of `benchmarks/bench_fusion.py` already has them.
//! Linux only (`MADV_HUGEPAGE`, effective when THP is `always` or `madvise`); elsewhere, and when
//! the advice fails, the buffer is an ordinary `vec![0; len]`.

/// Buffers smaller than this are left alone (the advice would not pay for the system call).
const MIN_ADVISED_BYTES: usize = 8 << 20;

/// A zeroed `Vec` of `len` elements (`T::default()` must be all-zero bits for the allocation to
/// stay lazy, as for the `f32`/`u16` buffers here), advised to be backed by huge pages.
pub(crate) fn zeroed<T: Default + Clone>(len: usize) -> Vec<T> {
    let buffer = vec![T::default(); len];
    advise_huge_pages(&buffer);
    buffer
}

/// [`zeroed`], with every page faulted in now, in address order (in parallel, fixed chunks).
///
/// For buffers that are first written in random order (the fusion sums, row by row in pixel
/// order): measured on this project's 2-core VM for 410 MB with huge pages, faulting the pages in
/// random order took 490 ms, in address order 66 ms (the random writes that follow then cost
/// 80 ms, as in an already resident buffer).
///
/// Each 4 KiB page gets one write of zero (the kernel zeroes a page when it faults it in, so
/// writing all of it again would double the traffic: 45 → 25 ms measured for 410 MB); with
/// huge pages only the first write of each 2 MiB faults, and the rest are single cache lines.
pub(crate) fn zeroed_resident<T: Default + Clone + Send + Sync>(len: usize) -> Vec<T> {
    use rayon::prelude::*;
    const PAGE_BYTES: usize = 4096;
    // 2 MiB: one huge page per task.
    const CHUNK_BYTES: usize = 2 << 20;
    let size = std::mem::size_of::<T>().max(1);
    let (step, chunk) = ((PAGE_BYTES / size).max(1), (CHUNK_BYTES / size).max(1));
    let mut buffer = zeroed(len);
    crate::parallel::install(|| {
        buffer.par_chunks_mut(chunk).for_each(|chunk| {
            // Opaque to the optimiser, which could otherwise drop stores of zeros into memory
            // it knows came zeroed from the allocator.
            let chunk = std::hint::black_box(chunk);
            for value in chunk.iter_mut().step_by(step) {
                *value = T::default();
            }
        });
    });
    buffer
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
            let buffer: Vec<f32> = super::zeroed(len);
            assert_eq!(buffer.len(), len);
            assert!(buffer.iter().all(|&x| x == 0.0));
            let resident: Vec<f32> = super::zeroed_resident(len);
            assert_eq!(resident.len(), len);
            assert!(resident.iter().all(|&x| x == 0.0));
        }
    }
}
