//! Streaming multi-view feature fusion: the mean of a 2D teacher's per-pixel features over the
//! views that see each point (OpenScene's fused features, GGSD paper §3.1).
//!
//! Entry point: [`FusionAccumulator`] — [`FusionAccumulator::add_view`] once per view (any
//! number of views, memory `O(points × channels)`), then [`FusionAccumulator::finish`].
//!
//! Layout: feature maps are `(C, h, w)` row-major `f32` (PyTorch's CHW). Pixels come from
//! [`crate::project_points`] at the projection image's resolution `(H, W)` and are mapped to the
//! feature map by pixel centres: continuous feature coordinate `x_f = (x + 0.5)·w/W − 0.5`
//! (`align_corners=False`, as `torch.nn.functional.interpolate`), then the nearest feature pixel
//! or a bilinear blend of the four around it (clamped at the edges).
//!
//! The running sums are stored channel-major (`C × N`): a view is accumulated one channel plane
//! at a time, so each thread reads one `h × w` plane (it fits in cache) and writes one contiguous
//! row of sums; channels are independent, so the result does not depend on the thread count and
//! sums are added in view order.

use rayon::prelude::*;

use crate::error::{check_finite, GeomError, Result};
use crate::parallel::{self, CHUNK};

/// How a feature map is sampled at a projected pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampling {
    /// The feature pixel whose centre is nearest (OpenScene).
    Nearest,
    /// Bilinear interpolation between the four nearest feature pixel centres.
    Bilinear,
}

/// A `(channels, height, width)` row-major feature map.
#[derive(Debug, Clone, Copy)]
pub struct FeatureMap<'a> {
    /// `channels × height × width` values.
    pub data: &'a [f32],
    /// C.
    pub channels: usize,
    /// h, rows.
    pub height: usize,
    /// w, columns.
    pub width: usize,
}

/// One visible point's sample: up to four flat feature-pixel indices and their weights.
#[derive(Debug, Clone, Copy)]
struct Sample {
    point: usize,
    index: [usize; 4],
    weight: [f32; 4],
}

/// Per-point running sums of features over views, and of the views that saw each point.
#[derive(Debug, Clone)]
pub struct FusionAccumulator {
    num_points: usize,
    channels: usize,
    /// `C × N` channel-major sums of weighted features.
    sums: Vec<f32>,
    /// `(N,)` sums of view weights (1 per view without weighting).
    weights: Vec<f32>,
    /// `(N,)` number of views that saw each point.
    counts: Vec<u32>,
    views: usize,
    /// Set when a view sampled a non-finite feature: its sums were partly added, so the
    /// accumulator refuses further use.
    poisoned: bool,
}

/// The fused features of the points seen at least once.
#[derive(Debug, Clone, PartialEq)]
pub struct Fused {
    /// `(M, C)` row-major mean features of the seen points, in ascending point order.
    pub features: Vec<f32>,
    /// `(N,)` whether each point was seen by at least one view (M of them are).
    pub mask: Vec<bool>,
}

impl FusionAccumulator {
    /// An empty accumulator for `num_points` points and `channels` feature channels (> 0).
    pub fn new(num_points: usize, channels: usize) -> Result<Self> {
        if channels == 0 {
            return Err(GeomError::value("channels", "must be > 0, got 0"));
        }
        let len = num_points
            .checked_mul(channels)
            .ok_or_else(|| GeomError::value("channels", "points × channels overflows"))?;
        Ok(Self {
            num_points,
            channels,
            sums: vec![0.0; len],
            weights: vec![0.0; num_points],
            counts: vec![0; num_points],
            views: 0,
            poisoned: false,
        })
    }

    fn check_usable(&self) -> Result<()> {
        if self.poisoned {
            return Err(GeomError::value(
                "features",
                "of an earlier view were not finite; this accumulator holds partial sums and \
                 cannot be used any more",
            ));
        }
        Ok(())
    }

