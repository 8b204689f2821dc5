//! Training checkpoints: weights and optimizer state in burn's record
//! format beside a `state.json` that is written last (a checkpoint counts
//! only once its state file names it), so a killed run resumes bit for bit.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::Device;
use serde::de::DeserializeOwned;
use serde::Serialize;

use crate::error::{Error, IoContext, Result};

/// The checkpoint directory inside a stage's directory.
pub const CHECKPOINT: &str = "checkpoint";

fn tmp(path: &Path) -> PathBuf {
    path.with_extension("tmp")
}

fn record_err(path: &Path, e: impl std::fmt::Display) -> Error {
    crate::error::file_err(path, e)
}

/// Writes weights, optimiser state and `state.json` (written last: a
/// checkpoint counts only once its state file names its `index`, the epoch
/// or step it holds). Files of other indices are removed afterwards.
pub fn save_checkpoint<M: Module, S: Serialize>(
    dir: &Path,
    model: &M,
    optim: &burn::optim::ModuleOptimizer,
    state: &S,
    index: usize,
) -> Result<()> {
    let mpath = dir.join(format!("model-{index}.bpk"));
    let opath = dir.join(format!("optim-{index}.bpk"));
    model
        .clone()
        .into_record()
        .save(tmp(&mpath))
        .map_err(|x| record_err(&mpath, x))?;
    std::fs::rename(tmp(&mpath), &mpath).at(&mpath)?;
    optim.save(tmp(&opath)).map_err(|x| record_err(&opath, x))?;
    std::fs::rename(tmp(&opath), &opath).at(&opath)?;
    let spath = dir.join("state.json");
    crate::io::write_json(&spath, state)?;
    // Older files are no longer referenced.
    let keep = [mpath, opath];
    for entry in std::fs::read_dir(dir).at(dir)?.flatten() {
        let p = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        let ours = (name.starts_with("model-") || name.starts_with("optim-")) && name.ends_with(".bpk");
        if ours && !keep.contains(&p) {
            let _ = std::fs::remove_file(p);
        }
    }
    Ok(())
}

/// Reads `state.json`, then the weights and optimiser state of the index
/// `index(&state)` names. Weights load on a plain device, then fork to the
/// training `device`: fork makes every parameter a fresh leaf that tracks
/// gradients again.
pub fn load_checkpoint<M: Module, S: DeserializeOwned>(
    dir: &Path,
    model: M,
    optim: burn::optim::ModuleOptimizer,
    device: &Device,
    index: impl Fn(&S) -> usize,
) -> Result<(M, burn::optim::ModuleOptimizer, S)> {
    let spath = dir.join("state.json");
    let text = std::fs::read_to_string(&spath).at(&spath)?;
    let state: S = serde_json::from_str(&text).map_err(|e| record_err(&spath, e))?;
    let e = index(&state);
    let mpath = dir.join(format!("model-{e}.bpk"));
    let opath = dir.join(format!("optim-{e}.bpk"));
    let record = ModuleRecord::load(&mpath).map_err(|x| record_err(&mpath, x))?;
    let plain = model.valid();
    let model = plain
        .try_load_record(record)
        .map_err(|x| record_err(&mpath, x))?
        .fork(device)
        .train();
    let optim = optim.load(&opath).map_err(|x| record_err(&opath, x))?;
    Ok((model, optim, state))
}
