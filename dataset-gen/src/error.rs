//! Typed errors of the dataset crate.

use std::path::PathBuf;

pub use bevpilot_core::error::IoContext;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// I/O, configuration and record errors (each names its file and field).
    #[error(transparent)]
    Core(#[from] bevpilot_core::Error),
    #[error("{path}: {source}")]
    Image {
        path: PathBuf,
        #[source]
        source: image::ImageError,
    },
    #[error("{0}")]
    Invalid(String),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
