//! Streaming multi-view feature fusion: the mean of a 2D teacher's per-pixel features over the
//! views that see each point (OpenScene's fused features, GGSD paper §3.1).
//!
//! Entry point: [`FusionAccumulator`] — [`FusionAccumulator::add_view`] (pixels from
//! [`crate::project_points`]) or [`FusionAccumulator::add_view_from_camera`] (projection and
//! sampling in one pass, without the `(N, 2)` pixels; the same result) once per view (any
//! number of views, memory `O(points × channels)`), then [`FusionAccumulator::finish`].
//! Optional extra: [`view_weights`] gives a view's built-in [`ViewWeighting`] (viewing angle,
//! distance) for `add_view`'s weights; without weights the fusion is the paper's plain mean.
//!
//! Maps are `(C, h, w)` `f32`, in either memory [`Layout`]: channel planes (PyTorch's CHW, the
//! teachers' output) or channels-last (`torch.channels_last`). Pixels at the projection image's
//! resolution `(H, W)` are mapped to the feature map by pixel centres: continuous feature
//! coordinate `x_f = (x + 0.5)·w/W − 0.5` (`align_corners=False`, as
//! `torch.nn.functional.interpolate`), then the nearest feature pixel or a bilinear blend of the
//! four around it (clamped at the edges).
//!
//! Each visible point's `C` sums (one contiguous row of the point-major `N × C` sums) get exactly
//! one addition per view, of the same `f32` values whatever the layout or thread count, in view
//! order: results are bitwise independent of both. A *staged* channels-first view (the
//! default) is added in two passes, both visiting the samples in pixel order:
//!
//! 1. Gather, in parallel over groups of [`GROUP`] (16) channels: each task reads its 16 feature
//!    planes forwards — 16 sequential streams, which the hardware prefetcher follows, and every
//!    cache line of the map is fetched at most once — and writes the samples' 16 values (one
//!    64-byte line each) one after the other into its group-major block of a buffer kept between
//!    views: a sequential write stream too. Non-finite samples are found here, before any sum
//!    changes (errors leave the accumulator unchanged).
//! 2. Scatter, in parallel over fixed chunks of samples: each sample's sums row gets its
//!    `C / 16` buffer lines added; the buffer is read as `C / 16` sequential streams, the rows
//!    (random, but `4·C` contiguous bytes each) once.
//!
//! Measured on the 2-core development VM (`benchmarks/bench_fusion.py`, 10k visible points of
//! 200k, 512 × 240 × 320 maps): writing the buffer in point order instead (random lines) cost as
//! much as reading the whole map; scattering in point order from a pixel-ordered buffer
//! (random lines again) as much again. No loop strides across channels of the map (its plane
//! stride `h·w·4` bytes is a multiple of 4 KiB for common sizes, so channel-strided accesses all
//! alias the same cache sets: 2× slower measured); the buffer's group blocks are padded by one
//! line for the same reason. Traffic per view: the map's sampled lines (most of the map), the
//! `M × C` buffer written and read, the `M × C` sums of the visible points read and written.
//!
//! An *unstaged* channels-first view ([`FusionAccumulator::set_staged`]) is added in tiles of
//! consecutive samples in pixel order (512 KiB of values: 256 samples at 512 channels), in
//! parallel over tiles: a task gathers its tile group by group (16 plane streams over the tile's
//! stretch of the map) into a tile buffer that stays in its L2 cache, checks it, and adds it to
//! the tile's sums rows. No `M × C` buffer goes through memory (measured: 12.8 → 11.7 ms/view,
//! medians of alternating runs), but a non-finite sample is found after other tiles were added,
//! so the accumulator is then closed. On the benchmark the tiles' gathers read the maps at
//! ~25 GB/s (the VM's 2-thread read rate) and their additions run at ~21 GB/s: together ~8 of
//! the ~11 ms a view takes; projection, sample preparation and the per-scene sums and result
//! the rest. Prefetching the next samples' lines, or the tile's sums rows during its gather,
//! measured no better.
//!
//! A channels-last view needs no buffer: a sample's `C` values are contiguous in the map, so a
//! check pass reads the sampled pixels' rows (non-finite values → error, nothing changed) and the
//! scatter reads them again and adds them to the sums rows — traffic `3 × M × C` values plus the
//! rows read, instead of most of the map.
//!
//! Memory: `N × C` sums (faulted in in address order at creation: in random order it costs 6×
//! more, see `memory.rs`) plus, for staged channels-first views, the buffer (`M ≤ N` lines per
//! group), both on huge pages where available; unstaged, a tile buffer per thread. [`FusionAccumulator::take_means`] writes the result over
//! the sums (no second buffer of most of their size to fault in: measured 130–210 ms per 200k ×
//! 512 scene, as much as 3–4 ms per view of the benchmark's 50).

