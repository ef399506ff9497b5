//! An open-addressing hash map from packed voxel keys (`u64`) to row indices (`u32`).
//!
//! Linear probing over a power-of-two table kept at most half full, with the `splitmix64`
//! finaliser as the hash (voxel keys are highly structured: neighbouring voxels differ in a few low
//! bits, which an identity hash would cluster). Lookups never allocate; the table is built once and
//! then shared read-only across threads.

/// Marks an empty slot in the value array (row indices are `< u32::MAX`, checked on insert).
const EMPTY: u32 = u32::MAX;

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
    keys: Vec<u64>,
    values: Vec<u32>,
    mask: usize,
    len: usize,
}

impl KeyMap {
    /// An empty map that holds up to `capacity` keys at a load factor of at most 1/2.
    #[must_use]
    pub fn with_capacity(capacity: usize) -> Self {
        let slots = (capacity.max(1) * 2).next_power_of_two();
        Self {
            keys: vec![0; slots],
            values: vec![EMPTY; slots],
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
        debug_assert!(self.len < self.keys.len() / 2 + 1);
        let mut slot = (mix64(key) as usize) & self.mask;
        loop {
            let stored = self.values[slot];
            if stored == EMPTY {
                self.keys[slot] = key;
                self.values[slot] = value;
                self.len += 1;
                return value;
            }
            if self.keys[slot] == key {
                return stored;
            }
            slot = (slot + 1) & self.mask;
        }
    }

    /// The value stored for `key`, if any.
    #[inline]
    #[must_use]
    pub fn get(&self, key: u64) -> Option<u32> {
        let mut slot = (mix64(key) as usize) & self.mask;
        loop {
            let stored = self.values[slot];
            if stored == EMPTY {
                return None;
            }
            if self.keys[slot] == key {
                return Some(stored);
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
    fn first_occurrence_wins() {
        let map = KeyMap::from_keys(&[5, 9, 5]);
        assert_eq!(map.len(), 2);
        assert_eq!(map.get(5), Some(0));
    }
}
