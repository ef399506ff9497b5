//! Wrappers of [`crate::normals`], [`crate::vccs`], [`crate::ransac`] and [`crate::cluster`].

use numpy::{PyArray1, PyArray2, PyReadonlyArray2};
use pyo3::prelude::*;

use super::arrays::{detached, matrix, slice, vector};
use crate::VccsParams;

type Array2<'py, T> = Bound<'py, PyArray2<T>>;
type Array1<'py, T> = Bound<'py, PyArray1<T>>;

/// Unit normals `(N, 3)` float32.
#[pyfunction]
#[pyo3(signature = (points, *, radius, max_neighbors))]
pub fn estimate_normals<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    radius: f32,
    max_neighbors: usize,
) -> PyResult<Array2<'py, f32>> {
    let p = slice("points", &points, Some(3))?;
    let normals = detached(py, || crate::estimate_normals(p, radius, max_neighbors))?;
    matrix(py, normals, 3)
}

/// `(superpoint_ids (N,) int64, num_voxels, num_seeds, num_attached, iterations)`.
#[pyfunction]
#[pyo3(signature = (
    points, colors, normals=None, *, voxel_size, seed_spacing, search_radius, w_color, w_spatial,
    w_normal, normal_radius=None, adjacency_radius=None
))]
#[allow(clippy::too_many_arguments)]
pub fn supervoxels<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    colors: PyReadonlyArray2<'py, f32>,
    normals: Option<PyReadonlyArray2<'py, f32>>,
    voxel_size: f32,
    seed_spacing: f32,
    search_radius: f32,
    w_color: f32,
    w_spatial: f32,
    w_normal: f32,
    normal_radius: Option<f32>,
    adjacency_radius: Option<f32>,
) -> PyResult<(Array1<'py, i64>, usize, usize, usize, usize)> {
    let p = slice("points", &points, Some(3))?;
    let c = slice("colors", &colors, Some(3))?;
    let nr = normals
        .as_ref()
        .map(|n| slice("normals", n, Some(3)))
        .transpose()?;
    let params = VccsParams {
        voxel_size,
        seed_spacing,
        search_radius,
        w_color,
        w_spatial,
        w_normal,
        normal_radius,
        adjacency_radius,
    };
    let s = detached(py, || crate::supervoxels(p, c, nr, &params))?;
    Ok((
        vector(py, s.superpoint_ids),
        s.num_voxels,
        s.num_seeds,
        s.num_attached,
        s.iterations,
    ))
}

/// `(plane (4,) float32, inliers (N,) bool)`.
#[pyfunction]
#[pyo3(signature = (points, *, threshold, iterations, probability, seed))]
pub fn ransac_plane<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    threshold: f32,
    iterations: usize,
    probability: f64,
    seed: u64,
) -> PyResult<(Array1<'py, f32>, Array1<'py, bool>)> {
    let p = slice("points", &points, Some(3))?;
    let fit = detached(py, || {
        crate::ransac_plane(p, threshold, iterations, probability, seed)
    })?;
    Ok((vector(py, fit.plane.to_vec()), vector(py, fit.inliers)))
}

/// Cluster id per point `(N,)` int64 (`-1` for clusters under `min_size`).
#[pyfunction]
#[pyo3(signature = (points, *, radius, min_size))]
pub fn euclidean_clusters<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    radius: f32,
    min_size: usize,
) -> PyResult<Array1<'py, i64>> {
    let p = slice("points", &points, Some(3))?;
    let ids = detached(py, || crate::euclidean_clusters(p, radius, min_size))?;
    Ok(vector(py, ids))
}

/// `(superpoint_ids (N,) int64, plane (4,) float32, inliers (N,) bool)`.
#[pyfunction]
#[pyo3(signature = (points, *, plane_threshold, cluster_radius, iterations, probability, seed))]
pub fn outdoor_superpoints<'py>(
    py: Python<'py>,
    points: PyReadonlyArray2<'py, f32>,
    plane_threshold: f32,
    cluster_radius: f32,
    iterations: usize,
    probability: f64,
    seed: u64,
) -> PyResult<(Array1<'py, i64>, Array1<'py, f32>, Array1<'py, bool>)> {
    let p = slice("points", &points, Some(3))?;
    let out = detached(py, || {
        crate::outdoor_superpoints(
            p,
            plane_threshold,
            cluster_radius,
            iterations,
            probability,
            seed,
        )
    })?;
    Ok((
        vector(py, out.superpoint_ids),
        vector(py, out.plane.plane.to_vec()),
        vector(py, out.plane.inliers),
    ))
}
