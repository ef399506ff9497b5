//! Wrappers of [`crate::camera`], [`crate::fusion`] and [`crate::mesh`] (depth rendering and
//! ray casting).
//!
//! The stateful objects are `#[pyclass]`es: `FusionAccumulator` (running sums over a stream of
//! views), `PointBlocks` (a cloud regrouped for frustum culling, projected into many views) and
//! `MeshRaycaster` (a mesh with its BVH, rendered from many cameras). None is meant to be
//! pickled; the Python facade returns frozen dataclasses of their results.

use numpy::PyUntypedArrayMethods;
use numpy::{PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2, PyReadonlyArray3};
use pyo3::prelude::*;

use super::arrays::{detached, matrix, slice, vector};
use crate::{
    Camera, Depth, DepthTest, FeatureMap, FusionAccumulator as CoreAccumulator, Layout, Sampling,
    ViewWeighting,
};

type Array2<'py, T> = Bound<'py, PyArray2<T>>;
type Array1<'py, T> = Bound<'py, PyArray1<T>>;

/// The points of a view: an `(N, 3)` float64 array, or the same points as `PointBlocks`.
#[derive(FromPyObject)]
pub enum PointsArg<'py> {
    /// Blocks for frustum culling.
    Blocks(Bound<'py, PointBlocks>),
    /// `(N, 3)` float64 world metres.
    Array(PyReadonlyArray2<'py, f64>),
}

/// A depth image of either accepted dtype.
#[derive(FromPyObject)]
pub enum DepthArg<'py> {
    /// uint16 raw depth, divided by `depth_scale`.
    Raw(PyReadonlyArray2<'py, u16>),
    /// float32 metres.
    Metres(PyReadonlyArray2<'py, f32>),
}

fn camera(
    intrinsics: &PyReadonlyArray2<'_, f64>,
    world_to_camera: &PyReadonlyArray2<'_, f64>,
    image_size: (usize, usize),
) -> PyResult<Camera> {
    let k = slice("intrinsics", intrinsics, Some(3))?;
    let m = slice("world_to_camera", world_to_camera, Some(4))?;
    Camera::new(k, m, [image_size.0, image_size.1]).map_err(super::errors::to_py)
}

/// The occlusion test with `depth` (which must be `image_size`) and the `(relative, absolute)`
/// `tolerances`, or none without depth.
fn depth_test<'a>(
    depth: Option<&'a DepthArg<'_>>,
    image_size: (usize, usize),
    depth_scale: f64,
    tolerances: (f64, f64),
) -> PyResult<Option<DepthTest<'a>>> {
    let (relative_tolerance, absolute_tolerance) = tolerances;
    let Some(arg) = depth else {
        return Ok(None);
    };
    let shape = match arg {
        DepthArg::Raw(a) => a.shape().to_vec(),
        DepthArg::Metres(a) => a.shape().to_vec(),
    };
    if shape != [image_size.0, image_size.1] {
        return Err(super::errors::ShapeError::new_err(format!(
            "depth must have shape image_size = {image_size:?}, got {shape:?}"
        )));
    }
    let depth = match arg {
        DepthArg::Raw(a) => Depth::Raw {
            values: slice("depth", a, None)?,
            scale: depth_scale,
        },
        DepthArg::Metres(a) => Depth::Metres(slice("depth", a, None)?),
    };
    Ok(Some(DepthTest {
        depth,
        relative_tolerance,
        absolute_tolerance,
    }))
}

/// A float32 feature map: `features` is `(C, h, w)`, or `(h, w, C)` when `channels_last`.
fn feature_map<'a>(
    features: &'a PyReadonlyArray3<'_, f32>,
    channels_last: bool,
) -> PyResult<FeatureMap<'a>> {
    let shape = features.shape().to_vec();
    let data = slice("features", features, None)?;
    Ok(if channels_last {
        FeatureMap {
            data,
            channels: shape[2],
            height: shape[0],
            width: shape[1],
            layout: Layout::ChannelsLast,
        }
    } else {
        FeatureMap {
            data,
            channels: shape[0],
            height: shape[1],
            width: shape[2],
            layout: Layout::ChannelsFirst,
        }
    })
}

fn sampling(bilinear: bool) -> Sampling {
    if bilinear {
        Sampling::Bilinear
    } else {
        Sampling::Nearest
    }
}

