//! Tiny SFT records and a tiny base model, made from a generated dataset.

use std::path::{Path, PathBuf};

use sft_lora::control::ControlSpace;
use sft_lora::prompt::InputMode;
use sft_lora::scenes::SceneSource;
use sft_lora::sftdata::{build, DataOptions, SftRecord};

pub fn scratch(name: &str) -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix(&format!("bevpilot-sft-{name}-"))
        .tempdir()
        .unwrap()
}

/// Train / val records of the tiny dataset (ground-truth scenes) and the
/// tiny base model trained on them, in `dir/base`.
pub fn tiny(dir: &Path) -> (Vec<SftRecord>, Vec<SftRecord>, PathBuf) {
    let cfg = dataset_gen::DatasetConfig::preset(bevpilot_core::Preset::Tiny);
    dataset_gen::generate(&cfg, &dir.join("data"), None, false).unwrap();
    let ds = dataset_gen::Dataset::open(&dir.join("data")).unwrap();
    let opts = DataOptions {
        source: SceneSource::Gt,
        input: InputMode::Bev,
        val_fraction: 0.25,
        seed: 0,
        space: ControlSpace::default(),
    };
    let (train, val) = build(&ds, None, &opts).unwrap();
    let base = dir.join("base");
    sft_lora::base::build_base(&train, &val, bevpilot_core::Preset::Tiny, 0, &base, &mut |_, _, _| {}).unwrap();
    (train, val, base)
}
