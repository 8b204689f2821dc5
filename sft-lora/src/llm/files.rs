//! The files of a Hugging Face model directory: `config.json`,
//! `tokenizer.json` and the weights (`model.safetensors`, or the shards
//! `model.safetensors.index.json` names). Burn-free, so the runtime reads
//! the same directories.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

pub const CONFIG: &str = "config.json";
pub const WEIGHTS: &str = "model.safetensors";
pub const INDEX: &str = "model.safetensors.index.json";

/// Files holding the weights: the single file, or every shard the index names.
pub fn weight_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let single = dir.join(WEIGHTS);
    if single.exists() {
        return Ok(vec![single]);
    }
    let index = dir.join(INDEX);
    if !index.exists() {
        return Err(Error::Invalid(format!(
            "{}: no {WEIGHTS} and no {INDEX}",
            dir.display()
        )));
    }
    let v = bevpilot_core::config::read_json(&index)?;
    let map = v
        .get("weight_map")
        .and_then(|m| m.as_object())
        .ok_or_else(|| Error::Config {
            path: index.clone(),
            field: "weight_map".into(),
            message: "expected an object of tensor name -> file".into(),
        })?;
    let files: BTreeSet<&str> = map.values().filter_map(|f| f.as_str()).collect();
    Ok(files.into_iter().map(|f| dir.join(f)).collect())
}

/// Every file of an HF model directory that a model is read from: its
/// config, tokenizer and weights (the single file, or the index and its
/// shards). Missing files are listed too, so a caller can name them.
pub fn model_files(dir: &Path) -> Vec<PathBuf> {
    let mut v = vec![dir.join(CONFIG), dir.join("tokenizer.json")];
    if dir.join(crate::control::CONTROL).exists() {
        v.push(dir.join(crate::control::CONTROL));
    }
    match weight_files(dir) {
        Ok(files) => {
            if dir.join(INDEX).exists() && !dir.join(WEIGHTS).exists() {
                v.push(dir.join(INDEX));
            }
            v.extend(files);
        }
        Err(_) => v.push(dir.join(WEIGHTS)),
    }
    v
}
