//! The crate's run-time SIMD dispatch and IEEE half-precision conversion, with every `unsafe`
//! block they need and its soundness argument.
//!
//! x86-64 builds target the baseline (SSE2); where the CPU has more, a few hot loops are
//! compiled again for it and chosen at run time (`is_x86_feature_detected!`, cached by std):
//! * [`project_block`]: the projection's per-block arithmetic, AVX2 (four `f64` lanes);
//! * [`divide_row`], [`divide_row_f16`]: one row of the fused means, `sums / total`, as `f32`
//!   (AVX2) or as halves (F16C's `vcvtps2ph`, else the software [`f32_to_f16_bits`], AVX2);
//! * [`floor_div_block`]: voxel indices `floor(v / s)` of a block of coordinates (AVX2);
//! * [`prefetch`]: a cache hint for scattered writes (SSE's `prefetcht0`).
//!
//! Each accelerated version performs the same operations in the same order as the portable one
//! (no fused multiply-adds: Rust never contracts `a * b + c`), so results are bitwise the same on
//! every machine; the tests compare them on sweeps of bit patterns.

use crate::camera::{self, Camera, Projected};

/// The arithmetic and frustum test of the projection (`camera::project_block_portable`) for one
/// block of points; whether all camera coordinates were finite.
///
/// With AVX2 detected at run time the same code is compiled for it (four `f64` lanes instead
/// of two: the divisions dominate). Same operations in the same order, no fused multiply-adds
/// (Rust never contracts `a * b + c`), so bitwise the same pixels as the baseline build.
pub(crate) fn project_block(
    coords: &[f64],
    camera: &Camera,
    border: usize,
    out: &mut Projected,
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: calling a `#[target_feature(enable = "avx2")]` function is sound exactly when
        // the CPU supports AVX2, which was checked just above; the function has no other
        // requirement (it is the safe loop below, compiled with AVX2 enabled).
        #[allow(unsafe_code)]
        unsafe {
            return project_block_avx2(coords, camera, border, out);
        }
    }
    camera::project_block_portable(coords, camera, border, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn project_block_avx2(coords: &[f64], camera: &Camera, border: usize, out: &mut Projected) -> bool {
    camera::project_block_portable(coords, camera, border, out)
}

/// `out[i] = floor(values[i] / s)` ([`crate::voxel::floor_div`]: the quotient rounded as IEEE
/// division rounds it, for quotients below 2⁵¹ in magnitude).
///
/// With AVX2 detected at run time the same loop is compiled for it (four `f64` divisions per
/// instruction instead of two); the operations are the same, so the indices are bitwise the same.
pub(crate) fn floor_div_block<T: Copy + Into<f64>>(out: &mut [i64], values: &[T], s: f64) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: calling a `#[target_feature(enable = "avx2")]` function is sound exactly when
        // the CPU supports AVX2, which was checked just above; the function has no other
        // requirement (it is the safe loop below, compiled with AVX2 enabled).
        #[allow(unsafe_code)]
        unsafe {
            floor_div_block_avx2(out, values, s);
        }
        return;
    }
    floor_div_block_portable(out, values, s);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn floor_div_block_avx2<T: Copy + Into<f64>>(out: &mut [i64], values: &[T], s: f64) {
    floor_div_block_portable(out, values, s);
}

// Always inlined, so that in `floor_div_block_avx2` the loop is compiled with AVX2.
#[allow(clippy::inline_always)]
#[inline(always)]
fn floor_div_block_portable<T: Copy + Into<f64>>(out: &mut [i64], values: &[T], s: f64) {
    for (o, &v) in out.iter_mut().zip(values) {
        *o = crate::voxel::floor_div(v.into(), s);
    }
}

/// Asks the CPU to bring the cache line at `address` into all cache levels ahead of a write:
/// scattered writes (one point's inverse-map slot after another) otherwise wait for their lines
/// one at a time. Only a hint: no effect on any value, whatever the address.
#[inline]
pub(crate) fn prefetch<T>(address: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: `prefetcht0` is a hint; it makes no architectural memory access and cannot fault,
    // whatever the address (valid, dangling or unmapped), so no Rust invariant is involved. The
    // intrinsic needs SSE, which every x86-64 CPU has (it is in the baseline target).
    #[allow(unsafe_code)]
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(address.cast());
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = address;
}

/// `out[i] = sums[i] / total`: one row of the `f32` means.
pub(crate) fn divide_row(out: &mut [f32], sums: &[f32], total: f32) {
    convert_row(out, sums, total, &|x| x);
}

/// `out[i] = f32_to_f16_bits(sums[i] / total)`: one row of the half means.
pub(crate) fn divide_row_f16(out: &mut [u16], sums: &[f32], total: f32) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx") && std::arch::is_x86_feature_detected!("f16c") {
        // SAFETY: `half_row_f16c` is a `#[target_feature(enable = "avx,f16c")]` function;
        // calling it is sound exactly when the CPU has AVX and F16C, checked just above.
        // Its own memory accesses are argued at its `unsafe` blocks.
        #[allow(unsafe_code)]
        unsafe {
            half_row_f16c(out, sums, total);
        }
        return;
    }
    convert_row(out, sums, total, &f32_to_f16_bits);
}

