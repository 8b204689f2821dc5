//! The finished episodes of an evaluation that was stopped: one JSON file
//! per episode under the stage's `.partial` directory, written atomically as
//! each episode ends. A rerun of the same stage (the same fingerprint: the
//! stage protocol removes the directory when the configuration or an input
//! changed) drives only the episodes that have no file yet, so a run killed
//! after 14 of its 15 minutes loses at most the episodes that were on the
//! road.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use bevpilot_core::config::variant_name;
use bevpilot_core::error::IoContext;

use crate::error::Result;
use crate::eval::EpisodeResult;

/// The stage directory's scratch sub-directory that holds the episodes.
pub const PARTIAL: &str = ".partial";

/// An episode's identity within one evaluation: method (with `+safety`),
/// task and trial index.
pub type Key = (String, String, usize);

fn file_name(method: &str, task: &str, index: usize) -> String {
    format!("{method}_{task}_{index:05}.json")
}

/// The finished episodes under `dir` by key (none when `dir` does not exist).
/// A file that does not read back is an error naming it and the field
/// (the directory holds only what [`save`] wrote).
pub fn load(dir: &Path) -> Result<BTreeMap<Key, EpisodeResult>> {
    let mut out = BTreeMap::new();
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(out);
    };
    for entry in entries {
        let path = entry.at(dir)?.path();
        // Temporary files of a write that was cut short start with a dot.
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if !name.ends_with(".json") || name.starts_with('.') {
            continue;
        }
        let r: EpisodeResult = bevpilot_core::config::load(&path)?;
        out.insert(key(&r.method, r.task, r.index), r);
    }
    Ok(out)
}

pub fn key(method: &str, task: dataset_gen::sim::ScenarioKind, index: usize) -> Key {
    (method.to_string(), variant_name(&task), index)
}

/// Writes one finished episode under `dir`.
pub fn save(dir: &Path, r: &EpisodeResult) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).at(dir)?;
    let path = dir.join(file_name(&r.method, &variant_name(&r.task), r.index));
    bevpilot_core::io::write_atomic(&path, &serde_json::to_vec(r).expect("serializes"))?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::tests::episode;

    #[test]
    fn saved_episodes_load_back_by_key_and_a_bad_file_is_named() {
        let dir = tempfile::tempdir().unwrap();
        let partial = dir.path().join(PARTIAL);
        assert!(load(&partial).unwrap().is_empty(), "no directory: nothing saved");
        let (a, b) = (episode("int4_w4a8", 0, 3, true), episode("expert", 1, 7, false));
        save(&partial, &a).unwrap();
        save(&partial, &b).unwrap();
        // What a write cut short leaves: a temporary file, skipped.
        std::fs::write(partial.join(".int4_w4a8_car_following_00009.json.tmp42"), b"{").unwrap();
        let got = load(&partial).unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!(got[&key("int4_w4a8", a.task, 3)], a);
        assert_eq!(got[&key("expert", b.task, 7)], b);

        let bad = partial.join("expert_car_following_00008.json");
        std::fs::write(&bad, b"{\"method\": 1}").unwrap();
        let err = load(&partial).unwrap_err().to_string();
        assert!(err.contains("expert_car_following_00008.json"), "{err}");
    }
}