use rayon::prelude::*;

use crate::camera::{visible_pixels, visible_pixels_in_blocks, Camera, DepthTest};
use crate::error::{check_finite, rows_of, GeomError, Result};
use crate::parallel::CHUNK;
use crate::point_blocks::PointBlocks;
use crate::sort::radix_sort;
use crate::{memory, parallel};

/// How a feature map is sampled at a projected pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampling {
    /// The feature pixel whose centre is nearest (OpenScene).
    Nearest,
    /// Bilinear interpolation between the four nearest feature pixel centres.
    Bilinear,
}

/// A built-in per-view weighting of the points (an extra, off by default: the paper averages the
/// views with equal weight). The weight of view `v` for point `p` multiplies its feature sample
/// in the sums and its count in the denominator, giving the weighted mean
/// `Σ_v w_v f_v / Σ_v w_v`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ViewWeighting {
    /// `|cos θ|`, θ the angle between the point's normal and the ray from the camera centre to
    /// the point: views that face the surface count more than grazing ones. Normals need not
    /// be unit length nor oriented; a zero normal (no orientation known) gives weight 1. A
    /// view exactly edge-on (weight 0) counts as not seeing the point.
    ViewingAngle,
    /// `1 / max(d, 1 mm)`, `d` the distance (metres) from the camera centre: near views, which
    /// resolve the point with more pixels, count more.
    InverseDistance,
    /// The product of both.
    ViewingAngleOverDistance,
}

/// Distances below this (metres) are clamped in [`ViewWeighting::InverseDistance`].
pub const MIN_WEIGHTING_DISTANCE: f64 = 1e-3;

/// `(N,)` weights of one view for `points` (`(N, 3)` world metres) seen by `camera`: the
/// [`ViewWeighting`] where `visible`, 0 elsewhere. `normals` (`(N, 3)`, any length, any sign)
/// are required by the viewing-angle weightings and ignored otherwise.
///
/// Errors: shapes that do not match `points`, non-finite points or normals, missing normals.
///
/// ```
/// use ggsd_geom::{view_weights, Camera, ViewWeighting};
/// let k = [500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0];
/// let eye = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
/// let cam = Camera::new(&k, &eye, [480, 640]).unwrap();
/// // A point 2 m ahead on a surface tilted by 60°, and one the camera does not see.
/// let points = [0.0, 0.0, 2.0, 0.0, 0.0, 3.0];
/// let normals = [0.0, 3f32.sqrt() / 2.0, -0.5, 0.0, 0.0, 1.0];
/// let w = view_weights(
///     &points, Some(&normals), &cam, &[true, false], ViewWeighting::ViewingAngleOverDistance,
/// )
/// .unwrap();
/// assert!((w[0] - 0.25).abs() < 1e-6 && w[1] == 0.0);
/// ```
pub fn view_weights(
    points: &[f64],
    normals: Option<&[f32]>,
    camera: &Camera,
    visible: &[bool],
    weighting: ViewWeighting,
) -> Result<Vec<f32>> {
    let n = rows_of("points", points.len(), 3)?;
    check_finite("points", points)?;
    if visible.len() != n {
        return Err(GeomError::shape(
            "visible",
            format!("({n},)"),
            format!("({},)", visible.len()),
        ));
    }
    let by_angle = weighting != ViewWeighting::InverseDistance;
    let normals = if by_angle {
        let normals = normals.ok_or_else(|| {
            GeomError::value("normals", "are required by the viewing-angle weighting")
        })?;
        if normals.len() != 3 * n {
            return Err(GeomError::shape(
                "normals",
                format!("({n}, 3) (as points)"),
                format!("{} values", normals.len()),
            ));
        }
        check_finite("normals", normals)?;
        Some(normals)
    } else {
        None
    };
    let by_distance = weighting != ViewWeighting::ViewingAngle;
    let centre = camera.center();
    let mut weights = vec![0.0_f32; n];
    parallel::install(|| {
        weights
            .par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(chunk, out)| {
                for (j, w) in out.iter_mut().enumerate() {
                    let i = chunk * CHUNK + j;
                    if !visible[i] {
                        continue;
                    }
                    let ray = [0, 1, 2].map(|a| points[3 * i + a] - centre[a]);
                    let distance = ray.iter().map(|r| r * r).sum::<f64>().sqrt();
                    let mut weight = 1.0;
                    if let Some(normals) = normals {
                        let normal = [0, 1, 2].map(|a| f64::from(normals[3 * i + a]));
                        let length = normal.iter().map(|v| v * v).sum::<f64>().sqrt();
                        if length > 0.0 && distance > 0.0 {
                            let dot: f64 = (0..3).map(|a| normal[a] * ray[a]).sum();
                            weight *= (dot / (length * distance)).abs().min(1.0);
                        }
                    }
                    if by_distance {
                        weight /= distance.max(MIN_WEIGHTING_DISTANCE);
                    }
                    *w = weight as f32;
                }
            });
    });
    Ok(weights)
}

