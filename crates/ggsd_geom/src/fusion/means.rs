//! The fused means of a [`FusionAccumulator`]: `sums / weights` of the points seen at least once,
//! as `f32` or IEEE halves, into a new buffer ([`FusionAccumulator::means`],
//! [`FusionAccumulator::means_f16`]) or written over the sums' own memory
//! ([`FusionAccumulator::take_means`], [`FusionAccumulator::take_means_f16`]), bitwise the same
//! values either way.

use rayon::prelude::*;

use super::accumulator::{Closed, FusionAccumulator};
use crate::error::{GeomError, Result};
use crate::{memory, parallel, simd};

/// The `f32` fused features of the points seen at least once.
#[derive(Debug, Clone, PartialEq)]
pub struct Fused {
    /// `(M, C)` row-major mean features of the seen points, in ascending point order.
    pub features: Vec<f32>,
    /// `(N,)` whether each point was seen by at least one view (M of them are).
    pub feature_mask: Vec<bool>,
}

/// The fused features rounded to IEEE half precision, as the raw bits of `M·C` halves packed
/// two per `f32` word in memory order (the first of a pair at the lower address; a last
/// unpaired half is followed by zero bits): the words reinterpreted as `u16` (e.g. a NumPy
/// `.view(np.float16)`) read the `(M, C)` halves in row-major order. Words, not `u16`s, so that
/// [`FusionAccumulator::take_means_f16`] can hand over the sums' own allocation.
#[derive(Debug, Clone, PartialEq)]
pub struct FusedHalf {
    /// `ceil(M·C / 2)` words of packed halves.
    pub words: Vec<f32>,
    /// `M·C`, the number of halves.
    pub len: usize,
    /// `(N,)` whether each point was seen by at least one view (M of them are).
    pub feature_mask: Vec<bool>,
}

impl FusedHalf {
    /// The `M·C` halves' bits, row-major `(M, C)`.
    #[must_use]
    pub fn halves(&self) -> &[u16] {
        &bytemuck::cast_slice(&self.words)[..self.len]
    }
}

impl FusionAccumulator {
    /// The mean feature (weighted sum / weight sum) of every point seen at least once (with
    /// positive total weight), and the mask of those points. Does not change the accumulator.
    ///
    /// Errors: no view was added; the accumulator is closed.
    pub fn means(&self) -> Result<Fused> {
        let (feature_mask, seen) = self.seen()?;
        let c = self.channels;
        let mut features = memory::zeroed("num_points", "the (M, C) means", seen.len() * c)?;
        convert_rows(&mut features, &self.sums, 0, &seen, &self.weights, c);
        Ok(Fused {
            features,
            feature_mask,
        })
    }

    /// [`Self::means`] rounded to IEEE half precision (round to nearest, ties to even, as
    /// NumPy's `astype(np.float16)` of the `f32` means), written directly without an `M × C`
    /// `f32` intermediate.
    ///
    /// Errors: those of [`Self::means`].
    pub fn means_f16(&self) -> Result<FusedHalf> {
        let (feature_mask, seen) = self.seen()?;
        let c = self.channels;
        let len = seen.len() * c;
        let mut words = memory::zeroed("num_points", "the (M, C) half means", len.div_ceil(2))?;
        let halves: &mut [u16] = bytemuck::cast_slice_mut(&mut words);
        convert_rows(&mut halves[..len], &self.sums, 0, &seen, &self.weights, c);
        Ok(FusedHalf {
            words,
            len,
            feature_mask,
        })
    }

    /// [`Self::means`] written over the sums' own memory instead of a new buffer: the sums are
    /// handed over, so no further view can be added nor result taken (counts stay readable).
    ///
    /// Why: the result is most of the sums' size, and a fresh buffer of that size costs more to
    /// fault in (the kernel zeroes every new page) than computing the means. The seen rows are
    /// converted in order, in blocks of ranks such that no row is overwritten before it is read
    /// (see `take_rows`). Bitwise the values of [`Self::means`].
    ///
    /// Errors: no view was added; the accumulator is closed (the sums were already taken).
    pub fn take_means(&mut self) -> Result<Fused> {
        let (feature_mask, seen) = self.seen()?;
        let mut features = std::mem::take(&mut self.sums);
        self.closed = Some(Closed::Taken);
        let len = take_rows::<f32>(&mut features, &seen, &self.weights, self.channels);
        features.truncate(len);
        // Gives the tail back to the allocator (for large buffers an in-place `mremap`).
        features.shrink_to_fit();
        Ok(Fused {
            features,
            feature_mask,
        })
    }