    /// Number of points N.
    #[must_use]
    pub fn num_points(&self) -> usize {
        self.num_points
    }

    /// Number of channels C.
    #[must_use]
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Views added so far.
    #[must_use]
    pub fn num_views(&self) -> usize {
        self.views
    }

    /// `(N,)` number of views that saw each point.
    #[must_use]
    pub fn counts(&self) -> &[u32] {
        &self.counts
    }

    /// Adds one view.
    ///
    /// * `pixels`: `(N, 2)` row-major `(row, col)` at the projection resolution `image_size`
    ///   `(H, W)`; a negative row or column means the point is not seen (as
    ///   [`crate::Projection::pixels`]).
    /// * `features`: the view's `(C, h, w)` teacher features covering the same field of view
    ///   (`h/H` and `w/W` may differ from 1, e.g. LSeg's 240×320 maps on 480×640 depth, but must
    ///   agree within 2%: a different aspect ratio means the map does not cover the image).
    /// * `weights`: optional `(N,)` non-negative per-point weight of this view (e.g. by viewing
    ///   angle or distance); `None` is the paper's plain average.
    ///
    /// Errors leave the accumulator unchanged, except a non-finite feature value at a sampled
    /// pixel (found during accumulation, so that maps are not scanned twice): the view is then
    /// partly added and the accumulator refuses every later call.
    pub fn add_view(
        &mut self,
        pixels: &[i64],
        image_size: [usize; 2],
        features: &FeatureMap<'_>,
        sampling: Sampling,
        weights: Option<&[f32]>,
    ) -> Result<()> {
        self.check_usable()?;
        let n = self.num_points;
        if pixels.len() != 2 * n {
            return Err(GeomError::shape(
                "pixels",
                format!("({n}, 2)"),
                format!("{} values", pixels.len()),
            ));
        }
        let FeatureMap {
            data,
            channels,
            height: h,
            width: w,
        } = *features;
        if channels != self.channels {
            return Err(GeomError::shape(
                "features",
                format!("({}, h, w) (the accumulator's channels)", self.channels),
                format!("({channels}, {h}, {w})"),
            ));
        }
        if h == 0 || w == 0 || data.len() != channels * h * w {
            return Err(GeomError::shape(
                "features",
                format!("({channels}, {h}, {w}) with h, w > 0"),
                format!("{} values", data.len()),
            ));
        }
        let [big_h, big_w] = image_size;
        if big_h == 0 || big_w == 0 {
            return Err(GeomError::value(
                "image_size",
                format!("must be positive, got {image_size:?}"),
            ));
        }
        let (sy, sx) = (h as f64 / big_h as f64, w as f64 / big_w as f64);
        if (sy / sx - 1.0).abs() > 0.02 {
            return Err(GeomError::shape(
                "features",
                format!("a (C, h, w) map with the aspect ratio of image_size {image_size:?}"),
                format!("({channels}, {h}, {w})"),
            ));
        }
        if let Some(wts) = weights {
            if wts.len() != n {
                return Err(GeomError::shape(
                    "weights",
                    format!("({n},)"),
                    format!("({},)", wts.len()),
                ));
            }
            check_finite("weights", wts)?;
            if let Some(i) = wts.iter().position(|&v| v < 0.0) {
                return Err(GeomError::value(
                    "weights",
                    format!("must be >= 0, got {} at index {i}", wts[i]),
                ));
            }
        }
        if let Some(i) = (0..n).find(|&i| {
            let (r, c) = (pixels[2 * i], pixels[2 * i + 1]);
            r >= 0 && c >= 0 && (r as usize >= big_h || c as usize >= big_w)
        }) {
            return Err(GeomError::value(
                "pixels",
                format!(
                    "row {i} = ({}, {}) is outside image_size {image_size:?}",
                    pixels[2 * i],
                    pixels[2 * i + 1]
                ),
            ));
        }
        let samples = samples(pixels, [sy, sx], [h, w], sampling, weights);
        let taps = match sampling {
            Sampling::Nearest => 1,
            Sampling::Bilinear => 4,
        };
        let plane = h * w;
        let bad_channel = parallel::install(|| {
            self.sums
                .par_chunks_mut(n.max(1))
                .enumerate()
                .filter_map(|(c, row)| {
                    let feature = &data[c * plane..(c + 1) * plane];
                    let mut finite = true;
                    for s in &samples {
                        let mut value = 0.0_f32;
                        for t in 0..taps {
                            value += s.weight[t] * feature[s.index[t]];
                        }
                        finite &= value.is_finite();
                        row[s.point] += value;
                    }
                    if finite {
                        None
                    } else {
                        Some(c)
                    }
                })
                .min()
        });
        if let Some(c) = bad_channel {
            self.poisoned = true;
            return Err(GeomError::value(
                "features",
                format!(
                    "must be finite, found a non-finite value at a sampled pixel of channel {c}"
                ),
            ));
        }
        for s in &samples {
            self.counts[s.point] += 1;
            self.weights[s.point] += weights.map_or(1.0, |wts| wts[s.point]);
        }
        self.views += 1;
        Ok(())
    }

