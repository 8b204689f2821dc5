//! `--base`: a local model directory, or a Hugging Face hub id
//! (`owner/name`) fetched with hf-hub into the standard HF cache
//! (`$HF_HOME/hub`, by default `~/.cache/huggingface/hub`). Files already in
//! the cache are used without network.

use std::path::{Path, PathBuf};

use hf_hub::{Cache, Repo};

use crate::error::{Error, Result};
use crate::llm::checkpoint::{CONFIG, INDEX, WEIGHTS};

/// Files a model directory needs besides its weights.
const REQUIRED: [&str; 2] = [CONFIG, "tokenizer.json"];

/// Whether `s` reads as a hub id rather than a path.
fn is_hub_id(s: &str) -> bool {
    let parts: Vec<&str> = s.split('/').collect();
    parts.len() == 2
        && parts.iter().all(|p| {
            !p.is_empty()
                && p.chars().all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c))
                && *p != "."
                && *p != ".."
        })
}

/// The model directory `base` names: itself when it is a directory, else the
/// snapshot directory of the hub id in the HF cache (fetched when missing).
pub fn resolve(base: &str) -> Result<PathBuf> {
    resolve_in(base, &Cache::from_env(), std::env::var("HF_ENDPOINT").ok())
}

fn resolve_in(base: &str, cache: &Cache, endpoint: Option<String>) -> Result<PathBuf> {
    let path = Path::new(base);
    if path.is_dir() {
        return Ok(path.to_path_buf());
    }
    // `owner/name` whose `owner` is a local directory is a path, not an id.
    let local_parent = path.parent().is_some_and(|p| !p.as_os_str().is_empty() && p.is_dir());
    if local_parent || base.starts_with('.') || path.is_absolute() {
        return Err(Error::Invalid(format!(
            "--base {base}: no such model directory (RUN/base is made by `bevpilot sft-lora base`)"
        )));
    }
    if !is_hub_id(base) {
        return Err(Error::Invalid(format!(
            "--base {base}: no such directory, and not a hub id of the form owner/name"
        )));
    }
    if let Some(dir) = cached(cache, base) {
        return Ok(dir);
    }
    fetch(cache, base, endpoint).map_err(|e| {
        Error::Invalid(format!(
            "--base {base}: not in the Hugging Face cache at {} and it could not be downloaded ({e}). \
             Without network, place the model there with `huggingface-cli download {base}` on a machine that \
             has network and copy the cache over (or set HF_HOME to a copy), or put config.json, tokenizer.json \
             and model.safetensors into a directory and pass that directory to --base",
            cache.path().display()
        ))
    })
}

/// The cached snapshot directory when it holds every file the model needs.
fn cached(cache: &Cache, id: &str) -> Option<PathBuf> {
    let repo = cache.repo(Repo::model(id.to_string()));
    let config = repo.get(CONFIG)?;
    let dir = config.parent()?.to_path_buf();
    let complete = REQUIRED.iter().all(|f| dir.join(f).exists())
        && (dir.join(WEIGHTS).exists() || shards(&dir).is_some_and(|s| s.iter().all(|f| dir.join(f).exists())));
    complete.then_some(dir)
}

/// The shard files an index names.
fn shards(dir: &Path) -> Option<Vec<String>> {
    let v: serde_json::Value = serde_json::from_slice(&std::fs::read(dir.join(INDEX)).ok()?).ok()?;
    let mut files: Vec<String> = v
        .get("weight_map")?
        .as_object()?
        .values()
        .filter_map(|f| f.as_str().map(String::from))
        .collect();
    files.sort();
    files.dedup();
    Some(files)
}

fn fetch(cache: &Cache, id: &str, endpoint: Option<String>) -> std::result::Result<PathBuf, String> {
    let mut builder = hf_hub::api::sync::ApiBuilder::from_cache(cache.clone()).with_progress(true);
    if let Some(e) = endpoint {
        builder = builder.with_endpoint(e).with_retries(0);
    }
    let api = builder.build().map_err(|e| e.to_string())?;
    let repo = api.model(id.to_string());
    let mut dir = None;
    for f in REQUIRED {
        let p = repo.get(f).map_err(|e| format!("{f}: {e}"))?;
        dir = p.parent().map(Path::to_path_buf);
    }
    let dir = dir.ok_or("no snapshot directory")?;
    let _ = repo.get("generation_config.json");
    if repo.get(WEIGHTS).is_err() {
        repo.get(INDEX)
            .map_err(|e| format!("neither {WEIGHTS} nor {INDEX}: {e}"))?;
        for s in shards(&dir).ok_or("unreadable shard index")? {
            repo.get(&s).map_err(|e| format!("{s}: {e}"))?;
        }
    }
    Ok(dir)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hub_ids_and_paths_are_told_apart() {
        assert!(is_hub_id("Qwen/Qwen2.5-0.5B"));
        assert!(!is_hub_id("runs/quick/base/x"));
        assert!(!is_hub_id("./base"));
        assert!(!is_hub_id("base"));
    }

    #[test]
    fn a_missing_local_model_is_not_looked_up_on_the_hub() {
        let tmp = tempfile::tempdir().unwrap();
        let cache = Cache::new(tmp.path().join("cache"));
        // `RUN/base` of a run directory named by one component reads like owner/name.
        let run = tmp.path().join("r1");
        std::fs::create_dir_all(&run).unwrap();
        let base = run.join("base").display().to_string();
        let err = resolve_in(&base, &cache, Some("http://127.0.0.1:9".into()))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("no such model directory") && err.contains("sft-lora base"),
            "{err}"
        );
        assert!(!err.contains("Hugging Face cache"), "{err}");
    }

    #[test]
    fn a_missing_model_without_network_names_the_id_and_the_cache() {
        let tmp = tempfile::tempdir().unwrap();
        let cache = Cache::new(tmp.path().to_path_buf());
        // An endpoint nothing listens on stands for a machine without network.
        let err = resolve_in("nobody/nothing", &cache, Some("http://127.0.0.1:9".into()))
            .unwrap_err()
            .to_string();
        assert!(err.contains("nobody/nothing"), "{err}");
        assert!(err.contains(&cache.path().display().to_string()), "{err}");
        assert!(err.contains("huggingface-cli download nobody/nothing"), "{err}");
    }

    #[test]
    fn a_cached_model_is_found_without_network() {
        let tmp = tempfile::tempdir().unwrap();
        let root = tmp.path().to_path_buf();
        let snap = root.join("models--owner--tiny/snapshots/abc123");
        std::fs::create_dir_all(&snap).unwrap();
        std::fs::create_dir_all(root.join("models--owner--tiny/refs")).unwrap();
        std::fs::write(root.join("models--owner--tiny/refs/main"), "abc123").unwrap();
        for f in [CONFIG, "tokenizer.json", WEIGHTS] {
            std::fs::write(snap.join(f), "{}").unwrap();
        }
        let cache = Cache::new(root.clone());
        let dir = resolve_in("owner/tiny", &cache, Some("http://127.0.0.1:9".into())).unwrap();
        assert_eq!(dir, snap);
        let _ = std::fs::remove_dir_all(root);
    }
}
