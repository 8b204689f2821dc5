//! Hugging Face model directories: `config.json` + `model.safetensors` (or the
//! shards listed in `model.safetensors.index.json`), read and written with
//! HF tensor names and layouts.

use std::collections::HashMap;
use std::path::Path;

use burn::tensor::Device;
use safetensors::SafeTensors;

use super::config::LlmConfig;
use super::model::CausalLm;
use crate::error::{io_at, Error, Result};

pub use super::files::{model_files, weight_files, CONFIG, INDEX, WEIGHTS};

/// Loads the model in `dir` onto `device`.
pub fn load_dir(dir: &Path, device: &Device) -> Result<(LlmConfig, CausalLm)> {
    let cfg = LlmConfig::load(&dir.join(CONFIG))?;
    let paths = weight_files(dir)?;
    let bytes: Vec<Vec<u8>> = paths
        .iter()
        .map(|p| std::fs::read(p).map_err(io_at(p)))
        .collect::<Result<_>>()?;
    let files: Vec<SafeTensors> = bytes
        .iter()
        .zip(&paths)
        .map(|(b, p)| SafeTensors::deserialize(b).map_err(|e| Error::Invalid(format!("{}: {e}", p.display()))))
        .collect::<Result<_>>()?;
    let origin = if paths.len() == 1 {
        paths[0].clone()
    } else {
        dir.join(INDEX)
    };
    let model = bevpilot_core::train::weights::load_from(CausalLm::new(&cfg, device), &files, &origin)?;
    Ok((cfg, model))
}

/// Writes `config.json`, `model.safetensors` (HF names, `[out, in]` Linear
/// weights) and `generation_config.json` into `dir`.
pub fn save_dir(model: &CausalLm, cfg: &LlmConfig, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io_at(dir))?;
    let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
    let bytes = bevpilot_core::train::weights::to_safetensors(model, meta)?;
    bevpilot_core::io::write_atomic(&dir.join(WEIGHTS), &bytes)?;
    bevpilot_core::io::write_json(&dir.join(CONFIG), cfg)?;
    write_generation_config(cfg, dir)
}

/// `generation_config.json`: greedy decoding between the config's bos and eos.
pub fn write_generation_config(cfg: &LlmConfig, dir: &Path) -> Result<()> {
    let generation = serde_json::json!({
        "bos_token_id": cfg.bos_token_id,
        "eos_token_id": cfg.eos_token_id,
        "do_sample": false,
    });
    bevpilot_core::io::write_json(&dir.join("generation_config.json"), &generation)?;
    Ok(())
}
