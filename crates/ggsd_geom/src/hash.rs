//! An open-addressing hash map from packed voxel keys (`u64`) to row indices (`u32`).
//!
//! Linear probing over a power-of-two table kept at most half full. Keys and values are stored
//! side by side (one cache line serves both). The slot of a key is the `splitmix64` mix of the key
//! with its lowest [`RUN_BITS`] bits cleared, plus those bits: voxel keys are highly structured
//! (neighbouring voxels differ in a few low bits, which an identity hash would cluster), but runs
//! of consecutive z (the lowest field of a packed voxel key) land in consecutive slots, so the
//! z-neighbour lookups of a kernel map share cache lines. Lookups never allocate; the table is
//! built once and then shared read-only across threads.

/// Marks an empty slot (row indices are `< u32::MAX`, checked by callers).
const EMPTY: u32 = u32::MAX;

/// Consecutive keys that share a hash and occupy consecutive slots.
pub const RUN_BITS: u32 = 2;

#[derive(Debug, Clone, Copy)]
struct Entry {
    key: u64,
    value: u32,
}

#[inline]
fn home_slot(key: u64) -> usize {
    let run = (1u64 << RUN_BITS) - 1;
    (mix64(key & !run) as usize).wrapping_add((key & run) as usize)
}

/// `splitmix64`'s output mix: a bijection on `u64` with full avalanche.
#[inline]
#[must_use]
pub fn mix64(mut x: u64) -> u64 {
    x ^= x >> 30;
    x = x.wrapping_mul(0xbf58_476d_1ce4_e5b9);
    x ^= x >> 27;
    x = x.wrapping_mul(0x94d0_49bb_1331_11eb);
    x ^ (x >> 31)
}

/// A fixed-capacity open-addressing map `u64 → u32`.
#[derive(Debug, Clone)]
pub struct KeyMap {
    entries: Vec<Entry>,
    mask: usize,
    len: usize,
}

impl KeyMap {
    /// An empty map that holds up to `capacity` keys at a load factor of at most 1/2.
    #[must_use]
    pub fn with_capacity(capacity: usize) -> Self {
        let slots = (capacity.max(1) * 2).next_power_of_two();
        Self {
            entries: vec![
                Entry {
                    key: 0,
                    value: EMPTY
                };
                slots
            ],
            mask: slots - 1,
            len: 0,
        }
    }

    /// A map of `keys[i] → i` (the first occurrence wins for repeated keys).
    #[must_use]
    pub fn from_keys(keys: &[u64]) -> Self {
        let mut map = Self::with_capacity(keys.len());
        for (row, &key) in keys.iter().enumerate() {
            map.insert_if_absent(key, row as u32);
        }
        map
    }

    /// A map of `keys[i] → i` for keys that are all distinct; `Err((first, repeat))`, the rows of
    /// the first key found twice, otherwise (the check is the insertion itself: no extra pass).
    pub fn from_unique_keys(keys: &[u64]) -> Result<Self, (usize, usize)> {
        let mut map = Self::with_capacity(keys.len());
        for (row, &key) in keys.iter().enumerate() {
            let stored = map.insert_if_absent(key, row as u32);
            if stored as usize != row {
                return Err((stored as usize, row));
            }
        }
        Ok(map)
    }

    /// Number of keys stored.
    #[must_use]
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the map is empty.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Inserts `key → value` unless `key` is present; returns the value stored for `key`.
    ///
    /// # Panics
    /// Never on valid use: the table is sized at construction and callers insert at most
    /// `capacity` keys; `value` must be `< u32::MAX` (debug-asserted; callers check row counts).
    pub fn insert_if_absent(&mut self, key: u64, value: u32) -> u32 {
        debug_assert!(value != EMPTY);
        debug_assert!(self.len < self.entries.len() / 2 + 1);
        let mut slot = home_slot(key) & self.mask;
        loop {
            let entry = &mut self.entries[slot];
            if entry.value == EMPTY {
                *entry = Entry { key, value };
                self.len += 1;
                return value;
            }
            if entry.key == key {
                return entry.value;
            }
            slot = (slot + 1) & self.mask;
        }
    }

    /// The value stored for `key`, if any.
    #[inline]
    #[must_use]
    pub fn get(&self, key: u64) -> Option<u32> {
        let mut slot = home_slot(key) & self.mask;
        loop {
            let entry = self.entries[slot];
            if entry.value == EMPTY {
                return None;
            }
            if entry.key == key {
                return Some(entry.value);
            }
            slot = (slot + 1) & self.mask;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::KeyMap;

    #[test]
    fn stores_and_finds_keys() {
        let keys: Vec<u64> = (0..10_000u64).map(|k| k * 7919).collect();
        let map = KeyMap::from_keys(&keys);
        assert_eq!(map.len(), keys.len());
        for (i, &k) in keys.iter().enumerate() {
            assert_eq!(map.get(k), Some(i as u32));
        }
        assert_eq!(map.get(1), None);
    }

    #[test]
    fn unique_keys_report_the_first_repeat() {
        assert_eq!(KeyMap::from_unique_keys(&[5, 9, 7]).unwrap().len(), 3);
        assert_eq!(
            KeyMap::from_unique_keys(&[5, 9, 7, 9, 5]).unwrap_err(),
            (1, 3)
        );
    }

    #[test]
    fn first_occurrence_wins() {
        let map = KeyMap::from_keys(&[5, 9, 5]);
        assert_eq!(map.len(), 2);
        assert_eq!(map.get(5), Some(0));
    }
}
