//! [`FusionAccumulator`]: per-point running sums of a stream of views' feature samples.
//!
//! A view's visible points become *samples* — the feature-map taps of each point's pixel (one,
//! or four bilinear ones) with their weights — sorted by pixel, so that the map is read in
//! address order. Each visible point's `C` sums (one contiguous row of the point-major `N × C`
//! sums) then get exactly one addition per view, of the same `f32` values whatever the layout
//! or thread count: results are bitwise independent of both.
//!
//! * A channels-first `(C, h, w)` view is added in tiles of consecutive samples (in pixel
//!   order; 512 KiB of values, 256 samples at 512 channels), in parallel over tiles: a task
//!   gathers its tile group by group of [`GROUP`] (16) channels — 16 sequential plane streams
//!   over the tile's stretch of the map, which the hardware prefetcher follows — into a tile
//!   buffer that stays in its L2 cache, checks it, and adds it to the tile's sums rows. No loop
//!   strides across channels of the map (its plane stride `h·w·4` bytes is a multiple of 4 KiB
//!   for common sizes, so channel-strided accesses alias the same cache sets). A non-finite
//!   sample is found once other tiles were added: the accumulator is then closed (a view is
//!   not staged in an `M × C` buffer first — that costs memory up to the sums' size and time
//!   on every view, for the one case of a broken teacher).
//! * A channels-last view needs no buffer: a sample's `C` values are contiguous in the map, so
//!   a check pass reads the sampled pixels' rows (non-finite values → error, nothing changed)
//!   and the scatter reads them again and adds them to the sums rows.
//!
//! Memory: the `N × C` sums (faulted in in address order at creation, see `memory.rs`), on huge
//! pages where available, plus a tile buffer per thread.

use rayon::prelude::*;

use super::{FeatureMap, Layout, Sampling};
use crate::camera::{visible_pixels, visible_pixels_in_blocks, Camera, DepthTest};
use crate::error::{check_finite, GeomError, Result};
use crate::parallel::CHUNK;
use crate::point_blocks::PointBlocks;
use crate::sort::radix_sort;
use crate::{memory, parallel};

/// Channels per gather group: one 64-byte cache line of `f32` per sample.
pub const GROUP: usize = 16;

/// The feature-map taps of the visible points of one view. Kept in the accumulator and refilled
/// per view (no per-view allocation once the buffers have grown).
#[derive(Debug, Default, Clone)]
struct Samples {
    /// `(M,)` the point of each sample, ascending.
    points: Vec<usize>,
    /// `(M,)` the view weight of each sample (all 1 without weighting).
    view_weights: Vec<f32>,
    /// Nearest sampling: `(pixel, sample, weight)` sorted by pixel (ties by sample).
    nearest: Vec<(usize, usize, f32)>,
    /// Bilinear sampling: `(taps, sample, tap weights)` sorted by the first tap's pixel.
    bilinear: Vec<([usize; 4], usize, [f32; 4])>,
    /// The sorts' scratch buffers, reused.
    sort_nearest: Vec<(usize, usize, f32)>,
    sort_bilinear: Vec<([usize; 4], usize, [f32; 4])>,
}

/// Per-point running sums of features over views, and of the views that saw each point.
#[derive(Debug, Clone)]
pub struct FusionAccumulator {
    pub(super) num_points: usize,
    pub(super) channels: usize,
    /// `N × C` point-major sums of weighted features.
    pub(super) sums: Vec<f32>,
    /// `(N,)` sums of view weights (1 per view without weighting).
    pub(super) weights: Vec<f32>,
    /// `(N,)` number of views that saw each point.
    counts: Vec<u32>,
    pub(super) views: usize,
    /// The current view's samples, reused.
    samples: Samples,
    /// Why no view can be added any more, nor a result taken, if so.
    pub(super) closed: Option<Closed>,
}

/// Why a [`FusionAccumulator`] is no longer usable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Closed {
    /// [`FusionAccumulator::take_means`] or [`FusionAccumulator::take_means_f16`] handed the
    /// sums to a result.
    Taken,
    /// A channels-first view with a non-finite feature was partly added.
    PartlyAdded,
}

