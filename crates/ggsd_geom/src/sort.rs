//! Sorting helpers shared by the projection and the fusion.

/// Sorts `items` by `key(item) < keys`, stably, with an LSD radix sort of 11-bit digits
/// (two passes for maps up to 2²² pixels); `scratch` is reused between calls.
///
/// The fusion sorts each view's samples by pixel: typically far fewer samples than pixels, where
/// a comparison sort costs `O(M log M)` and a counting sort a prefix sum over all pixels, while
/// two passes over the samples cost `O(M)` (measurements: `docs/benchmarks.md`).
pub(crate) fn radix_sort<T: Copy>(
    items: &mut Vec<T>,
    key: impl Fn(&T) -> usize,
    keys: usize,
    scratch: &mut Vec<T>,
) {
    const BITS: u32 = 11;
    const BUCKETS: usize = 1 << BITS;
    let Some(&first) = items.first() else {
        return;
    };
    let bits = usize::BITS - keys.saturating_sub(1).leading_zeros();
    let mut offsets = [0_usize; BUCKETS];
    let mut shift = 0;
    while shift < bits {
        let digit = |item: &T| (key(item) >> shift) & (BUCKETS - 1);
        offsets.fill(0);
        for item in items.iter() {
            offsets[digit(item)] += 1;
        }
        let mut total = 0;
        for offset in &mut offsets {
            let count = *offset;
            *offset = total;
            total += count;
        }
        scratch.clear();
        scratch.resize(items.len(), first);
        for item in items.iter() {
            let slot = &mut offsets[digit(item)];
            scratch[*slot] = *item;
            *slot += 1;
        }
        std::mem::swap(items, scratch);
        shift += BITS;
    }
}

/// Items per chunk of [`RadixPlan::sort`]: each chunk histograms and scatters its own items.
/// Fixed, so the work split does not depend on the thread count (the result never does: the sort
/// is stable).
pub(crate) const RADIX_CHUNK: usize = 1 << 15;
/// Largest digit of [`RadixPlan`]: 2¹³ `u32` counts per chunk (32 KiB) stay in L1.
const MAX_DIGIT_BITS: u32 = 13;

/// Writes into disjoint slots of one buffer from several threads (the radix scatter, and
/// [`crate::voxel`]'s inverse map).
#[derive(Clone, Copy)]
pub(crate) struct Slots(*mut u64);
// SAFETY: `Slots` is only a pointer; every function that writes through it proves that every
// slot is written by exactly one thread and read by none while the threads run.
#[allow(unsafe_code)]
unsafe impl Send for Slots {}
#[allow(unsafe_code)]
unsafe impl Sync for Slots {}

impl Slots {
    /// The slots of `buffer`, which stays mutably borrowed by the caller while they are used.
    pub(crate) fn of(buffer: &mut [u64]) -> Self {
        Self(buffer.as_mut_ptr())
    }

    /// Prefetches slot `index` for a write ([`crate::simd::prefetch`]: a hint, for any index).
    #[inline]
    pub(crate) fn prefetch(self, index: usize) {
        crate::simd::prefetch(self.0.wrapping_add(index));
    }

    /// Writes `value` to slot `index`.
    ///
    /// # Safety
    /// `index` is in bounds of the buffer, the buffer is not otherwise accessed while the slots
    /// are in use, and no other thread reads or writes that slot meanwhile.
    #[allow(unsafe_code)]
    pub(crate) unsafe fn write(self, index: usize, value: u64) {
        // SAFETY: the caller's contract.
        unsafe { self.0.add(index).write(value) }
    }
}

/// How [`RadixPlan::sort`] sorts values by their bit field `low..low + bits`: LSD passes of at
/// most 13-bit digits of equal width. Bits outside the field ride along, so values
/// `key << low | index` sort by key and keep their index order among equal keys.
#[derive(Debug, Clone, Copy)]
pub(crate) struct RadixPlan {
    low: u32,
    bits: u32,
    digit_bits: u32,
}

impl RadixPlan {
    pub(crate) fn new(low: u32, bits: u32) -> Self {
        debug_assert!(low + bits <= 64);
        let passes = bits.div_ceil(MAX_DIGIT_BITS).max(1);
        Self {
            low,
            bits,
            digit_bits: bits.div_ceil(passes),
        }
    }

    /// Buckets of the first pass's digit.
    pub(crate) fn first_buckets(&self) -> usize {
        1 << self.digit_bits.min(self.bits)
    }

    /// The first pass's digit of `v`.
    #[inline]
    pub(crate) fn first_digit(&self, v: u64) -> usize {
        (v >> self.low) as usize & (self.first_buckets() - 1)
    }

