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
}