/// `out[i] = convert(sums[i] / total)`.
///
/// The baseline x86-64 target (SSE2) cannot vectorise the software half conversion (it lacks
/// blends and 32-bit vector multiplies); with AVX2 detected at run time the same code is
/// compiled for it (same operations, so bitwise the same results).
fn convert_row<T>(out: &mut [T], sums: &[f32], total: f32, convert: &impl Fn(f32) -> T) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: calling a `#[target_feature(enable = "avx2")]` function is sound exactly when
        // the CPU supports AVX2, which was checked just above; the function has no other
        // requirement (it is the safe loop below, compiled with AVX2 enabled).
        #[allow(unsafe_code)]
        unsafe {
            convert_row_avx2(out, sums, total, convert);
        }
        return;
    }
    convert_row_portable(out, sums, total, convert);
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn convert_row_avx2<T>(out: &mut [T], sums: &[f32], total: f32, convert: &impl Fn(f32) -> T) {
    convert_row_portable(out, sums, total, convert);
}

// Always inlined, so that in `convert_row_avx2` the loop is compiled with AVX2.
#[allow(clippy::inline_always)]
#[inline(always)]
fn convert_row_portable<T>(out: &mut [T], sums: &[f32], total: f32, convert: &impl Fn(f32) -> T) {
    for (o, &s) in out.iter_mut().zip(sums) {
        *o = convert(s / total);
    }
}

/// [`divide_row_f16`] with the F16C instruction (8 lanes per `vcvtps2ph`, rounding to nearest
/// even: bitwise [`f32_to_f16_bits`] of the same `f32` quotient, tested on a sweep of bit
/// patterns). The software conversion, even vectorised, is slower than reading the sums.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx,f16c")]
#[allow(unsafe_code)]
fn half_row_f16c(out: &mut [u16], sums: &[f32], total: f32) {
    use std::arch::x86_64::{
        _mm256_cvtps_ph, _mm256_div_ps, _mm256_loadu_ps, _mm256_set1_ps, _mm_storeu_si128,
        _MM_FROUND_TO_NEAREST_INT,
    };
    let n = out.len().min(sums.len());
    let (out, sums) = (&mut out[..n], &sums[..n]);
    let divisor = _mm256_set1_ps(total);
    let mut lanes_out = out.chunks_exact_mut(8);
    let mut lanes_in = sums.chunks_exact(8);
    for (o, s) in (&mut lanes_out).zip(&mut lanes_in) {
        // SAFETY: `s` and `o` are exactly 8 elements long (`chunks_exact`), so the unaligned
        // 32-byte load reads only `s` and the unaligned 16-byte store writes only `o`; both
        // intrinsics accept any alignment.
        unsafe {
            let quotient = _mm256_div_ps(_mm256_loadu_ps(s.as_ptr()), divisor);
            let halves = _mm256_cvtps_ph::<_MM_FROUND_TO_NEAREST_INT>(quotient);
            _mm_storeu_si128(o.as_mut_ptr().cast(), halves);
        }
    }
    for (o, &s) in lanes_out
        .into_remainder()
        .iter_mut()
        .zip(lanes_in.remainder())
    {
        *o = f32_to_f16_bits(s / total);
    }
}