/// A `(channels, height, width)` feature map.
#[derive(Debug, Clone, Copy)]
pub struct FeatureMap<'a> {
    /// `channels × height × width` values, in `layout` order.
    pub data: &'a [f32],
    /// C.
    pub channels: usize,
    /// h, rows.
    pub height: usize,
    /// w, columns.
    pub width: usize,
    /// How `data` is laid out in memory.
    pub layout: Layout,
}

/// The memory order of a [`FeatureMap`]'s values (the map is `(C, h, w)` either way).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// `(C, h, w)` row-major: channel planes (PyTorch's default, the teachers' output).
    ChannelsFirst,
    /// `(h, w, C)` row-major: each pixel's channels contiguous (a `(C, h, w)` tensor in
    /// `torch.channels_last` memory format). A view then reads only its sampled pixels' values.
    ChannelsLast,
}

/// Channels per gather task: one 64-byte cache line of `f32` per point (see the module docs).
pub const GROUP: usize = 16;

/// Length of one group block of the gather buffer for `m` samples: `m` lines of [`GROUP`]
/// values (the last group's lines partly unused) plus one line of padding, so that a sample's
/// lines in consecutive blocks fall in different cache sets.
fn block_len(m: usize) -> usize {
    (m + 1) * GROUP
}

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
    num_points: usize,
    channels: usize,
    /// `N × C` point-major sums of weighted features.
    sums: Vec<f32>,
    /// `(N,)` sums of view weights (1 per view without weighting).
    weights: Vec<f32>,
    /// `(N,)` number of views that saw each point.
    counts: Vec<u32>,
    views: usize,
    /// The current view's samples, reused.
    samples: Samples,
    /// The per-view group-major gather buffer of staged views, kept between views (fresh pages
    /// cost more than the gather itself); sized for `M = N`, of which only the largest view's
    /// part is touched.
    scratch: Vec<f32>,
    /// Whether channels-first views are staged (see [`FusionAccumulator::set_staged`]).
    staged: bool,
    /// Why no view can be added any more, nor a result taken, if so.
    closed: Option<Closed>,
}

