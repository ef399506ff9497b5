//! Seeded generators shared by the unit tests (xorshift64: small, reproducible, no dependency).

/// Integers below `bound`, one per call, from `seed` (non-zero).
pub(crate) fn below(seed: u64) -> impl FnMut(u64) -> u64 {
    let mut next = bits(seed);
    move |bound| next() % bound
}

/// Uniform `f64` in `[0, 1)`, one per call, from `seed` (non-zero).
pub(crate) fn unit(seed: u64) -> impl FnMut() -> f64 {
    let mut next = bits(seed);
    move || (next() >> 11) as f64 / (1_u64 << 53) as f64
}

fn bits(mut state: u64) -> impl FnMut() -> u64 {
    move || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        state
    }
}
