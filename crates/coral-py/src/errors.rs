//! One Python exception per core error variant, under `coral.CoralError`;
//! I/O errors become the matching built-in (`FileNotFoundError`, ...).

use coral_sim::SimError;
use pyo3::exceptions::{PyException, PyFileNotFoundError, PyIsADirectoryError, PyOSError, PyPermissionError};
use pyo3::prelude::*;

pyo3::create_exception!(coral._sim, CoralError, PyException, "Base class of every error raised by coral.");
pyo3::create_exception!(coral._sim, ConfigError, CoralError, "A configuration value is missing, unknown or out of range.");
pyo3::create_exception!(coral._sim, MapError, CoralError, "A road map is invalid or an unknown map was requested.");
pyo3::create_exception!(coral._sim, EpisodeError, CoralError, "An episode could not be sampled, or an episode spec is invalid.");
pyo3::create_exception!(coral._sim, NoRouteError, EpisodeError, "No route joins the requested start and goal.");
pyo3::create_exception!(coral._sim, InputError, CoralError, "A per-step input (actions, buffers) is invalid.");
pyo3::create_exception!(coral._sim, ParseError, CoralError, "A JSON document (config, episode) could not be parsed.");

/// Converts a core error into its Python exception.
pub fn to_py(e: SimError) -> PyErr {
    let msg = e.to_string();
    match e {
        SimError::Config { .. } => ConfigError::new_err(msg),
        SimError::Map { .. } => MapError::new_err(msg),
        SimError::Episode { .. } => EpisodeError::new_err(msg),
        SimError::NoRoute { .. } => NoRouteError::new_err(msg),
        SimError::Input { .. } => InputError::new_err(msg),
        SimError::Json { .. } => ParseError::new_err(msg),
        SimError::Io { path, source } => {
            let args = (source.raw_os_error().unwrap_or(0), source.to_string(), path.display().to_string());
            match source.kind() {
                std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(args),
                std::io::ErrorKind::PermissionDenied => PyPermissionError::new_err(args),
                std::io::ErrorKind::IsADirectory => PyIsADirectoryError::new_err(args),
                _ => PyOSError::new_err(args),
            }
        }
    }
}

pub trait IntoPy<T> {
    fn py_err(self) -> PyResult<T>;
}

impl<T> IntoPy<T> for Result<T, SimError> {
    fn py_err(self) -> PyResult<T> {
        self.map_err(to_py)
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    let py = m.py();
    m.add("CoralError", py.get_type::<CoralError>())?;
    m.add("ConfigError", py.get_type::<ConfigError>())?;
    m.add("MapError", py.get_type::<MapError>())?;
    m.add("EpisodeError", py.get_type::<EpisodeError>())?;
    m.add("NoRouteError", py.get_type::<NoRouteError>())?;
    m.add("InputError", py.get_type::<InputError>())?;
    m.add("ParseError", py.get_type::<ParseError>())?;
    Ok(())
}