    /// [`Self::means_f16`] written over the sums' own memory, as [`Self::take_means`]: bitwise
    /// the halves of [`Self::means_f16`], in the same packed words.
    ///
    /// Errors: those of [`Self::take_means`].
    pub fn take_means_f16(&mut self) -> Result<FusedHalf> {
        let (feature_mask, seen) = self.seen()?;
        let mut words = std::mem::take(&mut self.sums);
        self.closed = Some(Closed::Taken);
        let len = take_rows::<u16>(&mut words, &seen, &self.weights, self.channels);
        if len % 2 == 1 {
            // The pad after a last unpaired half: zero bits, not leftover sums.
            bytemuck::cast_slice_mut::<f32, u16>(&mut words)[len] = 0;
        }
        words.truncate(len.div_ceil(2));
        words.shrink_to_fit();
        Ok(FusedHalf {
            words,
            len,
            feature_mask,
        })
    }

    /// The mask of the points seen at least once (positive total weight) and their indices.
    ///
    /// Errors: no view was added; the accumulator is closed.
    fn seen(&self) -> Result<(Vec<bool>, Vec<usize>)> {
        self.check_open()?;
        if self.views == 0 {
            return Err(GeomError::value(
                "views",
                "must contain at least one view, got none",
            ));
        }
        let mask: Vec<bool> = self.weights.iter().map(|&w| w > 0.0).collect();
        let seen = (0..self.num_points).filter(|&p| mask[p]).collect();
        Ok((mask, seen))
    }
}

/// An element type of the fused means: `f32`, or `u16` for the bits of IEEE halves.
trait Mean: Copy + Default + Send + Sync + bytemuck::Pod {
    /// `out[i] = sums[i] / total`, as `Self`: one row of the means.
    fn write_row(out: &mut [Self], sums: &[f32], total: f32);
}

impl Mean for f32 {
    fn write_row(out: &mut [f32], sums: &[f32], total: f32) {
        simd::divide_row(out, sums, total);
    }
}

impl Mean for u16 {
    fn write_row(out: &mut [u16], sums: &[f32], total: f32) {
        simd::divide_row_f16(out, sums, total);
    }
}

/// Seen rows per block of [`FusionAccumulator::take_means`] and [`FusionAccumulator::take_means_f16`] (1 MiB of halves or 2 MiB of `f32`
/// for 512 channels: the block buffer stays in the caches between its fill and its copy).
const TAKE_ROWS: usize = 1024;

/// The means of the sums rows of `points`, each as `T`, into consecutive `c`-value rows of
/// `out`; in parallel over rows. `sums` holds the rows from point `first` on.
fn convert_rows<T: Mean>(
    out: &mut [T],
    sums: &[f32],
    first: usize,
    points: &[usize],
    weights: &[f32],
    c: usize,
) {
    parallel::install(|| {
        out.par_chunks_mut(c)
            .zip(points.par_iter())
            .with_min_len(64)
            .for_each(|(row, &p)| {
                let at = (p - first) * c;
                T::write_row(row, &sums[at..at + c], weights[p]);
            });
    });
}

/// Writes the means of the sums rows of `seen` (ascending) over `words` itself, as `T` from
/// the start of its memory; returns the number of `T` written.
///
/// The `r`-th seen point `p ≥ r` goes to `T` values `r·C..(r + 1)·C`. Ranks are converted in
/// blocks, in order, each in parallel over its rows:
/// * A block `a..b` whose output would reach past word `a·C`, where its own sources start
///   (always so for `f32` output), is converted into a buffer of [`TAKE_ROWS`] rows (in the
///   caches) and then copied into place: its output lands before word `b·C`, where the rows of
///   the later blocks (points `≥ b`) start.
/// * Otherwise (halves from rank [`TAKE_ROWS`] on) the block `a..2a` is converted straight into
///   place: its `2a·C` halves end at word `a·C`, so output and sources (points `≥ a`) are
///   disjoint slices of `words`. Seven such blocks cover a 154k-point scene, instead of 150
///   buffered ones and their copies.
fn take_rows<T: Mean>(words: &mut [f32], seen: &[usize], weights: &[f32], c: usize) -> usize {
    let size = std::mem::size_of::<T>();
    let mut block = Vec::new();
    let mut done = 0;
    while done < seen.len() {
        let a = done;
        // The ranks whose output ends at or before word `a·C`.
        let direct_end = (a * 4 / size).min(seen.len());
        if direct_end >= a + TAKE_ROWS.min(seen.len() - a) {
            let (targets, sources) = words.split_at_mut(a * c);
            let targets: &mut [T] = bytemuck::cast_slice_mut(targets);
            let points = &seen[a..direct_end];
            convert_rows(
                &mut targets[a * c..direct_end * c],
                sources,
                a,
                points,
                weights,
                c,
            );
            done = direct_end;
        } else {
            let points = &seen[a..(a + TAKE_ROWS).min(seen.len())];
            block.resize(points.len() * c, T::default());
            convert_rows(&mut block, words, 0, points, weights, c);
            let target: &mut [T] = bytemuck::cast_slice_mut(&mut *words);
            parallel_copy(&mut target[a * c..(a + points.len()) * c], &block);
            done += points.len();
        }
    }
    done * c
}