    /// The mean feature (weighted sum / weight sum) of every point seen at least once (with
    /// positive total weight), and the mask of those points. Does not reset the accumulator.
    ///
    /// Errors: no view was added.
    pub fn finish(&self) -> Result<Fused> {
        self.check_usable()?;
        // Blocks of 64 seen points: the block's sums are read as short contiguous runs of each
        // channel row and written as whole output rows (a cache-friendly transpose).
        const BLOCK: usize = 64;
        if self.views == 0 {
            return Err(GeomError::value(
                "views",
                "must contain at least one view, got none",
            ));
        }
        let n = self.num_points;
        let c = self.channels;
        let mask: Vec<bool> = self.weights.iter().map(|&w| w > 0.0).collect();
        let seen: Vec<usize> = (0..n).filter(|&i| mask[i]).collect();
        let mut features = vec![0.0_f32; seen.len() * c];
        parallel::install(|| {
            features
                .par_chunks_mut(BLOCK * c)
                .zip(seen.par_chunks(BLOCK))
                .for_each(|(out, block)| {
                    for ch in 0..c {
                        let row = &self.sums[ch * n..(ch + 1) * n];
                        for (k, &p) in block.iter().enumerate() {
                            out[k * c + ch] = row[p] / self.weights[p];
                        }
                    }
                });
        });
        Ok(Fused { features, mask })
    }
}

