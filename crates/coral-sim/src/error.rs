//! The one error type of the simulator core.
//!
//! Every variant carries enough context (which field, which value, which id)
//! for the message alone to say what was wrong; the Python binding maps each
//! variant to its own exception class.

use std::path::PathBuf;

/// Result alias used throughout coral-sim.
pub type Result<T, E = SimError> = std::result::Result<T, E>;

#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A configuration value is out of its domain (`field` names the key).
    #[error("invalid configuration: {field} = {value}: {reason}")]
    Config { field: String, value: String, reason: String },

    /// A map is inconsistent: bad geometry, dangling links, unknown preset.
    #[error("map error in {context}: {reason}")]
    Map { context: String, reason: String },

    /// An episode could not be sampled or an episode spec is inconsistent.
    #[error("episode error: {reason}")]
    Episode { reason: String },

    /// No route exists between two lanes.
    #[error("no route from lane {from} to lane {to}")]
    NoRoute { from: u32, to: u32 },

    /// An action or other per-step input is invalid (NaN, wrong length, ...).
    #[error("invalid input: {reason}")]
    Input { reason: String },

    /// Reading a file failed.
    #[error("cannot read {path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },

    /// (De)serialization of JSON (episode specs, configs) failed.
    #[error("invalid JSON in {context}: {source}")]
    Json { context: String, source: serde_json::Error },
}

impl SimError {
    pub fn config(field: impl Into<String>, value: impl ToString, reason: impl Into<String>) -> Self {
        SimError::Config { field: field.into(), value: value.to_string(), reason: reason.into() }
    }
    pub fn map(context: impl Into<String>, reason: impl Into<String>) -> Self {
        SimError::Map { context: context.into(), reason: reason.into() }
    }
    pub fn episode(reason: impl Into<String>) -> Self {
        SimError::Episode { reason: reason.into() }
    }
    pub fn input(reason: impl Into<String>) -> Self {
        SimError::Input { reason: reason.into() }
    }
}
