//! train_bev: the DETR-style bird's-eye-view vehicle detector of bevpilot
//! (study section 3.2): model, loss, augmentation, training, evaluation and
//! the [`Detector`] inference API used by the later stages.

pub mod augment;
pub mod backbone;
pub mod bench;
pub mod config;
pub mod data;
pub mod detector;
pub mod error;
pub mod loss;
pub mod matcher;
pub mod metrics;
pub mod model;
pub mod plot;
pub mod stage;
#[cfg(test)]
pub mod testutil;
pub mod train;
pub mod transformer;

pub use bevpilot_core::train::DeviceKind;
pub use burn;
pub use config::TrainConfig;
pub use detector::{Detect, Detection, Detector, DetectorManifest};
pub use error::{Error, Result};