/// `target.copy_from_slice(source)`, in parallel chunks (one thread cannot saturate the memory).
fn parallel_copy<T: Copy + Send + Sync>(target: &mut [T], source: &[T]) {
    const CHUNK_BYTES: usize = 64 << 10;
    let chunk = (CHUNK_BYTES / std::mem::size_of::<T>().max(1)).max(1);
    parallel::install(|| {
        target
            .par_chunks_mut(chunk)
            .zip(source.par_chunks(chunk))
            .for_each(|(t, s)| t.copy_from_slice(s));
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fusion::{FeatureMap, Layout, Sampling};

    /// Unpacks packed half words into halves, in memory order.
    fn unpack_halves(words: &[f32], len: usize) -> Vec<u16> {
        let bytes: Vec<u8> = words
            .iter()
            .flat_map(|w| w.to_bits().to_ne_bytes())
            .collect();
        bytes
            .chunks_exact(2)
            .map(|b| u16::from_ne_bytes([b[0], b[1]]))
            .take(len)
            .collect()
    }

    #[test]
    fn taken_means_equal_finish_bitwise_in_place() {
        // Odd and even channel counts (halves straddling words), views that see every point
        // (each row converted onto itself or its neighbour) and views that see few.
        let mut next = crate::test_rng::below(0x9e37_79b9_7f4a_7c15);
        // More points than one buffered take block (TAKE_ROWS), seen densely and sparsely.
        for (n, c, dense) in [
            (1, 1, true),
            (7, 3, true),
            (40, 5, false),
            (33, 16, false),
            (64, 2, true),
            (2 * TAKE_ROWS + 37, 3, true),
            (3 * TAKE_ROWS + 5, 4, false),
            // Several blocks converted straight into place (ranks TAKE_ROWS.. in doubling
            // blocks), after dense and sparse views.
            (9 * TAKE_ROWS + 11, 3, true),
            (12 * TAKE_ROWS + 1, 2, false),
        ] {
            let mut acc = FusionAccumulator::new(n, c).unwrap();
            let (h, w) = (4, 6);
            for _ in 0..3 {
                let data: Vec<f32> = (0..c * h * w)
                    .map(|_| (next(2001) as f32 - 1000.0) / 7.0)
                    .collect();
                let pixels: Vec<i64> = (0..n)
                    .flat_map(|_| {
                        if dense || next(3) == 0 {
                            [next(h as u64) as i64, next(w as u64) as i64]
                        } else {
                            [-1, -1]
                        }
                    })
                    .collect();
                let features = FeatureMap {
                    data: &data,
                    channels: c,
                    height: h,
                    width: w,
                    layout: Layout::ChannelsFirst,
                };
                acc.add_view(&pixels, [h, w], &features, Sampling::Nearest, None)
                    .unwrap();
            }
            let full = acc.means().unwrap();
            let half = acc.means_f16().unwrap();
            assert_eq!(half.feature_mask, full.feature_mask);
            let mut copy = acc.clone();
            let taken = acc.take_means().unwrap();
            assert_eq!(taken.feature_mask, full.feature_mask);
            assert_eq!(
                taken
                    .features
                    .iter()
                    .map(|x| x.to_bits())
                    .collect::<Vec<_>>(),
                full.features
                    .iter()
                    .map(|x| x.to_bits())
                    .collect::<Vec<_>>()
            );
            let taken = copy.take_means_f16().unwrap();
            assert_eq!(taken.feature_mask, half.feature_mask);
            assert_eq!(taken.len, half.len);
            assert_eq!(taken.words.len(), half.len.div_ceil(2));
            assert_eq!(unpack_halves(&taken.words, half.len), half.halves());
            // Both pad a last unpaired half with zero bits.
            if half.len % 2 == 1 {
                assert_eq!(unpack_halves(&taken.words, half.len + 1)[half.len], 0);
                assert_eq!(unpack_halves(&half.words, half.len + 1)[half.len], 0);
            }
            // Taken: counts stay, everything else is refused.
            assert_eq!(copy.counts().len(), n);
            assert!(copy.take_means_f16().is_err());
            assert!(copy.take_means().is_err());
            assert!(copy.means().is_err());
            let empty = vec![0.0; c * 4];
            let features = FeatureMap {
                data: &empty,
                channels: c,
                height: 2,
                width: 2,
                layout: Layout::ChannelsFirst,
            };
            let err = copy
                .add_view(&vec![-1; 2 * n], [2, 2], &features, Sampling::Nearest, None)
                .unwrap_err();
            assert!(err.to_string().contains("take_means"), "{err}");
        }
        assert!(FusionAccumulator::new(3, 2).unwrap().take_means().is_err());
    }
}
