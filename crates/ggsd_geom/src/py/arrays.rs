//! Array plumbing shared by the wrappers: layout checks, GIL release, result conversion.

use std::panic::{catch_unwind, AssertUnwindSafe};

use numpy::ndarray::{Array2, Dimension};
use numpy::{Element, IntoPyArray, PyArray1, PyArray2, PyReadonlyArray, PyUntypedArrayMethods};
use pyo3::prelude::*;

use super::errors::{internal, to_py, ShapeError};

/// Borrows a C-contiguous array as a slice, checking its trailing dimension when `cols` is given.
pub fn slice<'a, T: Element, D: Dimension>(
    name: &str,
    array: &'a PyReadonlyArray<'_, T, D>,
    cols: Option<usize>,
) -> PyResult<&'a [T]> {
    let shape = array.shape();
    if let Some(c) = cols {
        if shape.len() != 2 || shape[1] != c {
            return Err(ShapeError::new_err(format!(
                "{name} must have shape (N, {c}), got {shape:?}"
            )));
        }
    }
    array
        .as_slice()
        .map_err(|_| ShapeError::new_err(format!("{name} must be C-contiguous (shape {shape:?})")))
}

/// Runs `work` with the GIL released, mapping core errors and catching panics.
pub fn detached<T: Send>(
    py: Python<'_>,
    work: impl FnOnce() -> crate::Result<T> + Send,
) -> PyResult<T> {
    py.detach(|| catch_unwind(AssertUnwindSafe(work)))
        .map_err(|panic| {
            let message = panic
                .downcast_ref::<&str>()
                .map(ToString::to_string)
                .or_else(|| panic.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".to_owned());
            internal(&message)
        })?
        .map_err(to_py)
}

/// Moves a row-major buffer into a `(len / cols, cols)` NumPy array without copying.
pub fn matrix<T: Element>(
    py: Python<'_>,
    data: Vec<T>,
    cols: usize,
) -> PyResult<Bound<'_, PyArray2<T>>> {
    let rows = data.len() / cols;
    Array2::from_shape_vec((rows, cols), data)
        .map(|a| a.into_pyarray(py))
        .map_err(|e| internal(&e.to_string()))
}

/// Moves a vector into a 1-D NumPy array without copying.
pub fn vector<T: Element>(py: Python<'_>, data: Vec<T>) -> Bound<'_, PyArray1<T>> {
    data.into_pyarray(py)
}
