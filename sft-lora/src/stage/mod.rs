//! The sft-lora stages over a run directory, each a
//! [`bevpilot_core::stage::Stage`]:
//! - [`data::DataStage`] (`sft-lora data`): RUN/data's driving logs and
//!   RUN/bev's detector -> RUN/sft/data;
//! - [`base::BaseStage`] (`sft-lora base`): the built-in tokenizer and base
//!   model trained on that text -> RUN/base;
//! - [`train::TrainStage`] (`sft-lora train`): LoRA SFT and its evaluation
//!   -> RUN/sft.

pub mod base;
pub mod data;
pub mod train;

use std::path::Path;

pub use train::{eval_command, load_model, read_metrics, StageMetrics, TrainStage, TrainingSummary};

use crate::error::Result;
use crate::sftdata::SftRecord;

pub const TOKENIZER: &str = "tokenizer.json";

/// Reads a split of SFT records.
pub fn read_records(data: &Path, name: &str) -> Result<Vec<SftRecord>> {
    Ok(bevpilot_core::io::read_jsonl(&data.join(name))?)
}

/// A progress bar over records (hidden when `show` is false).
pub fn records_bar(show: bool, what: &str) -> bevpilot_core::progress::ProgressBar {
    bevpilot_core::progress::bar(show, 0, what, "records")
}
