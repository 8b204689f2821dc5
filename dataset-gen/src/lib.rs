//! dataset_gen: the built-in traffic simulator, the top-down camera and the
//! dataset recorder of bevpilot.
//!
//! - [`sim`]: road, vehicles, IDM/MOBIL traffic, expert autopilot, scenarios;
//! - [`camera`]: the top-down renderer and weather;
//! - [`labels`] and [`schema`]: ego-frame labels and the record format every
//!   stage reads;
//! - [`dataset`], [`verify`], [`show`]: writing, checking and looking at datasets;
//! - [`stage`]: the dataset as a pipeline stage.

// Shared helpers, used under their short names inside this crate.
use bevpilot_core::{io, seeds};

pub mod bench;
pub mod camera;
pub mod config;
pub mod dataset;
pub mod error;
pub mod labels;
pub mod math;
pub mod record;
pub mod schema;
pub mod show;
pub mod sim;
pub mod stage;
pub mod verify;

pub use bevpilot_core::Preset;
pub use config::DatasetConfig;
pub use dataset::{generate, merge, regenerate, Dataset, Manifest, Shard};
pub use error::{Error, Result};
