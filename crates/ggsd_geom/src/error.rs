//! The one error type of the geometry core.
//!
//! Every fallible entry point returns [`GeomError`]; the Python bindings map
//! [`GeomError::Shape`] to `ggsd.errors.ShapeError`, [`GeomError::Memory`] to `MemoryError` and
//! everything else to `ggsd.errors.GeomError` (both `ValueError`s). Messages carry the offending
//! values.

use thiserror::Error;

/// Why a geometry routine could not run on its input.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum GeomError {
    /// An array has the wrong length or number of columns.
    #[error("{name} must have shape {expected}, got {actual}")]
    Shape {
        /// The argument's name, as the caller spells it.
        name: &'static str,
        /// What was expected, e.g. `(N, 3)`.
        expected: String,
        /// What was given, e.g. `(10, 2)`.
        actual: String,
    },
    /// A scalar or array value is outside the range the routine accepts.
    #[error("{name} {message}")]
    Value {
        /// The argument's name.
        name: &'static str,
        /// What is wrong, with the value, e.g. `must be > 0, got -0.02`.
        message: String,
    },
    /// A buffer whose size follows from an argument cannot be allocated (or its size overflows
    /// `usize`): reported instead of aborting the process.
    #[error("{name}: cannot allocate {what}")]
    Memory {
        /// The argument the size comes from.
        name: &'static str,
        /// What was to be allocated, with its size, e.g. `2^40 × 1 f32 sums (4398046511104 bytes)`.
        what: String,
    },
}

impl GeomError {
    /// A [`GeomError::Value`] for argument `name`.
    pub fn value(name: &'static str, message: impl Into<String>) -> Self {
        Self::Value {
            name,
            message: message.into(),
        }
    }

    /// A [`GeomError::Memory`] for argument `name`.
    pub fn memory(name: &'static str, what: impl Into<String>) -> Self {
        Self::Memory {
            name,
            what: what.into(),
        }
    }

    /// A [`GeomError::Shape`] for argument `name`.
    pub fn shape(
        name: &'static str,
        expected: impl Into<String>,
        actual: impl Into<String>,
    ) -> Self {
        Self::Shape {
            name,
            expected: expected.into(),
            actual: actual.into(),
        }
    }
}

/// Result alias of the geometry core.
pub type Result<T> = std::result::Result<T, GeomError>;

/// Checks that a flat buffer holds `rows × cols` values; `rows` is derived from the length.
pub(crate) fn rows_of(name: &'static str, len: usize, cols: usize) -> Result<usize> {
    if cols == 0 || len % cols != 0 {
        return Err(GeomError::shape(
            name,
            format!("(N, {cols})"),
            format!("a flat buffer of {len} values"),
        ));
    }
    Ok(len / cols)
}

/// Checks that every value of `values` is finite.
pub(crate) fn check_finite<T: Into<f64> + Copy>(name: &'static str, values: &[T]) -> Result<()> {
    match values.iter().position(|v| !(*v).into().is_finite()) {
        None => Ok(()),
        Some(i) => Err(GeomError::value(
            name,
            format!(
                "must be finite, found {} at flat index {i}",
                (values[i]).into()
            ),
        )),
    }
}

/// Checks that a scalar is finite and strictly positive.
pub(crate) fn check_positive(name: &'static str, value: f64) -> Result<()> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(GeomError::value(name, format!("must be > 0, got {value}")))
    }
}
