//! bevpilot_core: what every stage of bevpilot shares and that is not a stage
//! itself.
//!
//! - [`preset`] and [`run`]: the size presets and the typed run directory
//!   (every stage's paths in one place);
//! - [`config`]: JSON overrides merged into a preset's configuration, with
//!   errors that name the field path; [`io`]: atomic writes, JSON, hashes;
//!   [`memory`]: the process's peak resident memory;
//! - [`seeds`]: seed derivation; [`stats`]: quantiles, mean / SD / CI and
//!   Welch's t-test; [`progress`]: the progress bar; [`plot`]: line charts;
//!   [`assign`]: minimum-cost assignment (Hungarian);
//! - [`tensors`] and [`gptq_format`]: safetensors files and the GPTQ
//!   checkpoint layout, shared by the writers (training, quantization) and
//!   the burn-free runtime;
//! - [`stage`]: the stage protocol (inputs, outputs, fingerprints, skip or run);
//! - [`train`]: burn training utilities (tensor names, checkpoints,
//!   global-norm clipping, seeded init, the optimizer config, the thread pool).

pub mod assign;
pub mod config;
pub mod error;
pub mod gptq_format;
pub mod io;
pub mod memory;
pub mod plot;
pub mod preset;
pub mod progress;
pub mod run;
pub mod seeds;
pub mod stage;
pub mod stats;
pub mod tensors;
pub mod train;

pub use error::{Error, Result};
pub use preset::Preset;
pub use run::RunDir;
