//! Hugging Face model directories: `config.json` + `model.safetensors` (or the
//! shards listed in `model.safetensors.index.json`), read and written with
//! HF tensor names and layouts.

use std::collections::{BTreeSet, HashMap};
use std::path::Path;

use burn::tensor::Device;
use safetensors::SafeTensors;

use super::config::LlmConfig;
use super::model::CausalLm;
use crate::error::{io_at, Error, Result};

pub const CONFIG: &str = "config.json";
pub const WEIGHTS: &str = "model.safetensors";
pub const INDEX: &str = "model.safetensors.index.json";

/// Files holding the weights: the single file, or every shard the index names.
fn weight_files(dir: &Path) -> Result<Vec<std::path::PathBuf>> {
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
    let v = dataset_gen::config::read_json(&index)?;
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
    let model = train_bev::weights::load_from(CausalLm::new(&cfg, device), &files, &origin)?;
    Ok((cfg, model))
}

/// Writes `config.json`, `model.safetensors` (HF names, `[out, in]` Linear
/// weights) and `generation_config.json` into `dir`.
pub fn save_dir(model: &CausalLm, cfg: &LlmConfig, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io_at(dir))?;
    let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
    let bytes = train_bev::weights::to_safetensors(model, meta)?;
    dataset_gen::io::write_atomic(&dir.join(WEIGHTS), &bytes)?;
    dataset_gen::io::write_atomic(&dir.join(CONFIG), &dataset_gen::io::json_pretty(cfg))?;
    write_generation_config(cfg, dir)
}

/// `generation_config.json`: greedy decoding between the config's bos and eos.
pub fn write_generation_config(cfg: &LlmConfig, dir: &Path) -> Result<()> {
    let generation = serde_json::json!({
        "bos_token_id": cfg.bos_token_id,
        "eos_token_id": cfg.eos_token_id,
        "do_sample": false,
    });
    dataset_gen::io::write_atomic(
        &dir.join("generation_config.json"),
        &dataset_gen::io::json_pretty(&generation),
    )?;
    Ok(())
}