impl FusionAccumulator {
    /// An empty accumulator for `num_points` points and `channels` feature channels (> 0).
    pub fn new(num_points: usize, channels: usize) -> Result<Self> {
        if channels == 0 {
            return Err(GeomError::value("channels", "must be > 0, got 0"));
        }
        let len = num_points.checked_mul(channels).ok_or_else(|| {
            GeomError::memory(
                "num_points",
                format!("num_points × channels = {num_points} × {channels} sums (overflows usize)"),
            )
        })?;
        // Fallible: sizes come from the caller, and an allocation failure must be an error, not
        // an abort of the process. The small buffers first, so a failure wastes no page faults.
        let weights = memory::try_filled("num_points", "the (N,) weight sums", num_points, 0.0)?;
        let counts = memory::try_filled("num_points", "the (N,) view counts", num_points, 0)?;
        let what = format!("the num_points × channels = {num_points} × {channels} f32 sums");
        let sums = memory::zeroed_resident("num_points", &what, len)?;
        Ok(Self {
            num_points,
            channels,
            sums,
            weights,
            counts,
            views: 0,
            samples: Samples::default(),
            closed: None,
        })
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
    ///   `(H, W)`; `(-1, -1)` means the point is not seen (as [`crate::Projection::pixels`]),
    ///   any other pixel must lie inside the image.
    /// * `features`: the view's `(C, h, w)` teacher features covering the same field of view
    ///   (`h/H` and `w/W` may differ from 1, e.g. LSeg's 240×320 maps on 480×640 depth, but must
    ///   agree within 2%: a different aspect ratio means the map does not cover the image).
    /// * `weights`: optional `(N,)` non-negative per-point weight of this view (e.g.
    ///   [`view_weights`]); `None` is the paper's plain average. A point with weight 0 counts as
    ///   not seen by this view.
    ///
    /// Errors leave the accumulator unchanged, except a non-finite feature at a sampled pixel
    /// of a `(C, h, w)` channels-first map (unsampled pixels are not read): it is found once part
    /// of the view has been added, and the accumulator is then closed (see the module docs).
    pub fn add_view(
        &mut self,
        pixels: &[i64],
        image_size: [usize; 2],
        features: &FeatureMap<'_>,
        sampling: Sampling,
        weights: Option<&[f32]>,
    ) -> Result<()> {
        let n = self.num_points;
        if pixels.len() != 2 * n {
            return Err(GeomError::shape(
                "pixels",
                format!("({n}, 2)"),
                format!("{} values", pixels.len()),
            ));
        }
        let scale = self.check_features(features, image_size)?;
        let [big_h, big_w] = image_size;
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
        // `(-1, -1)` is the one mark of a point not seen; any other pixel is a seen point and must
        // lie in the image (a half-negative pixel is an error, not silently unseen).
        let unseen = |r: i64, c: i64| r == -1 && c == -1;
        if let Some(i) = (0..n).find(|&i| {
            let (r, c) = (pixels[2 * i], pixels[2 * i + 1]);
            !unseen(r, c) && (r < 0 || c < 0 || r as usize >= big_h || c as usize >= big_w)
        }) {
            return Err(GeomError::value(
                "pixels",
                format!(
                    "row {i} = ({}, {}) is outside image_size {image_size:?} (not-seen points \
                     are (-1, -1))",
                    pixels[2 * i],
                    pixels[2 * i + 1]
                ),
            ));
        }
        let seen: Vec<(usize, [usize; 2], f32)> = (0..n)
            .filter_map(|i| {
                let (r, c) = (pixels[2 * i], pixels[2 * i + 1]);
                let wt = weights.map_or(1.0, |wts| wts[i]);
                (!unseen(r, c) && wt != 0.0).then_some((i, [r as usize, c as usize], wt))
            })
            .collect();
        self.in_pool(|acc| acc.add_samples(seen.len(), |k| seen[k], scale, features, sampling))
    }

    /// [`Self::add_view`] of the points `points` (`(N, 3)` world metres) seen by `camera`, with
    /// the occlusion test `depth` and the `border` of [`crate::project_points`], and without
    /// weights: the same result as projecting first and adding the pixels, without the `(N, 2)`
    /// pixels in between. `features` cover `camera.image_size`.
    ///
    /// Errors: those of [`crate::project_points`] and of [`Self::add_view`]; they leave the
    /// accumulator unchanged (but see [`Self::add_view`] for non-finite features).
    pub fn add_view_from_camera(
        &mut self,
        points: &[f64],
        camera: &Camera,
        depth: Option<&DepthTest<'_>>,
        border: usize,
        features: &FeatureMap<'_>,
        sampling: Sampling,
    ) -> Result<()> {
        let n = self.num_points;
        if points.len() != 3 * n {
            return Err(GeomError::shape(
                "points",
                format!("({n}, 3) (the accumulator's points)"),
                format!("{} values", points.len()),
            ));
        }
        self.add_projected(camera, features, sampling, || {
            visible_pixels(points, camera, depth, border)
        })
    }

    /// Adds, without weights, the visible points `project()` lists (`(point, [row, col])` in
    /// ascending point order) of a view of `camera` with `features`: the shared tail of
    /// [`Self::add_view_from_camera`] and [`Self::add_view_from_blocks`].
    fn add_projected(
        &mut self,
        camera: &Camera,
        features: &FeatureMap<'_>,
        sampling: Sampling,
        project: impl FnOnce() -> Result<Vec<(usize, [usize; 2])>> + Send,
    ) -> Result<()> {
        let scale = self.check_features(features, camera.image_size)?;
        self.in_pool(|acc| {
            let seen = project()?;
            let sample = |k: usize| (seen[k].0, seen[k].1, 1.0);
            acc.add_samples(seen.len(), sample, scale, features, sampling)
        })
    }

    /// Runs `work` (one view's projection and addition) on the crate's pool, entered once: the
    /// serial steps between the parallel ones then run on a pool thread, and the workers are
    /// not woken again for each of them (a wake-up after a pause costs tens of µs:
    /// `docs/benchmarks.md`).
    fn in_pool<R: Send>(&mut self, work: impl FnOnce(&mut Self) -> R + Send) -> R {
        parallel::install(|| work(self))
    }

    /// [`Self::add_view_from_camera`] of the points of `blocks`, which lets the projection skip
    /// the blocks outside the camera's view (build them once per cloud with
    /// [`PointBlocks::new`]): the same result.
    ///
    /// Errors: those of [`Self::add_view_from_camera`].
    pub fn add_view_from_blocks(
        &mut self,
        blocks: &PointBlocks,
        camera: &Camera,
        depth: Option<&DepthTest<'_>>,
        border: usize,
        features: &FeatureMap<'_>,
        sampling: Sampling,
    ) -> Result<()> {
        let n = self.num_points;
        if blocks.num_points() != n {
            return Err(GeomError::shape(
                "points",
                format!("({n}, 3) (the accumulator's points)"),
                format!("({}, 3)", blocks.num_points()),
            ));
        }
        self.add_projected(camera, features, sampling, || {
            visible_pixels_in_blocks(blocks, camera, depth, border)
        })
    }

    /// Checks `features` against the accumulator and the projection's `image_size`; the map's
    /// `(h/H, w/W)` scale.
    fn check_features(
        &self,
        features: &FeatureMap<'_>,
        image_size: [usize; 2],
    ) -> Result<[f64; 2]> {
        self.check_open()?;
        let FeatureMap {
            data,
            channels,
            height: h,
            width: w,
            ..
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
        Ok([sy, sx])
    }

    /// Adds the `count` samples `sample(k)` — `(point, [row, col] at the projection resolution,
    /// weight > 0)` in ascending point order, checked — of one view (see the module docs).
    fn add_samples(
        &mut self,
        count: usize,
        sample: impl Fn(usize) -> (usize, [usize; 2], f32) + Sync,
        scale: [f64; 2],
        features: &FeatureMap<'_>,
        sampling: Sampling,
    ) -> Result<()> {
        let mut samples = std::mem::take(&mut self.samples);
        let size = [features.height, features.width];
        samples.fill(count, sample, scale, size, sampling);
        let result = match features.layout {
            Layout::ChannelsFirst => {
                let result = self.add_tiles(&samples, features);
                if result.is_err() {
                    self.closed = Some(Closed::PartlyAdded);
                }
                result
            }
            Layout::ChannelsLast => {
                let result = check_channels_last(&samples, features);
                if result.is_ok() {
                    self.scatter_channels_last(&samples, features);
                }
                result
            }
        };
        if result.is_ok() {
            count_views(&mut self.counts, &mut self.weights, &samples);
            self.views += 1;
        }
        self.samples = samples;
        result
    }

    /// Gathers and adds a channels-first view tile by tile (see the module docs);
    /// on a non-finite sample, the tiles added so far stay added.
    fn add_tiles(&mut self, samples: &Samples, features: &FeatureMap<'_>) -> Result<()> {
        let c = self.channels;
        let tile = (TILE_VALUES / c).clamp(1, MAX_TILE_SAMPLES);
        let mut rows = rows_in_pixel_order(&mut self.sums, c, samples);
        let bad_channel = parallel::install(|| {
            rows.par_chunks_mut(tile)
                .enumerate()
                .map_init(
                    || vec![0.0_f32; tile * c],
                    |values, (t, rows)| {
                        let values = &mut values[..rows.len() * c];
                        let first = t * tile;
                        let mut finite = true;
                        for g in 0..c.div_ceil(GROUP) {
                            let out = &mut values[g * GROUP..];
                            finite &= gather_group(samples, first, features, g, out, c);
                        }
                        if !finite {
                            return (0..c)
                                .find(|&t| values.chunks_exact(c).any(|row| !row[t].is_finite()));
                        }
                        for ((_, row), values) in rows.iter_mut().zip(values.chunks_exact(c)) {
                            for (sum, value) in row.iter_mut().zip(values) {
                                *sum += value;
                            }
                        }
                        None
                    },
                )
                .flatten()
                .min()
        });
        match bad_channel {
            None => Ok(()),
            Some(channel) => Err(non_finite_feature(channel)),
        }
    }

    /// Adds each sample of a channels-last view (checked by [`check_channels_last`]) straight
    /// from the map: its `C` values are contiguous there as in its sums row.
    fn scatter_channels_last(&mut self, samples: &Samples, features: &FeatureMap<'_>) {
        let c = self.channels;
        let mut rows = rows_in_pixel_order(&mut self.sums, c, samples);
        parallel::install(|| {
            rows.par_chunks_mut(SCATTER_SAMPLES).for_each(|rows| {
                let mut values = vec![0.0; c];
                for (j, row) in rows.iter_mut() {
                    samples.values_channels_last(*j, features, &mut values);
                    for (sum, value) in row.iter_mut().zip(&values) {
                        *sum += value;
                    }
                }
            });
        });
    }

    pub(super) fn check_open(&self) -> Result<()> {
        match self.closed {
            None => Ok(()),
            Some(Closed::Taken) => Err(GeomError::value(
                "accumulator",
                "its sums were handed to a result (take_means); create a new accumulator",
            )),
            Some(Closed::PartlyAdded) => Err(GeomError::value(
                "accumulator",
                "a view with a non-finite feature was partly added to it; create a \
                 new accumulator",
            )),
        }
    }
}

/// Values per tile of a channels-first view (512 KiB of `f32`: the tile stays in the L2 cache between
/// its gather and its addition to the sums).
const TILE_VALUES: usize = 1 << 17;

/// At most this many samples per tile (few channels).
const MAX_TILE_SAMPLES: usize = 1024;

/// Adds one view to the `counts` and `weights` of its samples' points, in parallel over
/// fixed chunks of points (the samples' points are ascending: a chunk's are one run of them).
fn count_views(counts: &mut [u32], weights: &mut [f32], samples: &Samples) {
    let points = &samples.points;
    parallel::install(|| {
        counts
            .par_chunks_mut(CHUNK)
            .zip(weights.par_chunks_mut(CHUNK))
            .enumerate()
            .for_each(|(chunk, (counts, weights))| {
                let first = chunk * CHUNK;
                let start = points.partition_point(|&p| p < first);
                let end = start + points[start..].partition_point(|&p| p < first + counts.len());
                for (&p, &wt) in points[start..end]
                    .iter()
                    .zip(&samples.view_weights[start..end])
                {
                    counts[p - first] += 1;
                    weights[p - first] += wt;
                }
            });
    });
}

/// Samples per parallel scatter task; fixed, so the split never depends on the thread count (it
/// could not change the result anyway: every sums row receives exactly one sample per view).
const SCATTER_SAMPLES: usize = 256;

/// The `C`-value rows of `sums` (point-major) of the visible points, as `(j, row)` in pixel
/// order: `j` indexes the samples in pixel order ([`Samples::pixel_order`]). The rows are split
/// off in point order, then listed in pixel order.
fn rows_in_pixel_order<'a>(
    sums: &'a mut [f32],
    c: usize,
    samples: &Samples,
) -> Vec<(usize, &'a mut [f32])> {
    let mut by_sample: Vec<Option<&mut [f32]>> = Vec::with_capacity(samples.points.len());
    let mut rest = sums;
    let mut next = 0;
    for &p in &samples.points {
        let (row, tail) = rest[(p - next) * c..].split_at_mut(c);
        by_sample.push(Some(row));
        rest = tail;
        next = p + 1;
    }
    samples
        .pixel_order()
        .enumerate()
        .filter_map(|(j, k)| by_sample[k].take().map(|row| (j, row)))
        .collect()
}

/// The first channel with a non-finite sample of a channels-last view, as an error.
fn check_channels_last(samples: &Samples, features: &FeatureMap<'_>) -> Result<()> {
    let c = features.channels;
    let count = samples.nearest.len() + samples.bilinear.len();
    let bad_channel = parallel::install(|| {
        (0..count)
            .into_par_iter()
            .with_min_len(SCATTER_SAMPLES)
            .fold(
                || (vec![0.0; c], None::<usize>),
                |(mut values, bad), j| {
                    samples.values_channels_last(j, features, &mut values);
                    // A branch-free test first (it vectorises); the position only when needed.
                    let finite = values.iter().fold(true, |all, v| all & v.is_finite());
                    let here = (!finite)
                        .then(|| values.iter().position(|v| !v.is_finite()))
                        .flatten();
                    let bad = match (bad, here) {
                        (Some(a), Some(b)) => Some(a.min(b)),
                        (a, b) => a.or(b),
                    };
                    (values, bad)
                },
            )
            .filter_map(|(_, bad)| bad)
            .min()
    });
    match bad_channel {
        None => Ok(()),
        Some(channel) => Err(non_finite_feature(channel)),
    }
}

/// The error for a non-finite sample in `channel`.
fn non_finite_feature(channel: usize) -> GeomError {
    GeomError::value(
        "features",
        format!("must be finite, found a non-finite value at a sampled pixel of channel {channel}"),
    )
}

/// Gathers channel group `g` (channels `16g..`, at most [`GROUP`]) of the samples from the
/// `first`-th on, in pixel order, into `out`: the `k`-th sample's values at `out[k·stride..]`,
/// for as many samples as `out` has lines of `stride` values (the last line may be shorter,
/// down to the group's width): a tile's rows, `stride = C` apart. Whether all gathered values are
/// finite.
fn gather_group(
    samples: &Samples,
    first: usize,
    features: &FeatureMap<'_>,
    g: usize,
    out: &mut [f32],
    stride: usize,
) -> bool {
    let plane = features.height * features.width;
    let width = GROUP.min(features.channels - g * GROUP);
    let maps = &features.data[g * GROUP * plane..(g * GROUP + width) * plane];
    if width == GROUP {
        gather_lines::<GROUP>(samples, first, maps, plane, out, stride)
    } else {
        gather_lines::<0>(samples, first, maps, plane, out, stride)
    }
}

/// [`gather_group`] of the group's planes `maps`. `WIDTH` is the group width when known at
/// compile time (the common full group, unrolled), 0 for the narrower last group.
fn gather_lines<const WIDTH: usize>(
    samples: &Samples,
    first: usize,
    maps: &[f32],
    plane: usize,
    out: &mut [f32],
    stride: usize,
) -> bool {
    let width = if WIDTH == 0 {
        maps.len() / plane
    } else {
        WIDTH
    };
    let mut finite = true;
    // Line `k` of `out` is the `(first + k)`-th sample in pixel order: written in order.
    let lines = out.chunks_mut(stride);
    if samples.bilinear.is_empty() {
        for (&(i, _, wt), line) in samples.nearest[first..].iter().zip(lines) {
            for (t, o) in line[..width].iter_mut().enumerate() {
                let value = wt * maps[t * plane + i];
                finite &= value.is_finite();
                *o = value;
            }
        }
    } else {
        for (&(taps, _, tw), line) in samples.bilinear[first..].iter().zip(lines) {
            for (t, o) in line[..width].iter_mut().enumerate() {
                let map = &maps[t * plane..(t + 1) * plane];
                let value = tw[0] * map[taps[0]]
                    + tw[1] * map[taps[1]]
                    + tw[2] * map[taps[2]]
                    + tw[3] * map[taps[3]];
                finite &= value.is_finite();
                *o = value;
            }
        }
    }
    finite
}

impl Samples {
    /// The `C` weighted values of the `j`-th sample in pixel order from a channels-last map:
    /// the same operations, in the same order, as the channels-first gather (so the two layouts
    /// give bitwise the same sums).
    fn values_channels_last(&self, j: usize, features: &FeatureMap<'_>, out: &mut [f32]) {
        let c = features.channels;
        let map = features.data;
        if self.bilinear.is_empty() {
            let (i, _, wt) = self.nearest[j];
            for (o, &x) in out.iter_mut().zip(&map[i * c..(i + 1) * c]) {
                *o = wt * x;
            }
        } else {
            let (taps, _, tw) = self.bilinear[j];
            let [a, b, cc, d] = taps.map(|i| &map[i * c..(i + 1) * c]);
            for (t, o) in out.iter_mut().enumerate() {
                *o = tw[0] * a[t] + tw[1] * b[t] + tw[2] * cc[t] + tw[3] * d[t];
            }
        }
    }

