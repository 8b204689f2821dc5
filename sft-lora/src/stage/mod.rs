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

use bevpilot_core::stage::Input;

use crate::error::Result;
use crate::sftdata::{SftRecord, TRAIN, VAL};

pub const TOKENIZER: &str = "tokenizer.json";

/// Reads a split of SFT records.
pub fn read_records(data: &Path, name: &str) -> Result<Vec<SftRecord>> {
    Ok(bevpilot_core::io::read_jsonl(&data.join(name))?)
}

/// The files of the HF model directory `dir` as stage inputs labelled
/// `{what} {file}`, made by `bevpilot {made_by}`.
pub fn model_inputs(dir: &Path, what: &str, made_by: &str) -> Vec<Input> {
    crate::llm::files::model_files(dir)
        .into_iter()
        .map(|p| {
            let name = p
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            Input::new(format!("{what} {name}"), p, made_by)
        })
        .collect()
}

/// The train and validation records in `data`, and their control spec, as stage inputs.
pub fn record_inputs(data: &Path) -> Vec<Input> {
    [TRAIN, VAL, crate::control::CONTROL]
        .iter()
        .map(|f| Input::new(format!("SFT records {f}"), data.join(f), "sft-lora data"))
        .collect()
}

/// A progress bar over records (hidden when `show` is false).
pub fn records_bar(show: bool, what: &str) -> bevpilot_core::progress::ProgressBar {
    bevpilot_core::progress::bar(show, 0, what, "records")
}