/// The feature-map samples of the visible points of one view, in point order.
fn samples(
    pixels: &[i64],
    scale: [f64; 2],
    size: [usize; 2],
    sampling: Sampling,
    weights: Option<&[f32]>,
) -> Vec<Sample> {
    let n = pixels.len() / 2;
    let [h, w] = size;
    // Continuous feature coordinate of a pixel centre, clamped to the map's centres.
    let coord =
        |x: i64, s: f64, len: usize| ((x as f64 + 0.5) * s - 0.5).clamp(0.0, (len - 1) as f64);
    parallel::install(|| {
        (0..n)
            .into_par_iter()
            .with_min_len(CHUNK)
            .filter_map(|i| {
                let (r, c) = (pixels[2 * i], pixels[2 * i + 1]);
                if r < 0 || c < 0 {
                    return None;
                }
                let wt = weights.map_or(1.0, |wts| wts[i]);
                if wt == 0.0 {
                    return None;
                }
                let (y, x) = (coord(r, scale[0], h), coord(c, scale[1], w));
                Some(match sampling {
                    Sampling::Nearest => {
                        // Nearest centre: floor((x + 0.5)·s) before clamping, i.e. round(x_f)
                        // with halves going up.
                        let (fy, fx) = ((y + 0.5).floor() as usize, (x + 0.5).floor() as usize);
                        let (fy, fx) = (fy.min(h - 1), fx.min(w - 1));
                        Sample {
                            point: i,
                            index: [fy * w + fx, 0, 0, 0],
                            weight: [wt, 0.0, 0.0, 0.0],
                        }
                    }
                    Sampling::Bilinear => {
                        let (y0, x0) = (y.floor() as usize, x.floor() as usize);
                        let (y1, x1) = ((y0 + 1).min(h - 1), (x0 + 1).min(w - 1));
                        let (ty, tx) = ((y - y0 as f64) as f32, (x - x0 as f64) as f32);
                        Sample {
                            point: i,
                            index: [y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1],
                            weight: [
                                wt * (1.0 - ty) * (1.0 - tx),
                                wt * (1.0 - ty) * tx,
                                wt * ty * (1.0 - tx),
                                wt * ty * tx,
                            ],
                        }
                    }
                })
            })
            .collect()
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(data: &[f32]) -> FeatureMap<'_> {
        FeatureMap {
            data,
            channels: 2,
            height: 2,
            width: 2,
        }
    }

    #[test]
    fn mean_of_two_views_with_downscaled_features() {
        // 3 points on a 4×4 image; features are 2×2 (scale 0.5), 2 channels.
        let mut acc = FusionAccumulator::new(3, 2).unwrap();
        let plane_a = [1.0, 2.0, 3.0, 4.0, 10.0, 20.0, 30.0, 40.0];
        let plane_b = [5.0, 6.0, 7.0, 8.0, 50.0, 60.0, 70.0, 80.0];
        // View a sees points 0 (pixel (0,0) → feature (0,0)) and 2 (pixel (3,3) → (1,1)).
        acc.add_view(
            &[0, 0, -1, -1, 3, 3],
            [4, 4],
            &map(&plane_a),
            Sampling::Nearest,
            None,
        )
        .unwrap();
        // View b sees point 2 at pixel (2, 1) → feature (1, 0).
        acc.add_view(
            &[-1, -1, -1, -1, 2, 1],
            [4, 4],
            &map(&plane_b),
            Sampling::Nearest,
            None,
        )
        .unwrap();
        let fused = acc.finish().unwrap();
        assert_eq!(fused.mask, vec![true, false, true]);
        assert_eq!(fused.features, vec![1.0, 10.0, 5.5, 55.0]);
        assert_eq!(acc.counts(), &[1, 0, 2]);
    }

    #[test]
    fn non_finite_sampled_feature_poisons() {
        let mut acc = FusionAccumulator::new(2, 2).unwrap();
        let mut data = [0.0; 8];
        data[4 + 3] = f32::NAN; // channel 1, pixel (1, 1): never sampled below
        acc.add_view(
            &[0, 0, -1, -1],
            [2, 2],
            &map(&data),
            Sampling::Nearest,
            None,
        )
        .unwrap();
        let err = acc
            .add_view(
                &[1, 1, -1, -1],
                [2, 2],
                &map(&data),
                Sampling::Nearest,
                None,
            )
            .unwrap_err();
        assert!(err.to_string().contains("channel 1"), "{err}");
        assert!(acc.finish().is_err());
    }

    #[test]
    fn rejects_mismatches() {
        let mut acc = FusionAccumulator::new(1, 2).unwrap();
        assert!(acc.finish().is_err());
        let data = [0.0; 8];
        let map = FeatureMap {
            data: &data,
            channels: 2,
            height: 2,
            width: 2,
        };
        assert!(acc
            .add_view(&[0, 0], [4, 8], &map, Sampling::Nearest, None)
            .is_err());
        assert!(acc
            .add_view(&[4, 0], [4, 4], &map, Sampling::Nearest, None)
            .is_err());
        let three = FeatureMap { channels: 3, ..map };
        assert!(acc
            .add_view(&[0, 0], [4, 4], &three, Sampling::Nearest, None)
            .is_err());
    }
}