    /// The sample index (into `points`) of each sample, in pixel order.
    fn pixel_order(&self) -> impl Iterator<Item = usize> + '_ {
        let nearest = self.nearest.iter().map(|&(_, k, _)| k);
        let bilinear = self.bilinear.iter().map(|&(_, k, _)| k);
        nearest.chain(bilinear)
    }

    /// Refills with the feature-map taps of the `count` samples `sample(k)` of one view (see
    /// [`FusionAccumulator::add_samples`]), in parallel over samples.
    fn fill(
        &mut self,
        count: usize,
        sample: impl Fn(usize) -> (usize, [usize; 2], f32) + Sync,
        scale: [f64; 2],
        size: [usize; 2],
        sampling: Sampling,
    ) {
        let [h, w] = size;
        // Continuous feature coordinate of a pixel centre, clamped to the map's centres.
        let coord = |x: usize, s: f64, len: usize| {
            ((x as f64 + 0.5) * s - 0.5).clamp(0.0, (len - 1) as f64)
        };
        let nearest = |k: usize| {
            let (_, [r, c], wt) = sample(k);
            let (y, x) = (coord(r, scale[0], h), coord(c, scale[1], w));
            // The nearest centre, halves going up: floor(x_f + 0.5) = floor((x + 0.5)·s) inside
            // the map.
            let (fy, fx) = ((y + 0.5).floor() as usize, (x + 0.5).floor() as usize);
            (fy.min(h - 1) * w + fx.min(w - 1), k, wt)
        };
        let bilinear = |k: usize| {
            let (_, [r, c], wt) = sample(k);
            let (y, x) = (coord(r, scale[0], h), coord(c, scale[1], w));
            let (y0, x0) = (y.floor() as usize, x.floor() as usize);
            let (y1, x1) = ((y0 + 1).min(h - 1), (x0 + 1).min(w - 1));
            let (ty, tx) = ((y - y0 as f64) as f32, (x - x0 as f64) as f32);
            (
                [y0 * w + x0, y0 * w + x1, y1 * w + x0, y1 * w + x1],
                k,
                [
                    wt * (1.0 - ty) * (1.0 - tx),
                    wt * (1.0 - ty) * tx,
                    wt * ty * (1.0 - tx),
                    wt * ty * tx,
                ],
            )
        };
        self.points.clear();
        self.view_weights.clear();
        self.nearest.clear();
        self.bilinear.clear();
        // In parallel (each sample's entries depend on it alone), in sample order.
        parallel::install(|| {
            let all = || (0..count).into_par_iter().with_min_len(1024);
            self.points.par_extend(all().map(|k| sample(k).0));
            self.view_weights.par_extend(all().map(|k| sample(k).2));
            match sampling {
                Sampling::Nearest => self.nearest.par_extend(all().map(nearest)),
                Sampling::Bilinear => self.bilinear.par_extend(all().map(bilinear)),
            }
        });
        // By pixel, ties in sample order (the order they were pushed in: the sort is stable).
        radix_sort(
            &mut self.nearest,
            |&(i, _, _)| i,
            h * w,
            &mut self.sort_nearest,
        );
        radix_sort(
            &mut self.bilinear,
            |&(taps, _, _)| taps[0],
            h * w,
            &mut self.sort_bilinear,
        );
    }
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
            layout: Layout::ChannelsFirst,
        }
    }

    fn rows(data: &[f32]) -> FeatureMap<'_> {
        FeatureMap {
            layout: Layout::ChannelsLast,
            ..map(data)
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
        let fused = acc.means().unwrap();
        assert_eq!(fused.feature_mask, vec![true, false, true]);
        assert_eq!(fused.features, vec![1.0, 10.0, 5.5, 55.0]);
        assert_eq!(acc.counts(), &[1, 0, 2]);
    }

    #[test]
    fn channels_first_tiles_sum_bitwise_as_channels_last_views() {
        // 3000 points (three tiles of 1024 samples at 37 channels: full groups and a partial
        // one), nearest and bilinear, with weights; views of most and of few points. The
        // channels-last path (no tiles, no groups) is the reference: every sums row gets the
        // same f32 additions in the same order either way.
        let (n, c, h, w) = (3000, 37, 9, 12);
        let mut next = crate::test_rng::below(0x2545_f491_4f6c_dd1d);
        for sampling in [Sampling::Nearest, Sampling::Bilinear] {
            let mut first = FusionAccumulator::new(n, c).unwrap();
            let mut last = FusionAccumulator::new(n, c).unwrap();
            for view in 0..4 {
                let data: Vec<f32> = (0..c * h * w)
                    .map(|_| (next(2001) as f32 - 1000.0) / 9.0)
                    .collect();
                // The same map, (h, w, C) row-major.
                let hwc: Vec<f32> = (0..h * w)
                    .flat_map(|p| (0..c).map(move |t| (p, t)))
                    .map(|(p, t)| data[t * h * w + p])
                    .collect();
                let pixels: Vec<i64> = (0..n)
                    .flat_map(|_| {
                        if next(10) < if view % 2 == 0 { 9 } else { 1 } {
                            [next(2 * h as u64) as i64, next(2 * w as u64) as i64]
                        } else {
                            [-1, -1]
                        }
                    })
                    .collect();
                let weights: Vec<f32> = (0..n).map(|_| next(5) as f32 / 4.0).collect();
                let planes = FeatureMap {
                    data: &data,
                    channels: c,
                    height: h,
                    width: w,
                    layout: Layout::ChannelsFirst,
                };
                let rows = FeatureMap {
                    data: &hwc,
                    layout: Layout::ChannelsLast,
                    ..planes
                };
                let weights = (view == 3).then_some(&weights[..]);
                first
                    .add_view(&pixels, [2 * h, 2 * w], &planes, sampling, weights)
                    .unwrap();
                last.add_view(&pixels, [2 * h, 2 * w], &rows, sampling, weights)
                    .unwrap();
            }
            assert_eq!(first.counts(), last.counts());
            let (a, b) = (first.means().unwrap(), last.means().unwrap());
            assert_eq!(a.feature_mask, b.feature_mask);
            let bits = |f: &[f32]| f.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a.features), bits(&b.features));
        }
    }

    #[test]
    fn channels_first_non_finite_feature_closes_the_accumulator() {
        let mut acc = FusionAccumulator::new(2, 2).unwrap();
        let mut data = [1.0; 8];
        data[4 + 3] = f32::INFINITY; // channel 1, pixel (1, 1)
        acc.add_view(
            &[0, 0, -1, -1],
            [2, 2],
            &map(&data),
            Sampling::Nearest,
            None,
        )
        .unwrap();
        let err = acc
            .add_view(&[1, 1, 0, 0], [2, 2], &map(&data), Sampling::Nearest, None)
            .unwrap_err();
        assert!(err.to_string().contains("channel 1"), "{err}");
        for err in [
            acc.add_view(
                &[0, 0, -1, -1],
                [2, 2],
                &map(&data),
                Sampling::Nearest,
                None,
            )
            .unwrap_err(),
            acc.means().unwrap_err(),
            acc.take_means_f16().unwrap_err(),
        ] {
            assert!(err.to_string().contains("partly added"), "{err}");
        }
    }

    #[test]
    fn channels_last_non_finite_feature_is_rejected_without_side_effects() {
        let mut acc = FusionAccumulator::new(2, 2).unwrap();
        let mut data = [0.0; 8];
        data[3 * 2 + 1] = f32::NAN; // pixel (1, 1), channel 1: never sampled below
        acc.add_view(
            &[0, 0, -1, -1],
            [2, 2],
            &rows(&data),
            Sampling::Nearest,
            None,
        )
        .unwrap();
        let err = acc
            .add_view(
                &[1, 1, -1, -1],
                [2, 2],
                &rows(&data),
                Sampling::Nearest,
                None,
            )
            .unwrap_err();
        assert!(err.to_string().contains("channel 1"), "{err}");
        assert_eq!(acc.num_views(), 1);
        assert_eq!(acc.means().unwrap().features, vec![0.0, 0.0]);
    }

    #[test]
    fn rejects_mismatches() {
        let mut acc = FusionAccumulator::new(1, 2).unwrap();
        assert!(acc.means().is_err());
        let data = [0.0; 8];
        let map = FeatureMap {
            data: &data,
            channels: 2,
            height: 2,
            width: 2,
            layout: Layout::ChannelsFirst,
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
        // Only (-1, -1) marks a point not seen: a half-negative pixel is outside the image.
        for pixel in [[-5, 3], [3, -1], [-2, -2]] {
            let err = acc
                .add_view(&pixel, [4, 4], &map, Sampling::Nearest, None)
                .unwrap_err();
            assert!(err.to_string().contains("row 0 = ("), "{err}");
        }
        acc.add_view(&[-1, -1], [4, 4], &map, Sampling::Nearest, None)
            .unwrap();
        assert_eq!(acc.counts(), &[0]);
    }

    #[test]
    fn impossible_sizes_are_errors_not_aborts() {
        for (n, c) in [(1 << 40, 1), (1 << 36, 1), (1 << 61, 1), (1 << 40, 1 << 30)] {
            let err = FusionAccumulator::new(n, c).unwrap_err();
            assert!(matches!(err, GeomError::Memory { .. }), "{err}");
            assert!(
                err.to_string().starts_with("num_points: cannot allocate"),
                "{err}"
            );
        }
    }
}