/// Why a [`FusionAccumulator`] is no longer usable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Closed {
    /// [`FusionAccumulator::take_means`] handed the sums to a result.
    Taken,
    /// An unstaged view with a non-finite feature was partly added.
    PartlyAdded,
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
            scratch: Vec::new(),
            staged: true,
            closed: None,
        })
    }

    /// Whether channels-first views are staged (the default): all of a view's samples are
    /// gathered into a buffer before any sum changes, so that an error leaves the accumulator
    /// unchanged, including a non-finite feature at a sampled pixel.
    ///
    /// Unstaged, the samples are gathered and added in tiles that stay in the caches: about 10%
    /// faster on the benchmark's 512-channel views and without the `M × C` buffer (up to the
    /// size of the sums), but a non-finite feature is found only once part of the view has been
    /// added, and the accumulator then refuses any further use. For callers that discard the
    /// accumulator on an error anyway (`ggsd.fusion.fuse`). Channels-last views are unaffected
    /// (they are checked first at no extra cost) and results are bitwise the same either way.
    pub fn set_staged(&mut self, staged: bool) {
        self.staged = staged;
    }

    /// See [`Self::set_staged`].
    #[must_use]
    pub fn is_staged(&self) -> bool {
        self.staged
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
    /// Errors (including a non-finite feature at a sampled pixel; unsampled pixels are not
    /// read) leave the accumulator unchanged, except that a non-finite feature of an unstaged
    /// channels-first view closes it ([`Self::set_staged`]).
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
    /// accumulator unchanged (but see [`Self::set_staged`]).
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
    /// not woken again for each of them (on the development VM a wake-up after a pause costs
    /// 36–136 µs).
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
            Layout::ChannelsFirst if self.staged => self.add_channels_first(&samples, features),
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

    /// Gather and scatter of a channels-first view (the module docs' two passes).
    fn add_channels_first(&mut self, samples: &Samples, features: &FeatureMap<'_>) -> Result<()> {
        let needed = self.channels.div_ceil(GROUP) * block_len(samples.points.len());
        if self.scratch.len() < needed {
            // Reserved once for the most samples a view can have (M = N): a zeroed allocation is
            // only address space until touched, so memory use stays that of the largest view
            // so far, and no view ever pays for growing it (fresh pages are slow to touch).
            let n = self.num_points;
            let len = self.channels.div_ceil(GROUP) * block_len(n);
            self.scratch = memory::zeroed("num_points", "the staged gather buffer", len)?;
        }
        let mut gathered = std::mem::take(&mut self.scratch);
        let result = gather(samples, features, &mut gathered[..needed]);
        if result.is_ok() {
            self.scatter(samples, &gathered[..needed]);
        }
        self.scratch = gathered;
        result
    }

    /// Gathers and adds an unstaged channels-first view tile by tile (see the module docs);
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

    /// The mean feature (weighted sum / weight sum) of every point seen at least once (with
    /// positive total weight), and the mask of those points. Does not reset the accumulator.
    ///
    /// Errors: no view was added.
    pub fn finish(&self) -> Result<Fused> {
        let (features, mask) = self.means::<f32>()?;
        Ok(Fused { features, mask })
    }

    /// [`Self::finish`] with the features rounded to IEEE half precision (round to nearest, ties
    /// to even, as NumPy's `astype(np.float16)` of the `f32` means): `(M, C)` raw `f16` bits and
    /// the mask. Writes the halves directly, without an `M × C` `f32` intermediate.
    pub fn finish_half(&self) -> Result<(Vec<u16>, Vec<bool>)> {
        self.means::<u16>()
    }

    /// [`Self::finish`] (`half = false`) or [`Self::finish_half`] (`half = true`), written over
    /// the sums' own memory instead of a new buffer; the accumulator's sums are handed over, so
    /// no further view can be added nor result taken (counts stay readable).
    ///
    /// Returns the words and the mask. The words hold the `(M, C)` means in row-major order:
    /// `M·C` `f32`, or `M·C` halves packed two per word in memory order (the first of a pair at
    /// the lower address; a last unpaired half is followed by zero bits), so that the buffer
    /// reinterpreted as `u16` (e.g. a NumPy `.view(np.float16)`) reads them in order. Bitwise the
    /// values of `finish`/`finish_half`.
    ///
    /// Why: the result is most of the sums' size (the seen points, half or full precision), and
    /// a fresh buffer of that size costs more to fault in (the kernel zeroes every new page)
    /// than computing the means. The seen rows are converted in order, in blocks of ranks such
    /// that no row is overwritten before it is read (see `take_rows`).
    ///
    /// Errors: no view was added; the sums were already taken.
    pub fn take_means(&mut self, half: bool) -> Result<(Vec<f32>, Vec<bool>)> {
        let (mask, seen) = self.seen()?;
        let mut words = std::mem::take(&mut self.sums);
        self.scratch = Vec::new();
        self.closed = Some(Closed::Taken);
        let len = if half {
            let halves = take_rows::<u16>(&mut words, &seen, &self.weights, self.channels);
            if halves % 2 == 1 {
                // The pad after a last unpaired half: zero bits, not leftover sums.
                bytemuck::cast_slice_mut::<f32, u16>(&mut words)[halves] = 0;
            }
            halves.div_ceil(2)
        } else {
            take_rows::<f32>(&mut words, &seen, &self.weights, self.channels)
        };
        words.truncate(len);
        // Gives the tail back to the allocator (for large buffers an in-place `mremap`).
        words.shrink_to_fit();
        Ok((words, mask))
    }

    fn check_open(&self) -> Result<()> {
        match self.closed {
            None => Ok(()),
            Some(Closed::Taken) => Err(GeomError::value(
                "accumulator",
                "its sums were handed to a result (take_means); create a new accumulator",
            )),
            Some(Closed::PartlyAdded) => Err(GeomError::value(
                "accumulator",
                "an unstaged view with a non-finite feature was partly added to it; create a \
                 new accumulator",
            )),
        }
    }

    /// The `(M, C)` means of the seen points, as `T`, and the mask.
    fn means<T: Mean>(&self) -> Result<(Vec<T>, Vec<bool>)> {
        let (mask, seen) = self.seen()?;
        let c = self.channels;
        let mut features = memory::zeroed("num_points", "the (M, C) means", seen.len() * c)?;
        convert_rows(&mut features, &self.sums, 0, &seen, &self.weights, c);
        Ok((features, mask))
    }

    /// The mask of the points seen at least once (positive total weight) and their indices.
    ///
    /// Errors: no view was added; the sums were taken.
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

    /// Adds the group-major gathered samples (in pixel order) into the point-major sums (pass
    /// 2), visiting the samples in the same pixel order: the buffer is read as `C / 16`
    /// sequential streams, and each sample's sums row is one contiguous `4·C`-byte run.
    fn scatter(&mut self, samples: &Samples, gathered: &[f32]) {
        let c = self.channels;
        let m = samples.points.len();
        if m == 0 {
            return;
        }
        let block = block_len(m);
        let mut rows = rows_in_pixel_order(&mut self.sums, c, samples);
        parallel::install(|| {
            rows.par_chunks_mut(SCATTER_SAMPLES).for_each(|rows| {
                for (j, row) in rows.iter_mut() {
                    for (g, sums) in row.chunks_mut(GROUP).enumerate() {
                        let line = &gathered[g * block + *j * GROUP..][..sums.len()];
                        for (sum, value) in sums.iter_mut().zip(line) {
                            *sum += value;
                        }
                    }
                }
            });
        });
    }
}