/// IEEE 754 binary16 bits of `x`, rounding to nearest with ties to even (overflow gives ±inf,
/// NaN stays a quiet NaN).
///
/// Branch-free except for NaN/inf/overflow (so it vectorises), after F. Giesen's
/// `float_to_half_fast3_rtne`: normal halves round the f32 bits in integer arithmetic;
/// subnormal halves are produced exactly by an f32 addition that aligns the significand (the FPU
/// rounds ties to even).
#[must_use]
#[inline]
pub fn f32_to_f16_bits(x: f32) -> u16 {
    const F32_INFTY: u32 = 255 << 23;
    // Largest f32 that rounds below the half infinity: (2 - 2^-11)·2^15 … as bits, 143 << 23.
    const F16_MAX: u32 = (127 + 16) << 23;
    // 0.5 as an f32: adding it to |x| < 2^-14 leaves the half subnormal's bits in the low
    // mantissa bits, rounded to nearest even.
    const DENORM_MAGIC: u32 = ((127 - 15) + (23 - 10) + 1) << 23;
    const SUBNORMAL_LIMIT: u32 = 113 << 23; // 2^-14, the smallest normal half
    let bits = x.to_bits();
    let sign = ((bits >> 16) & 0x8000) as u16;
    let abs = bits & 0x7fff_ffff;
    let h = if abs >= F16_MAX {
        if abs > F32_INFTY {
            0x7e00 | ((abs >> 13) & 0x03ff) as u16
        } else {
            0x7c00
        }
    } else if abs < SUBNORMAL_LIMIT {
        let magic = f32::from_bits(DENORM_MAGIC);
        let shifted = (f32::from_bits(abs) + magic).to_bits();
        (shifted - DENORM_MAGIC) as u16
    } else {
        let odd = (abs >> 13) & 1;
        // Rebias the exponent (−112 << 23) and add the rounding bias 0xfff + odd.
        let rounded = abs
            .wrapping_add((15_u32.wrapping_sub(127) << 23).wrapping_add(0x0fff))
            .wrapping_add(odd);
        (rounded >> 13) as u16
    };
    sign | h
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The previous, branchy rounding (itself checked against NumPy below): an oracle.
    fn reference_f16_bits(x: f32) -> u16 {
        let bits = x.to_bits();
        let sign = ((bits >> 16) & 0x8000) as u16;
        let exponent = ((bits >> 23) & 0xff) as i32;
        let mantissa = bits & 0x007f_ffff;
        if exponent == 0xff {
            let nan = if mantissa == 0 {
                0
            } else {
                0x0200 | (mantissa >> 13) as u16
            };
            return sign | 0x7c00 | nan;
        }
        let e = exponent - 127 + 15;
        if e >= 0x1f {
            return sign | 0x7c00;
        }
        let (value, shift) = if e <= 0 {
            if e < -10 {
                return sign;
            }
            // Subnormal half: value = h · 2^-24, from the 24-bit significand.
            (mantissa | 0x0080_0000, (14 - e) as u32)
        } else {
            ((e as u32) << 23 | mantissa, 13)
        };
        let mut h = value >> shift;
        let rest = value & ((1 << shift) - 1);
        let half = 1 << (shift - 1);
        // A carry out of the mantissa correctly bumps the exponent (up to inf).
        if rest > half || (rest == half && h & 1 == 1) {
            h += 1;
        }
        sign | h as u16
    }

    #[test]
    fn half_precision_matches_the_reference_on_a_sweep_of_all_bit_patterns() {
        // Every 61st f32 bit pattern (70M values, both signs, all exponents, NaNs), plus every
        // pattern near the half overflow, normal/subnormal and zero boundaries.
        let near = [0x477f_e000_u32, 0x3880_0000, 0x3300_0000, 0x7f80_0000, 0];
        let dense = near
            .iter()
            .flat_map(|&b| b.saturating_sub(1 << 14)..b.saturating_add(1 << 14))
            .flat_map(|b| [b, b | 0x8000_0000]);
        for bits in (0..=u32::MAX).step_by(61).chain(dense) {
            let x = f32::from_bits(bits);
            assert_eq!(f32_to_f16_bits(x), reference_f16_bits(x), "{bits:#x}");
        }
    }

    #[test]
    fn half_rows_match_the_software_conversion_on_a_sweep_of_bit_patterns() {
        // `divide_row_f16` (F16C where the CPU has it) against `f32_to_f16_bits` of
        // the same quotient: every 251st bit pattern as sums, divided by a few totals, and rows
        // whose length is not a multiple of the 8 lanes.
        let patterns: Vec<f32> = (0..=u32::MAX).step_by(251).map(f32::from_bits).collect();
        for total in [1.0_f32, 3.0, 0.37] {
            for row in patterns.chunks(4093) {
                let mut out = vec![0_u16; row.len()];
                divide_row_f16(&mut out, row, total);
                for (&h, &s) in out.iter().zip(row) {
                    let expected = f32_to_f16_bits(s / total);
                    if (s / total).is_nan() {
                        assert_eq!(h & 0x7e00, 0x7e00, "{:#x}", s.to_bits());
                    } else {
                        assert_eq!(h, expected, "{:#x} / {total}", s.to_bits());
                    }
                }
            }
        }
    }

    #[test]
    fn half_precision_rounds_like_numpy() {
        let cases: [(f32, u16); 12] = [
            (1.0, 0x3c00),
            (-2.0, 0xc000),
            (0.1, 0x2e66),
            (65504.0, 0x7bff),
            (65519.0, 0x7bff),
            (65520.0, 0x7c00),
            (2f32.powi(-24), 0x0001),
            (2f32.powi(-25), 0x0000),
            (1.5 * 2f32.powi(-25), 0x0001),
            (3.0 * 2f32.powi(-25), 0x0002),
            (2f32.powi(-14), 0x0400),
            (1.0 + 2f32.powi(-11), 0x3c00),
        ];
        for (x, bits) in cases {
            assert_eq!(f32_to_f16_bits(x), bits, "{x:e}");
        }
        assert_eq!(f32_to_f16_bits(1.0 + 3.0 * 2f32.powi(-11)), 0x3c02);
        assert_eq!(f32_to_f16_bits(f32::INFINITY), 0x7c00);
        assert_eq!(f32_to_f16_bits(f32::NAN) & 0x7e00, 0x7e00);
    }
}