    /// Sorts `items` stably by the field, in parallel; returns `true` when the sorted values
    /// ended in `scratch` (`items` then holds garbage), `false` when in `items`.
    ///
    /// Each pass histograms fixed chunks in parallel, turns the (digit, chunk) counts into
    /// disjoint output ranges and scatters the chunks in parallel; a pass whose digit is the
    /// same for every item is skipped. `first_counts`, when given, are the first pass's
    /// histograms (`first_buckets()` per [`RADIX_CHUNK`] chunk, in chunk order), computed by
    /// the caller while writing the items. `scratch` has `items.len()` values (overwritten).
    pub(crate) fn sort(
        &self,
        items: &mut [u64],
        scratch: &mut [u64],
        first_counts: Option<Vec<u32>>,
    ) -> bool {
        use rayon::prelude::*;
        let n = items.len();
        debug_assert_eq!(scratch.len(), n);
        debug_assert!(u32::try_from(n).is_ok());
        let (mut from, mut to) = (items, scratch);
        let mut swapped = false;
        if n < 2 || self.bits == 0 {
            return swapped;
        }
        let mut precomputed = first_counts;
        let mut done = 0;
        while done < self.bits {
            let shift = self.low + done;
            let width = self.digit_bits.min(self.bits - done);
            done += width;
            let buckets = 1_usize << width;
            let mask = (buckets - 1) as u64;
            let digit = move |v: u64| ((v >> shift) & mask) as usize;
            // counts[c * buckets + d]: items of chunk c with digit d.
            let mut counts = precomputed.take().unwrap_or_else(|| {
                let mut counts = vec![0_u32; n.div_ceil(RADIX_CHUNK) * buckets];
                from.par_chunks(RADIX_CHUNK)
                    .zip(counts.par_chunks_mut(buckets))
                    .for_each(|(chunk, h)| {
                        for &v in chunk {
                            h[digit(v)] += 1;
                        }
                    });
                counts
            });
            debug_assert_eq!(counts.len(), n.div_ceil(RADIX_CHUNK) * buckets);
            if !exclusive_offsets(&mut counts, buckets, n) {
                continue; // Every item has this digit: the pass would copy them in order.
            }
            let out = Slots::of(to);
            from.par_chunks(RADIX_CHUNK)
                .zip(counts.par_chunks_mut(buckets))
                .for_each(|(chunk, next)| {
                    for &v in chunk {
                        let slot = &mut next[digit(v)];
                        // SAFETY: `to` has `n` slots and stays borrowed mutably (unused
                        // otherwise) until every thread returns. This chunk writes its items of
                        // digit d to `next[d] ..` + (its count of d): `exclusive_offsets` made
                        // these ranges, over all chunks and digits, a partition of `0..n`, so
                        // every write is in bounds and every slot is written once, by one
                        // thread, and read by none during the scatter.
                        #[allow(unsafe_code)]
                        unsafe {
                            out.write(*slot as usize, v);
                        }
                        *slot += 1;
                    }
                });
            std::mem::swap(&mut from, &mut to);
            swapped = !swapped;
        }
        swapped
    }
}

/// Turns per-chunk digit counts (`counts[c * buckets + d]`, `n` items in all) into each chunk's
/// first output slot per digit, in (digit, chunk) order: chunk c's items of digit d go to
/// `counts[c * buckets + d] ..` + its count, ranges that partition `0..n`. Returns `false`
/// (counts then unspecified) when one digit holds every item.
fn exclusive_offsets(counts: &mut [u32], buckets: usize, n: usize) -> bool {
    let mut base = vec![0_u32; buckets];
    for chunk in counts.chunks_exact(buckets) {
        for (b, &c) in base.iter_mut().zip(chunk) {
            *b += c;
        }
    }
    if base.iter().any(|&total| total as usize == n) {
        return false;
    }
    let mut total = 0;
    for b in &mut base {
        let count = *b;
        *b = total;
        total += count;
    }
    for chunk in counts.chunks_exact_mut(buckets) {
        for (b, c) in base.iter_mut().zip(chunk) {
            let count = *c;
            *c = *b;
            *b += count;
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn radix_sort_is_sorted_and_stable() {
        let mut scratch = Vec::new();
        // One, two and three 11-bit digits; duplicate keys (ties keep the input order).
        for keys in [1, 37, 76_800, 5_000_000] {
            let items: Vec<(usize, usize)> =
                (0..3000).map(|k| ((k * 7919 + k * k) % keys, k)).collect();
            let mut sorted = items.clone();
            radix_sort(&mut sorted, |&(key, _)| key, keys, &mut scratch);
            let mut expected = items;
            expected.sort_by_key(|&(key, k)| (key, k));
            assert_eq!(sorted, expected, "keys < {keys}");
        }
        let mut empty: Vec<(usize, usize)> = Vec::new();
        radix_sort(&mut empty, |&(key, _)| key, 10, &mut scratch);
        assert!(empty.is_empty());
    }

    #[test]
    fn radix_plan_sorts_stably() {
        // Several chunks, digits of 1..=13 bits, a field that skips the low index bits, passes
        // whose digit is the same for every item, and precomputed first-pass counts.
        for (n, low, bits) in [
            (0_usize, 0, 10),
            (1, 3, 5),
            (100_000, 17, 26),
            (70_000, 17, 13),
            (5000, 13, 40),
            (40_000, 16, 0),
        ] {
            let items: Vec<u64> = (0..n as u64)
                .map(|i| {
                    let key = (i.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 20) & ((1 << bits) - 1);
                    let key = if i % 3 == 0 { key & 0xff } else { key };
                    (key << low) | (i & ((1 << low) - 1))
                })
                .collect();
            let mut expected = items.clone();
            expected.sort_by_key(|&v| (v >> low, v & ((1 << low) - 1)));
            let plan = RadixPlan::new(low, bits);
            let mut first = vec![0_u32; n.div_ceil(RADIX_CHUNK) * plan.first_buckets()];
            for (c, chunk) in items.chunks(RADIX_CHUNK).enumerate() {
                for &v in chunk {
                    first[c * plan.first_buckets() + plan.first_digit(v)] += 1;
                }
            }
            for counts in [None, Some(first)] {
                let mut sorted = items.clone();
                let mut scratch = vec![0; n];
                let in_scratch = plan.sort(&mut sorted, &mut scratch, counts);
                let result = if in_scratch { &scratch } else { &sorted };
                assert_eq!(result, &expected, "n {n} low {low} bits {bits}");
            }
        }
    }
}