/// Values per tile of an unstaged view (512 KiB of `f32`: the tile stays in the L2 cache between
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

/// An element type of the fused means: `f32`, or `u16` for the bits of IEEE halves.
trait Mean: Copy + Default + Send + Sync + bytemuck::Pod + bytemuck::Zeroable {
    /// `out[i] = sums[i] / total`, as `Self`: one row of [`FusionAccumulator::finish`]'s means.
    fn write_row(out: &mut [Self], sums: &[f32], total: f32);
}

impl Mean for f32 {
    fn write_row(out: &mut [f32], sums: &[f32], total: f32) {
        convert_row(out, sums, total, &|x| x);
    }
}

impl Mean for u16 {
    fn write_row(out: &mut [u16], sums: &[f32], total: f32) {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx") && std::arch::is_x86_feature_detected!("f16c")
        {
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
}

/// `out[i] = convert(sums[i] / total)` for [`Mean::write_row`].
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

/// [`Mean::write_row`] for halves with the F16C instruction (8 lanes per `vcvtps2ph`, rounding
/// to nearest even: bitwise [`f32_to_f16_bits`] of the same `f32` quotient, tested on a sweep
/// of bit patterns). The software conversion, even vectorised, cost more than reading the sums.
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

/// Seen rows per block of [`FusionAccumulator::take_means`] (1 MiB of halves or 2 MiB of `f32`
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

/// Pass 1: the group-major `M × C` samples, or the first channel with a non-finite sample.
fn gather(samples: &Samples, features: &FeatureMap<'_>, gathered: &mut [f32]) -> Result<()> {
    let m = samples.points.len();
    if m == 0 {
        return Ok(());
    }
    let bad_channel = parallel::install(|| {
        gathered
            .par_chunks_mut(block_len(m))
            .enumerate()
            .filter_map(|(g, out)| {
                let width = GROUP.min(features.channels - g * GROUP);
                let finite = gather_group(samples, 0, features, g, out, GROUP);
                // The first bad channel of the group, for the message.
                (!finite).then(|| {
                    let bad = (0..width)
                        .find(|&t| {
                            out[..m * GROUP]
                                .chunks_exact(GROUP)
                                .any(|row| !row[t].is_finite())
                        })
                        .unwrap_or(0);
                    g * GROUP + bad
                })
            })
            .min()
    });
    match bad_channel {
        None => Ok(()),
        Some(channel) => Err(non_finite_feature(channel)),
    }
}

/// Gathers channel group `g` (channels `16g..`, at most [`GROUP`]) of the samples from the
/// `first`-th on, in pixel order, into `out`: the `k`-th sample's values at `out[k·stride..]`,
/// for as many samples as `out` has lines of `stride` values (the last line may be shorter,
/// down to the group's width). A staged view's group block has lines of `stride = GROUP`, an
/// unstaged tile rows of `stride = C`. Whether all gathered values are finite.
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

    /// Unpacks `take_means(true)`'s words into halves, in memory order.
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
    fn unstaged_views_sum_bitwise_as_staged_ones_over_many_tiles() {
        // 3000 points (three tiles of 1024 samples at 37 channels: full groups and a partial
        // one), nearest and bilinear, with weights; views of most and of few points.
        let (n, c, h, w) = (3000, 37, 9, 12);
        let mut next = crate::test_rng::below(0x2545_f491_4f6c_dd1d);
        for sampling in [Sampling::Nearest, Sampling::Bilinear] {
            let mut staged = FusionAccumulator::new(n, c).unwrap();
            let mut unstaged = FusionAccumulator::new(n, c).unwrap();
            unstaged.set_staged(false);
            assert!(staged.is_staged() && !unstaged.is_staged());
            for view in 0..4 {
                let data: Vec<f32> = (0..c * h * w)
                    .map(|_| (next(2001) as f32 - 1000.0) / 9.0)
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
                let features = FeatureMap {
                    data: &data,
                    channels: c,
                    height: h,
                    width: w,
                    layout: Layout::ChannelsFirst,
                };
                let weights = (view == 3).then_some(&weights[..]);
                for acc in [&mut staged, &mut unstaged] {
                    acc.add_view(&pixels, [2 * h, 2 * w], &features, sampling, weights)
                        .unwrap();
                }
            }
            assert_eq!(staged.counts(), unstaged.counts());
            let (a, b) = (staged.finish().unwrap(), unstaged.finish().unwrap());
            assert_eq!(a.mask, b.mask);
            let bits = |f: &[f32]| f.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a.features), bits(&b.features));
        }
    }

    #[test]
    fn unstaged_non_finite_feature_closes_the_accumulator() {
        let mut acc = FusionAccumulator::new(2, 2).unwrap();
        acc.set_staged(false);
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
            acc.finish().unwrap_err(),
            acc.take_means(true).unwrap_err(),
        ] {
            assert!(err.to_string().contains("partly added"), "{err}");
        }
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
            let full = acc.finish().unwrap();
            let (half, half_mask) = acc.finish_half().unwrap();
            let mut copy = acc.clone();
            let (words, mask) = acc.take_means(false).unwrap();
            assert_eq!(mask, full.mask);
            assert_eq!(
                words.iter().map(|x| x.to_bits()).collect::<Vec<_>>(),
                full.features
                    .iter()
                    .map(|x| x.to_bits())
                    .collect::<Vec<_>>()
            );
            let (words, mask) = copy.take_means(true).unwrap();
            assert_eq!(mask, half_mask);
            assert_eq!(words.len(), half.len().div_ceil(2));
            assert_eq!(unpack_halves(&words, half.len()), half);
            if half.len() % 2 == 1 {
                assert_eq!(unpack_halves(&words, half.len() + 1)[half.len()], 0);
            }
            // Taken: counts stay, everything else is refused.
            assert_eq!(copy.counts().len(), n);
            assert!(copy.take_means(true).is_err());
            assert!(copy.finish().is_err());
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
        assert!(FusionAccumulator::new(3, 2)
            .unwrap()
            .take_means(false)
            .is_err());
    }

    #[test]
    fn non_finite_sampled_feature_is_rejected_without_side_effects() {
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
        assert_eq!(acc.num_views(), 1);
        assert_eq!(acc.finish().unwrap().features, vec![0.0, 0.0]);
    }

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
        // `Mean::write_row` for halves (F16C where the CPU has it) against `f32_to_f16_bits` of
        // the same quotient: every 251st bit pattern as sums, divided by a few totals, and rows
        // whose length is not a multiple of the 8 lanes.
        let patterns: Vec<f32> = (0..=u32::MAX).step_by(251).map(f32::from_bits).collect();
        for total in [1.0_f32, 3.0, 0.37] {
            for row in patterns.chunks(4093) {
                let mut out = vec![0_u16; row.len()];
                <u16 as Mean>::write_row(&mut out, row, total);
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
