//! `cdsmvs_engine._native`: the cdsmvs engine as a Python extension module (PyO3). The package
//! `cdsmvs_engine` (python/cdsmvs_engine) re-exports it with the exceptions and the search for
//! ONNX Runtime; see its docstrings and the stubs `_native.pyi`.

mod engine;
mod errors;
mod fusion;
mod scene;

use pyo3::prelude::*;

/// Sends the engine's log (``tracing``) to standard error from now on, at ``level``
/// (``"error"``, ``"warn"``, ``"info"``, ``"debug"``, ``"trace"``, or a ``RUST_LOG``-style filter
/// such as ``"cdsmvs=debug"``). Without it the engine logs nothing. Only the first call counts.
#[pyfunction]
#[pyo3(signature = (level="warn"))]
fn enable_logging(level: &str) -> PyResult<()> {
    let filter = tracing_subscriber::EnvFilter::try_new(level)
        .map_err(|e| errors::invalid_option("level", level, &format!("not a log filter: {e}")))?;
    let _ = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).try_init();
    Ok(())
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<scene::PyScene>()?;
    m.add_class::<scene::PyView>()?;
    m.add_class::<engine::PyEngine>()?;
    m.add_class::<engine::PyEstimate>()?;
    m.add_class::<fusion::PyCloud>()?;
    m.add_function(wrap_pyfunction!(fusion::fuse, m)?)?;
    m.add_function(wrap_pyfunction!(fusion::write_ply, m)?)?;
    m.add_function(wrap_pyfunction!(fusion::write_ply_points, m)?)?;
    m.add_function(wrap_pyfunction!(enable_logging, m)?)?;
    m.add("ORT_VERSION", cdsmvs::onnx::runtime::ORT_VERSION)?;
    Ok(())
}
