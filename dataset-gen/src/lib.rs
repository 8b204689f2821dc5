//! dataset_gen: the built-in traffic simulator, the top-down camera and the
//! dataset recorder of bevpilot.
//!
//! - [`sim`]: road, vehicles, IDM/MOBIL traffic, expert autopilot, scenarios;
//! - [`camera`]: the top-down renderer and weather;
//! - [`labels`] and [`schema`]: ego-frame labels and the record format every
//!   stage reads;
//! - [`dataset`], [`verify`], [`show`]: writing, checking and looking at datasets.

pub mod bench;
pub mod camera;
pub mod config;
pub mod dataset;
pub mod error;
pub mod io;
pub mod labels;
pub mod math;
pub mod record;
pub mod schema;
pub mod seeds;
pub mod show;
pub mod sim;
pub mod verify;

pub use config::{DatasetConfig, Preset};
pub use dataset::{generate, merge, regenerate, Dataset, Manifest, Shard};
pub use error::{Error, Result};
