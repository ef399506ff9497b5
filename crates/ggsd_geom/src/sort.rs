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

/// Items per chunk of [`par_radix_sort_bits`]: each chunk histograms and scatters its own items.
/// Fixed, so the work split does not depend on the thread count (the result never does: the sort
/// is stable).
const RADIX_CHUNK: usize = 1 << 15;
/// Largest digit of [`par_radix_sort_bits`]: 2¹³ buckets of `usize` per chunk fit in L1/L2.
const MAX_DIGIT_BITS: u32 = 13;

/// Writes into disjoint slots of one buffer from several threads (see [`par_radix_sort_bits`]).
#[derive(Clone, Copy)]
struct Slots(*mut u64);
// SAFETY: `Slots` is only a pointer; the one function that writes through it proves that every
// slot is written by exactly one thread and read by none while the threads run.
#[allow(unsafe_code)]
unsafe impl Send for Slots {}
#[allow(unsafe_code)]
unsafe impl Sync for Slots {}

impl Slots {
    /// Writes `value` to slot `index`.
    ///
    /// # Safety
    /// `index` is in bounds of the buffer and no other thread reads or writes that slot while
    /// the buffer is shared.
    #[allow(unsafe_code)]
    unsafe fn write(self, index: usize, value: u64) {
        // SAFETY: the caller's contract.
        unsafe { self.0.add(index).write(value) }
    }
}

/// Sorts `items` stably by the bit field `low..low + bits` of each value, in parallel: LSD
/// passes of at most 13-bit digits; each pass histograms fixed chunks in parallel, turns the
/// (digit, chunk) counts into disjoint output ranges and scatters the chunks in parallel. A pass
/// whose digit is the same for every item is skipped. Bits outside the field ride along, so
/// values `key << low | index` sort by key and keep their index order among equal keys.
///
/// `scratch` is a buffer of `items.len()` values (its contents are overwritten).
pub(crate) fn par_radix_sort_bits(
    items: &mut Vec<u64>,
    scratch: &mut Vec<u64>,
    low: u32,
    bits: u32,
) {
    use rayon::prelude::*;
    let n = items.len();
    debug_assert_eq!(scratch.len(), n);
    debug_assert!(low + bits <= 64);
    if n < 2 || bits == 0 {
        return;
    }
    let passes = bits.div_ceil(MAX_DIGIT_BITS);
    let digit_bits = bits.div_ceil(passes);
    let buckets = 1_usize << digit_bits;
    let mask = (buckets - 1) as u64;
    let mut done = 0;
    while done < bits {
        let shift = low + done;
        let width = digit_bits.min(bits - done);
        let mask = mask >> (digit_bits - width);
        done += width;
        let digit = move |v: u64| ((v >> shift) & mask) as usize;
        // counts[c * buckets + d]: items of chunk c with digit d.
        let mut counts: Vec<usize> = items
            .par_chunks(RADIX_CHUNK)
            .flat_map_iter(|chunk| {
                let mut h = vec![0_usize; buckets];
                for &v in chunk {
                    h[digit(v)] += 1;
                }
                h
            })
            .collect();
        let chunks = n.div_ceil(RADIX_CHUNK);
        // Exclusive prefix sum in (digit, chunk) order: chunk c's items of digit d go to
        // `counts[c * buckets + d] ..` + its count, ranges that partition `0..n`.
        let mut total = 0;
        let mut single_digit = false;
        for d in 0..buckets {
            let before = total;
            for c in 0..chunks {
                let slot = &mut counts[c * buckets + d];
                let count = *slot;
                *slot = total;
                total += count;
            }
            single_digit |= total - before == n;
        }
        if single_digit {
            continue; // Every item has this digit: the pass would copy them in order.
        }
        let out = Slots(scratch.as_mut_ptr());
        items
            .par_chunks(RADIX_CHUNK)
            .zip(counts.par_chunks_mut(buckets))
            .for_each(|(chunk, next)| {
                for &v in chunk {
                    let slot = &mut next[digit(v)];
                    // SAFETY: `scratch` has `n` slots and stays borrowed mutably (unused
                    // otherwise) until every thread returns. This chunk writes its items of
                    // digit d to `next[d] ..` + (its count of d): the prefix sum above made these
                    // ranges, over all chunks and digits, a partition of `0..n`, so every write
                    // is in bounds and every slot is written once, by one thread, and read by
                    // none during the scatter.
                    #[allow(unsafe_code)]
                    unsafe {
                        out.write(*slot, v);
                    }
                    *slot += 1;
                }
            });
        std::mem::swap(items, scratch);
    }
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
    fn par_radix_sort_bits_is_sorted_and_stable() {
        // Several chunks, digits of 1..=12 bits, a field that skips the low index bits, and
        // passes whose digit is the same for every item.
        for (n, low, bits) in [
            (0, 0, 10),
            (1, 3, 5),
            (100_000, 17, 26),
            (70_000, 17, 13),
            (5000, 13, 40),
        ] {
            let items: Vec<u64> = (0..n as u64)
                .map(|i| {
                    let key = (i.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 20) & ((1 << bits) - 1);
                    let key = if i % 3 == 0 { key & 0xff } else { key };
                    (key << low) | (i & ((1 << low) - 1))
                })
                .collect();
            let mut sorted = items.clone();
            let mut scratch = vec![0; sorted.len()];
            par_radix_sort_bits(&mut sorted, &mut scratch, low, bits);
            let mut expected = items;
            expected.sort_by_key(|&v| (v >> low, v & ((1 << low) - 1)));
            assert_eq!(sorted, expected, "n {n} low {low} bits {bits}");
        }
    }
}
