//! The Python extension module `ggsd._geom`: the only code that knows about Python.
//!
//! Each wrapper borrows C-contiguous NumPy arrays of the exact dtype (coercion happens once, in
//! `python/ggsd/geom.py`), releases the GIL around the core call, maps [`crate::GeomError`] to
//! Python exceptions and moves results into NumPy without copying.

// #[pyfunction]s receive their arguments by value (PyO3 extracts owned handles), and the error
// mapping is used as `map_err(to_py)`.
#![allow(clippy::needless_pass_by_value)]

mod arrays;
mod camera;
mod errors;
mod superpoints;
mod voxel;

use pyo3::prelude::*;

#[pymodule]
#[pyo3(name = "_geom")]
fn geom_module(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("GeomError", py.get_type::<errors::GeomError>())?;
    m.add("ShapeError", py.get_type::<errors::ShapeError>())?;
    m.add("COORD_MIN", crate::voxel::COORD_MIN)?;
    m.add("COORD_MAX", crate::voxel::COORD_MAX)?;
    m.add("BATCH_MAX", crate::voxel::BATCH_MAX)?;
    m.add_function(wrap_pyfunction!(camera::project_points, m)?)?;
    m.add_function(wrap_pyfunction!(camera::project_visible_points, m)?)?;
    m.add_function(wrap_pyfunction!(camera::view_weights, m)?)?;
    m.add_class::<camera::FusionAccumulator>()?;
    m.add_class::<camera::MeshRaycaster>()?;
    m.add_class::<camera::PointBlocks>()?;
    m.add_function(wrap_pyfunction!(voxel::voxelize, m)?)?;
    m.add_function(wrap_pyfunction!(voxel::downsample, m)?)?;
    m.add_function(wrap_pyfunction!(voxel::kernel_map, m)?)?;
    m.add_function(wrap_pyfunction!(num_threads, m)?)?;
    m.add_function(wrap_pyfunction!(superpoints::estimate_normals, m)?)?;
    m.add_function(wrap_pyfunction!(superpoints::supervoxels, m)?)?;
    m.add_function(wrap_pyfunction!(superpoints::ransac_plane, m)?)?;
    m.add_function(wrap_pyfunction!(superpoints::euclidean_clusters, m)?)?;
    m.add_function(wrap_pyfunction!(superpoints::outdoor_superpoints, m)?)?;
    Ok(())
}

/// Threads the geometry core uses (`GGSD_NUM_THREADS`, or rayon's default of one per core).
#[pyfunction]
fn num_threads() -> usize {
    match crate::parallel::requested_threads() {
        0 => rayon::current_num_threads(),
        n => n,
    }
}