/// `(pixels (N, 2) int64 (row, col) or -1, visible (N,) bool, depth (N,) float32 camera z)`.
#[pyfunction]
#[pyo3(signature = (
    points, intrinsics, world_to_camera, image_size, *, depth=None, depth_scale=1000.0,
    relative_depth_tolerance=0.25, absolute_depth_tolerance=0.0, border=0
))]
#[allow(clippy::too_many_arguments)]
pub fn project_points<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    intrinsics: PyReadonlyArray2<'py, f64>,
    world_to_camera: PyReadonlyArray2<'py, f64>,
    image_size: (usize, usize),
    depth: Option<DepthArg<'py>>,
    depth_scale: f64,
    relative_depth_tolerance: f64,
    absolute_depth_tolerance: f64,
    border: usize,
) -> PyResult<(Array2<'py, i64>, Array1<'py, bool>, Array1<'py, f32>)> {
    let p = slice("points", &points, Some(3))?;
    let cam = camera(&intrinsics, &world_to_camera, image_size)?;
    let tolerances = (relative_depth_tolerance, absolute_depth_tolerance);
    let test = depth_test(depth.as_ref(), image_size, depth_scale, tolerances)?;
    let out = detached(py, || crate::project_points(p, &cam, test.as_ref(), border))?;
    Ok((
        matrix(py, out.pixels, 2)?,
        vector(py, out.visible),
        vector(py, out.depth),
    ))
}

/// `(indices (V,) int64 ascending, pixels (V, 2) int32 (row, col))` of the visible points only.
#[pyfunction]
#[pyo3(signature = (
    points, intrinsics, world_to_camera, image_size, *, depth=None, depth_scale=1000.0,
    relative_depth_tolerance=0.25, absolute_depth_tolerance=0.0, border=0
))]
#[allow(clippy::too_many_arguments)]
pub fn project_visible_points<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    intrinsics: PyReadonlyArray2<'py, f64>,
    world_to_camera: PyReadonlyArray2<'py, f64>,
    image_size: (usize, usize),
    depth: Option<DepthArg<'py>>,
    depth_scale: f64,
    relative_depth_tolerance: f64,
    absolute_depth_tolerance: f64,
    border: usize,
) -> PyResult<(Array1<'py, i64>, Array2<'py, i32>)> {
    let p = slice("points", &points, Some(3))?;
    let cam = camera(&intrinsics, &world_to_camera, image_size)?;
    let tolerances = (relative_depth_tolerance, absolute_depth_tolerance);
    let test = depth_test(depth.as_ref(), image_size, depth_scale, tolerances)?;
    let out = detached(py, || {
        crate::project_visible_points(p, &cam, test.as_ref(), border)
    })?;
    Ok((vector(py, out.indices), matrix(py, out.pixels, 2)?))
}

/// `(N,)` float32 weights of one view (`ggsd.fusion.view_weights`): `weighting` is
/// `"viewing_angle"`, `"inverse_distance"` or `"viewing_angle_over_distance"`.
#[pyfunction]
#[pyo3(signature = (points, intrinsics, world_to_camera, image_size, visible, *, weighting, normals=None))]
#[allow(clippy::too_many_arguments)]
pub fn view_weights<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f64>,
    intrinsics: PyReadonlyArray2<'py, f64>,
    world_to_camera: PyReadonlyArray2<'py, f64>,
    image_size: (usize, usize),
    visible: PyReadonlyArray1<'py, bool>,
    weighting: &str,
    normals: Option<PyReadonlyArray2<'py, f32>>,
) -> PyResult<Array1<'py, f32>> {
    let weighting = match weighting {
        "viewing_angle" => ViewWeighting::ViewingAngle,
        "inverse_distance" => ViewWeighting::InverseDistance,
        "viewing_angle_over_distance" => ViewWeighting::ViewingAngleOverDistance,
        other => {
            return Err(super::errors::GeomError::new_err(format!(
                "weighting must be 'viewing_angle', 'inverse_distance' or \
                 'viewing_angle_over_distance', got {other:?}"
            )))
        }
    };
    let p = slice("points", &points, Some(3))?;
    let cam = camera(&intrinsics, &world_to_camera, image_size)?;
    let seen = slice("visible", &visible, None)?;
    let n = normals
        .as_ref()
        .map(|a| slice("normals", a, Some(3)))
        .transpose()?;
    let weights = detached(py, || crate::view_weights(p, n, &cam, seen, weighting))?;
    Ok(vector(py, weights))
}

/// Running per-point sums of teacher features over a stream of views (see
/// `ggsd.fusion.fuse`).
#[pyclass(module = "ggsd._geom")]
pub struct FusionAccumulator {
    inner: CoreAccumulator,
}

#[pymethods]
impl FusionAccumulator {
    #[new]
    fn new(py: Python<'_>, num_points: usize, channels: usize) -> PyResult<Self> {
        let inner = detached(py, || CoreAccumulator::new(num_points, channels))?;
        Ok(Self { inner })
    }

