//! The engine's errors as the Python exceptions of `cdsmvs_engine._errors`, messages unchanged.

use cdsmvs::Error;
use pyo3::prelude::*;
use pyo3::IntoPyObjectExt;

/// An attribute of an exception: its name and a value convertible to Python.
type Attr = (&'static str, Value);

/// The attribute values the exceptions carry.
enum Value {
    Str(String),
    Int(i64),
}

/// An instance of `cdsmvs_engine._errors.<class>(message)` with `attrs` set, as a `PyErr`.
fn raise(py: Python<'_>, class: &str, message: String, attrs: Vec<Attr>) -> PyErr {
    let made = (|| -> PyResult<Bound<'_, PyAny>> {
        let exc = py.import("cdsmvs_engine._errors")?.getattr(class)?.call1((message,))?;
        for (name, value) in attrs {
            let v = match value {
                Value::Str(s) => s.into_py_any(py)?,
                Value::Int(i) => i.into_py_any(py)?,
            };
            exc.setattr(name, v)?;
        }
        Ok(exc)
    })();
    match made {
        Ok(exc) => PyErr::from_value(exc),
        // Only when the package is broken (the extension imported without its Python half).
        Err(e) => e,
    }
}

/// A numeric argument (`#[pyo3(from_py_with = number)]`): Python's `OverflowError` (an int too large
/// for the option, a negative one where a count is meant, an int beyond a float's range) becomes
/// the module's `InvalidOptionError`; PyO3 adds the argument's name as a note.
pub fn number<'a, 'py, T>(obj: &'a Bound<'py, PyAny>) -> PyResult<T>
where
    T: FromPyObject<'a, 'py>,
    T::Error: Into<PyErr>,
{
    obj.extract::<T>().map_err(|e| {
        let e: PyErr = e.into();
        let py = obj.py();
        if !e.is_instance_of::<pyo3::exceptions::PyOverflowError>(py) {
            return e;
        }
        let value = obj.repr().map(|r| r.to_string()).unwrap_or_else(|_| "the value".into());
        let message = format!("{value} is out of range ({e}); give a smaller number, and no negative count");
        raise(py, "InvalidOptionError", message, vec![("value", Value::Str(value))])
    })
}

/// A binding-side check of data the caller gave (shapes, values) that failed: `InvalidDataError`.
pub fn invalid_data(message: impl Into<String>) -> PyErr {
    let message = message.into();
    Python::attach(|py| raise(py, "InvalidDataError", message, Vec::new()))
}

/// A binding-side option check that failed: `InvalidOptionError`, worded as the engine's.
pub fn invalid_option(option: &'static str, value: impl ToString, msg: &str) -> PyErr {
    to_py(Error::InvalidOption { name: option, value: value.to_string(), msg: msg.into() })
}

fn path_str(p: &std::path::Path) -> Value {
    Value::Str(p.display().to_string())
}

/// The engine's error as its Python exception: options and data are `ValueError`s, files
/// `OSError`s, ONNX Runtime `RuntimeError`s; `str(e)` is the engine's message.
pub fn to_py(e: Error) -> PyErr {
    let message = e.to_string();
    let (class, attrs): (&str, Vec<Attr>) = match &e {
        Error::Io { path, error: source } => {
            let mut a = vec![("filename", path_str(path))];
            if let Some(n) = source.raw_os_error() {
                a.push(("errno", Value::Int(i64::from(n))));
            }
            ("IoError", a)
        }
        Error::Output { path, .. } => ("IoError", vec![("filename", path_str(path))]),
        Error::Parse { path, line, .. } => {
            let line = i64::try_from(*line).unwrap_or(i64::MAX);
            ("InvalidDataError", vec![("path", path_str(path)), ("line", Value::Int(line))])
        }
        Error::Image { path, .. } | Error::Corrupt { path, .. } => {
            ("InvalidDataError", vec![("path", path_str(path))])
        }
        Error::InvalidOption { name, value, .. } => (
            "InvalidOptionError",
            vec![("option", Value::Str((*name).to_string())), ("value", Value::Str(value.clone()))],
        ),
        Error::Scene(_) | Error::Shape(_) => ("InvalidDataError", Vec::new()),
        Error::Model(_) => ("ModelError", Vec::new()),
        Error::Runtime(_) => ("OnnxRuntimeError", Vec::new()),
        Error::Fusion(_) => ("FusionError", Vec::new()),
        Error::OutOfMemory(_) => ("OutOfMemoryError", Vec::new()),
        Error::Store { path, .. } => ("IoError", vec![("filename", path_str(path))]),
        // Variants the library gains later are still `cdsmvs_engine.Error`s.
        #[allow(unreachable_patterns)]
        _ => ("Error", Vec::new()),
    };
    Python::attach(|py| raise(py, class, message, attrs))
}
