//! Tiny SFT records and a tiny base model, made from a generated dataset.

use std::path::{Path, PathBuf};

use bevpilot_core::stage::Stage;
use bevpilot_core::{Preset, RunDir};
use sft_lora::scenes::SceneSource;
use sft_lora::sftdata::{SftRecord, TRAIN, VAL};
use sft_lora::stage::{base, data, read_records};

/// Held for the whole of a test that trains: the tests of one binary run
/// on threads of one process, and training beside another test splits
/// burn's parallel reductions differently (rayon's work stealing), so the
/// floats and the trained model would depend on what runs next to it.
/// One at a time, each test trains as it does alone, the same every run.
pub fn exclusive() -> std::sync::MutexGuard<'static, ()> {
    static ONE: std::sync::Mutex<()> = std::sync::Mutex::new(());
    ONE.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

pub fn scratch(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("bevpilot-sft-{name}-"))
        .tempdir()
        .unwrap()
}

/// Train / val records of the tiny dataset (ground-truth scenes) and the
/// tiny base model trained on them, in `dir/base`.
pub fn tiny(dir: &Path) -> (Vec<SftRecord>, Vec<SftRecord>, PathBuf) {
    let run = RunDir::new(dir);
    dataset_gen::stage::DatasetStage::in_run(&run, Preset::Tiny)
        .unwrap()
        .run(false)
        .unwrap();
    // These tests measure training on the drives, and their bounds were
    // set on this data: no closing, passing or ego-speed counterfactuals
    // (the side and cleared-lane draws at their defaults).
    let gt = data::Options {
        scenes: SceneSource::Gt,
        closing_share: 0.0,
        passing_share: 0.0,
        speed_share: 0.0,
        ..Default::default()
    };
    data::DataStage::new(run.clone(), Preset::Tiny, gt).run(false).unwrap();
    base::BaseStage::in_run(&run, Preset::Tiny).run(false).unwrap();
    let (train, val) = (
        read_records(&run.sft_data(), TRAIN).unwrap(),
        read_records(&run.sft_data(), VAL).unwrap(),
    );
    (train, val, run.base())
}