    /// Number of points N.
    #[getter]
    fn num_points(&self) -> usize {
        self.inner.num_points()
    }

    /// Number of channels C.
    #[getter]
    fn channels(&self) -> usize {
        self.inner.channels()
    }

    /// Views added so far.
    #[getter]
    fn num_views(&self) -> usize {
        self.inner.num_views()
    }

    /// Adds one view: `pixels` (N, 2) int64 at `image_size`, `features` (C, h, w) float32
    /// ((h, w, C) with `channels_last`).
    #[pyo3(signature = (
        pixels, image_size, features, *, bilinear=false, weights=None, channels_last=false
    ))]
    #[allow(clippy::too_many_arguments)]
    fn add_view(
        &mut self,
        py: Python<'_>,
        pixels: PyReadonlyArray2<'_, i64>,
        image_size: (usize, usize),
        features: PyReadonlyArray3<'_, f32>,
        bilinear: bool,
        weights: Option<PyReadonlyArray1<'_, f32>>,
        channels_last: bool,
    ) -> PyResult<()> {
        let pix = slice("pixels", &pixels, Some(2))?;
        let map = feature_map(&features, channels_last)?;
        let w = weights
            .as_ref()
            .map(|w| slice("weights", w, None))
            .transpose()?;
        let sampling = sampling(bilinear);
        let inner = &mut self.inner;
        detached(py, || {
            inner.add_view(pix, [image_size.0, image_size.1], &map, sampling, w)
        })
    }

    /// Adds the view of `points` (N, 3) float64 seen by a camera, with `project_points`'s
    /// occlusion test and border, without weights: `features` (C, h, w) float32 ((h, w, C)
    /// with `channels_last`).
    #[pyo3(signature = (
        points, intrinsics, world_to_camera, image_size, features, *, depth=None,
        depth_scale=1000.0, relative_depth_tolerance=0.25, absolute_depth_tolerance=0.0,
        border=0, bilinear=false, channels_last=false
    ))]
    #[allow(clippy::too_many_arguments)]
    fn add_view_from_camera(
        &mut self,
        py: Python<'_>,
        points: PointsArg<'_>,
        intrinsics: PyReadonlyArray2<'_, f64>,
        world_to_camera: PyReadonlyArray2<'_, f64>,
        image_size: (usize, usize),
        features: PyReadonlyArray3<'_, f32>,
        depth: Option<DepthArg<'_>>,
        depth_scale: f64,
        relative_depth_tolerance: f64,
        absolute_depth_tolerance: f64,
        border: usize,
        bilinear: bool,
        channels_last: bool,
    ) -> PyResult<()> {
        let cam = camera(&intrinsics, &world_to_camera, image_size)?;
        let tolerances = (relative_depth_tolerance, absolute_depth_tolerance);
        let test = depth_test(depth.as_ref(), image_size, depth_scale, tolerances)?;
        let map = feature_map(&features, channels_last)?;
        let sampling = sampling(bilinear);
        let inner = &mut self.inner;
        match &points {
            PointsArg::Blocks(blocks) => {
                // Frozen: a shared reference, no borrow flag, valid while `points` lives.
                let blocks = &blocks.get().inner;
                detached(py, || {
                    inner.add_view_from_blocks(blocks, &cam, test.as_ref(), border, &map, sampling)
                })
            }
            PointsArg::Array(array) => {
                let p = slice("points", array, Some(3))?;
                detached(py, || {
                    inner.add_view_from_camera(p, &cam, test.as_ref(), border, &map, sampling)
                })
            }
        }
    }

    /// `(features (M, C) float32 mean of the seen points, feature_mask (N,) bool)`.
    fn means<'py>(&self, py: Python<'py>) -> PyResult<(Array2<'py, f32>, Array1<'py, bool>)> {
        let inner = &self.inner;
        let fused = detached(py, || inner.means())?;
        Ok((
            matrix(py, fused.features, inner.channels())?,
            vector(py, fused.feature_mask),
        ))
    }

    /// `(words (K,) float32, feature_mask (N,) bool)`: `means` rounded to half, `M·C` halves packed two
    /// per word in memory order, so that `words.view(np.float16)[:M·C]` reads them.
    fn means_f16<'py>(&self, py: Python<'py>) -> PyResult<(Array1<'py, f32>, Array1<'py, bool>)> {
        let inner = &self.inner;
        let fused = detached(py, || inner.means_f16())?;
        Ok((vector(py, fused.words), vector(py, fused.feature_mask)))
    }

    /// `means` written over the sums' memory, which the result takes over: afterwards only
    /// `counts` works.
    fn take_means<'py>(
        &mut self,
        py: Python<'py>,
    ) -> PyResult<(Array2<'py, f32>, Array1<'py, bool>)> {
        let inner = &mut self.inner;
        let fused = detached(py, || inner.take_means())?;
        let channels = self.inner.channels();
        Ok((
            matrix(py, fused.features, channels)?,
            vector(py, fused.feature_mask),
        ))
    }

    /// `means_f16` written over the sums' memory, as `take_means`.
    fn take_means_f16<'py>(
        &mut self,
        py: Python<'py>,
    ) -> PyResult<(Array1<'py, f32>, Array1<'py, bool>)> {
        let inner = &mut self.inner;
        let fused = detached(py, || inner.take_means_f16())?;
        Ok((vector(py, fused.words), vector(py, fused.feature_mask)))
    }

    /// (N,) int64 number of views that saw each point.
    fn counts<'py>(&self, py: Python<'py>) -> PyResult<Array1<'py, i64>> {
        let inner = &self.inner;
        let counts = detached(py, || {
            let mut out =
                crate::memory::try_with_capacity("num_points", "the counts", inner.num_points())?;
            out.extend(inner.counts().iter().map(|&c| i64::from(c)));
            Ok(out)
        })?;
        Ok(vector(py, counts))
    }
}

