//! Wrappers of [`crate::voxel`] and [`crate::kernel_map`].

use numpy::{PyArray1, PyArray2, PyReadonlyArray1, PyReadonlyArray2};
use pyo3::prelude::*;

use super::arrays::{detached, matrix, slice, vector};
use crate::KernelMap;

type Array2<'py, T> = Bound<'py, PyArray2<T>>;
type Array1<'py, T> = Bound<'py, PyArray1<T>>;

/// `(N, 3)` float32 or float64 points, taken as they are (no conversion).
#[derive(FromPyObject)]
pub enum Points<'py> {
    F32(PyReadonlyArray2<'py, f32>),
    F64(PyReadonlyArray2<'py, f64>),
}

/// `(batch_coords (M, 4) int32, inverse (N,) int64, counts (M,) int64)`.
#[pyfunction]
#[pyo3(signature = (points, voxel_size, *, batch=None))]
pub fn voxelize<'py>(
    py: Python<'py>,
    points: Points<'py>,
    voxel_size: f64,
    batch: Option<PyReadonlyArray1<'py, i64>>,
) -> PyResult<(Array2<'py, i32>, Array1<'py, i64>, Array1<'py, i64>)> {
    let b = batch
        .as_ref()
        .map(|b| slice("batch", b, None))
        .transpose()?;
    let v = match &points {
        Points::F32(a) => {
            let p = slice("points", a, Some(3))?;
            detached(py, || crate::voxelize(p, voxel_size, b))?
        }
        Points::F64(a) => {
            let p = slice("points", a, Some(3))?;
            detached(py, || crate::voxelize(p, voxel_size, b))?
        }
    };
    Ok((
        matrix(py, v.batch_coords, 4)?,
        vector(py, v.inverse),
        vector(py, v.counts),
    ))
}

/// Unique coarse coordinates `(M', 4)` int32 of a stride-`stride` convolution.
#[pyfunction]
#[pyo3(signature = (coords, *, tensor_stride, stride))]
pub fn downsample<'py>(
    py: Python<'py>,
    coords: PyReadonlyArray2<'py, i32>,
    tensor_stride: i32,
    stride: i32,
) -> PyResult<Array2<'py, i32>> {
    let c = slice("coords", &coords, Some(4))?;
    let out = detached(py, || crate::downsample(c, tensor_stride, stride))?;
    matrix(py, out, 4)
}

type MapArrays<'py> = (
    Array2<'py, i32>,
    Array1<'py, i64>,
    Array1<'py, i64>,
    Array1<'py, i64>,
);

fn map_arrays(py: Python<'_>, map: KernelMap) -> PyResult<MapArrays<'_>> {
    Ok((
        matrix(py, map.offsets, 3)?,
        vector(py, map.in_rows),
        vector(py, map.out_rows),
        vector(py, map.starts),
    ))
}

/// `(offsets (K, 3) int32, in_rows (P,) int64, out_rows (P,) int64, starts (K+1,) int64)`.
#[pyfunction]
#[pyo3(signature = (in_coords, out_coords, *, kernel_size, tensor_stride, dilation, transposed))]
pub fn kernel_map<'py>(
    py: Python<'py>,
    in_coords: PyReadonlyArray2<'py, i32>,
    out_coords: PyReadonlyArray2<'py, i32>,
    kernel_size: u32,
    tensor_stride: i32,
    dilation: i32,
    transposed: bool,
) -> PyResult<MapArrays<'py>> {
    let i = slice("in_coords", &in_coords, Some(4))?;
    let o = slice("out_coords", &out_coords, Some(4))?;
    let map = detached(py, || {
        if transposed {
            crate::transposed_kernel_map(i, o, kernel_size, tensor_stride, dilation)
        } else {
            crate::kernel_map(i, o, kernel_size, tensor_stride, dilation)
        }
    })?;
    map_arrays(py, map)
}
