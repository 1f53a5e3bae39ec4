//! numpy arrays in: any layout numpy hands over, read as C-ordered float32.

use numpy::{
    PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArray, PyUntypedArrayMethods,
};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;

/// Reads a float32 or float64 array whose last axes are `tail`, with at
/// most one leading axis; returns its values, C-ordered float32, and the
/// leading length (None when there is no leading axis).
///
/// Only a native float32 array that is C-contiguous and aligned is read in
/// place: numpy calls a Fortran-ordered array "contiguous" too, but its
/// memory holds the axes transposed. Every other layout (Fortran, strided,
/// broadcast, byte-swapped, unaligned) and float64 is copied by numpy
/// (`np.array(x, dtype=float32, order="C")`, always a fresh, aligned
/// array; `ascontiguousarray` would hand an unaligned one back as it is),
/// which raises `MemoryError` when the copy does not fit (a broadcast
/// array can stand for far more values than memory).
pub(crate) fn read_array<'py>(
    x: &Bound<'py, PyAny>,
    tail: &[usize],
    what: &str,
) -> PyResult<(PyReadonlyArrayDyn<'py, f32>, Option<usize>)> {
    let expected = format!(
        "{what} must be a float32 or float64 array of shape [N, {dims}] or [{dims}]",
        dims = tail
            .iter()
            .map(|d| d.to_string())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let Ok(array) = x.cast::<PyUntypedArray>() else {
        return Err(PyValueError::new_err(format!(
            "{expected}, got a {}",
            x.get_type().name()?
        )));
    };
    let dtype = x.getattr("dtype")?;
    let kind: String = dtype.getattr("kind")?.extract()?;
    let itemsize: usize = dtype.getattr("itemsize")?.extract()?;
    if kind != "f" || !(itemsize == 4 || itemsize == 8) {
        return Err(PyValueError::new_err(format!(
            "{expected}, got an array of dtype {dtype}"
        )));
    }
    let shape = array.shape();
    let leading = if shape == tail {
        None
    } else if shape.len() == tail.len() + 1 && shape[1..] == *tail {
        Some(shape[0])
    } else {
        return Err(PyValueError::new_err(format!(
            "{expected}, got shape {shape:?}"
        )));
    };
    let in_place = match x.cast::<PyArrayDyn<f32>>() {
        Ok(a) if a.is_c_contiguous() && x.getattr("flags")?.getattr("aligned")?.extract()? => {
            Some(a.clone())
        }
        _ => None,
    };
    let values = match in_place {
        Some(a) => a,
        None => x
            .py()
            .import("numpy")?
            .getattr("array")?
            .call((x,), Some(&copy_options(x.py())?))?
            .cast_into::<PyArrayDyn<f32>>()?,
    };
    let values = values
        .try_readonly()
        .map_err(|e| PyValueError::new_err(format!("{what} cannot be read: {e}")))?;
    Ok((values, leading))
}

/// `dtype="float32", order="C"`: the keywords of the copy [`read_array`] asks numpy for.
fn copy_options(py: Python<'_>) -> PyResult<Bound<'_, PyDict>> {
    let options = PyDict::new(py);
    options.set_item("dtype", "float32")?;
    options.set_item("order", "C")?;
    Ok(options)
}