/// A point cloud in spatial blocks for frustum culling (see `ggsd.geom.PointBlocks`).
#[pyclass(module = "ggsd._geom", frozen)]
pub struct PointBlocks {
    inner: crate::PointBlocks,
}

#[pymethods]
impl PointBlocks {
    #[new]
    fn new(py: Python<'_>, points: PyReadonlyArray2<'_, f64>) -> PyResult<Self> {
        let p = slice("points", &points, Some(3))?;
        let inner = detached(py, || crate::PointBlocks::new(p))?;
        Ok(Self { inner })
    }

    /// Number of points N.
    #[getter]
    fn num_points(&self) -> usize {
        self.inner.num_points()
    }

    /// Number of blocks.
    #[getter]
    fn num_blocks(&self) -> usize {
        self.inner.num_blocks()
    }
}

/// A triangle mesh with its ray-casting BVH (see `ggsd.geom.MeshRaycaster`).
#[pyclass(module = "ggsd._geom", frozen)]
pub struct MeshRaycaster {
    inner: crate::MeshRaycaster,
}

#[pymethods]
impl MeshRaycaster {
    #[new]
    fn new(
        py: Python<'_>,
        vertices: PyReadonlyArray2<'_, f32>,
        faces: PyReadonlyArray2<'_, i64>,
    ) -> PyResult<Self> {
        let v = slice("vertices", &vertices, Some(3))?;
        let f = slice("faces", &faces, Some(3))?;
        let inner = detached(py, || crate::MeshRaycaster::new(v, f))?;
        Ok(Self { inner })
    }

    /// Number of triangles F.
    #[getter]
    fn num_triangles(&self) -> usize {
        self.inner.num_triangles()
    }

    /// `(depth (H, W) float32 metres or 0, triangle_ids (H, W) int64 or -1)`.
    fn render_depth<'py>(
        &self,
        py: Python<'py>,
        intrinsics: PyReadonlyArray2<'py, f64>,
        world_to_camera: PyReadonlyArray2<'py, f64>,
        image_size: (usize, usize),
    ) -> PyResult<(Array2<'py, f32>, Array2<'py, i64>)> {
        let cam = camera(&intrinsics, &world_to_camera, image_size)?;
        let inner = &self.inner;
        let out = detached(py, || inner.render_depth(&cam))?;
        Ok((
            matrix(py, out.depth, image_size.1)?,
            matrix(py, out.triangle_ids, image_size.1)?,
        ))
    }

    /// `(distances (N,) float32 or inf, triangle_ids (N,) int64 or -1)` of `N` rays.
    #[pyo3(signature = (origins, directions, *, max_distance=f32::INFINITY))]
    fn cast_rays<'py>(
        &self,
        py: Python<'py>,
        origins: PyReadonlyArray2<'py, f32>,
        directions: PyReadonlyArray2<'py, f32>,
        max_distance: f32,
    ) -> PyResult<(Array1<'py, f32>, Array1<'py, i64>)> {
        let o = slice("origins", &origins, Some(3))?;
        let d = slice("directions", &directions, Some(3))?;
        let inner = &self.inner;
        let hits = detached(py, || inner.cast_rays(o, d, max_distance))?;
        Ok((vector(py, hits.distances), vector(py, hits.triangle_ids)))
    }
}
