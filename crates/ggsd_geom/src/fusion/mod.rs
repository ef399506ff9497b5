//! Streaming multi-view feature fusion: the mean of a 2D teacher's per-pixel features over the
//! views that see each point (OpenScene's fused features, GGSD paper §3.1).
//!
//! Entry point: [`FusionAccumulator`] — [`FusionAccumulator::add_view`] (pixels from
//! [`crate::project_points`]) or [`FusionAccumulator::add_view_from_camera`] /
//! [`FusionAccumulator::add_view_from_blocks`] (projection and sampling in one pass, without the
//! `(N, 2)` pixels; the same result) once per view (any number of views, memory
//! `O(points × channels)`), then [`FusionAccumulator::means`] / [`FusionAccumulator::means_f16`]
//! (or their `take_` versions, written over the sums). Optional extra: [`view_weights`] gives a
//! view's built-in [`ViewWeighting`] (viewing angle, distance) for `add_view`'s weights; without
//! weights the fusion is the paper's plain mean.
//!
//! Maps are `(C, h, w)` `f32`, in either memory [`Layout`]: channel planes (PyTorch's CHW, the
//! teachers' output) or channels-last (`torch.channels_last`). Pixels at the projection image's
//! resolution `(H, W)` are mapped to the feature map by pixel centres: continuous feature
//! coordinate `x_f = (x + 0.5)·w/W − 0.5` (`align_corners=False`, as
//! `torch.nn.functional.interpolate`), then the nearest feature pixel or a bilinear blend of the
//! four around it (clamped at the edges).
//!
//! Modules: `accumulator` (the running sums and how a view is added), `means` (the results),
//! `weighting` (the built-in view weightings); the half conversion and its SIMD are in
//! [`crate::simd`]. Measurements behind the design choices: `docs/benchmarks.md`.

mod accumulator;
mod means;
mod weighting;

pub use accumulator::{FusionAccumulator, GROUP};
pub use means::{Fused, FusedHalf};
pub use weighting::{view_weights, ViewWeighting, MIN_WEIGHTING_DISTANCE};

/// How a feature map is sampled at a projected pixel.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Sampling {
    /// The feature pixel whose centre is nearest (OpenScene).
    Nearest,
    /// Bilinear interpolation between the four nearest feature pixel centres.
    Bilinear,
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
