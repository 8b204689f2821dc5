//! Typed errors of the detector stage; every one names the file it is about.

use std::path::PathBuf;

pub use bevpilot_core::error::IoContext;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// I/O, configuration, record and weight-file errors.
    #[error(transparent)]
    Core(#[from] bevpilot_core::Error),
    #[error(transparent)]
    Dataset(#[from] dataset_gen::Error),
    #[error("{path}: cannot decode image: {message}")]
    Image { path: PathBuf, message: String },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
