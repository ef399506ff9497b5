//! Python exception types and the mapping from [`crate::GeomError`].

use pyo3::exceptions::{PyMemoryError, PyRuntimeError};
use pyo3::import_exception;
use pyo3::PyErr;

use crate::GeomError as CoreError;

// The exception classes are defined in Python (`ggsd/errors.py`, which imports nothing compiled,
// so every layer can name them); the extension raises those very classes.
import_exception!(ggsd.errors, GeomError);
import_exception!(ggsd.errors, ShapeError);

/// Maps a core error to its Python exception.
pub fn to_py(err: CoreError) -> PyErr {
    match err {
        CoreError::Shape { .. } => ShapeError::new_err(err.to_string()),
        CoreError::Value { .. } => GeomError::new_err(err.to_string()),
        CoreError::Memory { .. } => PyMemoryError::new_err(err.to_string()),
    }
}

/// A panic caught at the boundary: a bug in ggsd, reported as an ordinary `RuntimeError` (PyO3's
/// `PanicException` derives from `BaseException` and would escape `except Exception`).
pub fn internal(message: &str) -> PyErr {
    PyRuntimeError::new_err(format!(
        "internal error in ggsd._geom (a bug; please report it): {message}"
    ))
}
