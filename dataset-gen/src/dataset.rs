//! Writing a dataset directory: parallel, resumable episode recording, then the
//! joined label files and the manifest (written last, atomically).
//!
//! Layout:
//! ```text
//! frames/NNNNNNNN.png      detector frames
//! labels.jsonl             one FrameRecord per detector frame
//! logs/frames/NNNNNNNN.png 10 Hz driving-log images
//! logs/labels.jsonl        one FrameRecord per decision
//! episodes.jsonl           one EpisodeRecord per episode
//! manifest.json            format version, config, seed, shard, counts, camera, sha256 of every file
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::config::DatasetConfig;
use bevpilot_core::io::read_jsonl;
use bevpilot_core::progress::ProgressBar;

use crate::error::{Error, IoContext, Result};
use crate::io::{json_pretty, jsonl, sha256_hex, write_atomic};
use crate::record::{record_episode, Captured};
use crate::schema::{EpisodeRecord, FrameRecord, FORMAT_VERSION};

pub const MANIFEST: &str = "manifest.json";
pub const LABELS: &str = "labels.jsonl";
pub const LOG_LABELS: &str = "logs/labels.jsonl";
pub const EPISODES: &str = "episodes.jsonl";
pub const PARTIAL: &str = ".partial";

/// Part `index` of `count` disjoint shards: episodes with `e % count == index`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl std::str::FromStr for Shard {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        let (i, n) = s
            .split_once('/')
            .ok_or_else(|| format!("shard `{s}` must look like i/n, e.g. 0/4"))?;
        let index: usize = i
            .trim()
            .parse()
            .map_err(|_| format!("shard index `{i}` is not a number"))?;
        let count: usize = n
            .trim()
            .parse()
            .map_err(|_| format!("shard count `{n}` is not a number"))?;
        if count == 0 || index >= count {
            return Err(format!("shard `{s}`: need 0 <= i < n"));
        }
        Ok(Self { index, count })
    }
}

/// Camera spec as written in the manifest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    pub height_m: f64,
    pub fov_x_deg: f64,
    pub fov_y_deg: f64,
    pub width_px: u32,
    pub height_px: u32,
}

#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Counts {
    pub episodes: usize,
    pub frames: usize,
    pub log_steps: usize,
    /// Labelled objects over all detector frames.
    pub objects: usize,
    /// Episodes in which the expert collided or left the road.
    pub failed_episodes: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format_version: u32,
    pub generator: String,
    pub seed: u64,
    pub shard: Option<Shard>,
    pub counts: Counts,
    pub camera: CameraSpec,
    pub config: DatasetConfig,
    /// sha256 of every data file, by path relative to the dataset directory.
    pub files: BTreeMap<String, String>,
}

impl Manifest {
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST);
        Ok(bevpilot_core::config::load(&path)?)
    }
}

/// What one finished episode left behind, kept until the dataset is joined.
#[derive(Debug, Serialize, Deserialize)]
struct Part {
    summary: EpisodeRecord,
    frames: Vec<FrameRecord>,
    logs: Vec<FrameRecord>,
    files: BTreeMap<String, String>,
}

#[derive(Debug, PartialEq, Serialize, Deserialize)]
struct PartialRun {
    config: DatasetConfig,
    shard: Option<Shard>,
}

/// Episode indices this shard records.
pub fn shard_episodes(cfg: &DatasetConfig, shard: Option<Shard>) -> Vec<u64> {
    let all = 0..cfg.episodes() as u64;
    match shard {
        None => all.collect(),
        Some(s) => all.filter(|e| (*e as usize) % s.count == s.index).collect(),
    }
}

fn progress(len: u64, show: bool, msg: &str) -> ProgressBar {
    bevpilot_core::progress::bar(show, len, msg, "episodes")
}

/// Generates (or resumes, or confirms) the dataset of `cfg` in `out`.
pub fn generate(cfg: &DatasetConfig, out: &Path, shard: Option<Shard>, show_progress: bool) -> Result<Manifest> {
    cfg.check("config")?;
    if out.join(MANIFEST).exists() {
        let m = Manifest::load(out)?;
        if m.config == *cfg && m.shard == shard {
            return Ok(m);
        }
        return Err(Error::Invalid(format!(
            "{} already holds a different dataset (other config, seed or shard); choose another --out or remove it",
            out.display()
        )));
    }
    let partial = out.join(PARTIAL);
    let run = PartialRun {
        config: cfg.clone(),
        shard,
    };
    let run_path = partial.join("run.json");
    if run_path.exists() {
        let text = std::fs::read_to_string(&run_path).at(&run_path)?;
        let old: Option<PartialRun> = serde_json::from_str(&text).ok();
        if old.as_ref() != Some(&run) {
            return Err(Error::Invalid(format!(
                "{} holds an unfinished run with a different config; remove it or use the same flags to resume",
                out.display()
            )));
        }
    } else {
        write_atomic(&run_path, &json_pretty(&run))?;
    }
    let episodes = shard_episodes(cfg, shard);
    let pending: Vec<u64> = episodes
        .iter()
        .copied()
        .filter(|e| !part_path(out, *e).exists())
        .collect();
    let bar = progress(episodes.len() as u64, show_progress, "dataset-gen");
    bar.set_position((episodes.len() - pending.len()) as u64);
    pending.par_iter().try_for_each(|&e| -> Result<()> {
        let capture = record_episode(cfg, e);
        let mut files = BTreeMap::new();
        let mut save = |dir: &str, c: &Captured| -> Result<()> {
            let rel = format!("{dir}{}", c.record.image);
            write_atomic(&out.join(&rel), &c.png)?;
            files.insert(rel, sha256_hex(&c.png));
            Ok(())
        };
        for c in &capture.frames {
            save("", c)?;
        }
        for c in &capture.logs {
            save("logs/", c)?;
        }
        let part = Part {
            summary: capture.summary,
            frames: capture.frames.into_iter().map(|c| c.record).collect(),
            logs: capture.logs.into_iter().map(|c| c.record).collect(),
            files,
        };
        write_atomic(&part_path(out, e), &serde_json::to_vec(&part).expect("part serializes"))?;
        bar.inc(1);
        Ok(())
    })?;
    bar.finish_and_clear();
    let mut parts = Vec::with_capacity(episodes.len());
    for e in episodes {
        let p = part_path(out, e);
        let bytes = std::fs::read(&p).at(&p)?;
        let part: Part = serde_json::from_slice(&bytes).map_err(|err| {
            Error::Invalid(format!(
                "{}: unreadable episode part ({err}); delete it to redo the episode",
                p.display()
            ))
        })?;
        parts.push(part);
    }
    let images = parts.iter().flat_map(|p| p.files.clone()).collect();
    let manifest = finish(cfg, out, shard, &parts, images)?;
    std::fs::remove_dir_all(&partial).at(&partial)?;
    remove_stale_temporaries(out)?;
    Ok(manifest)
}

/// Removes temporary files a killed run left behind (see `io::write_atomic`).
fn remove_stale_temporaries(out: &Path) -> Result<()> {
    for sub in ["", "frames", "logs", "logs/frames"] {
        let dir = out.join(sub);
        let Ok(entries) = std::fs::read_dir(&dir) else { continue };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') && name.contains(".tmp") {
                std::fs::remove_file(e.path()).at(e.path())?;
            }
        }
    }
    Ok(())
}

fn part_path(out: &Path, episode: u64) -> PathBuf {
    out.join(PARTIAL).join(format!("{episode:08}.json"))
}

/// Joins episode parts (in episode order) into the label files and writes the
/// manifest over them and the image hashes `files`.
fn finish(
    cfg: &DatasetConfig,
    out: &Path,
    shard: Option<Shard>,
    parts: &[Part],
    mut files: BTreeMap<String, String>,
) -> Result<Manifest> {
    let mut counts = Counts::default();
    for p in parts {
        counts.episodes += 1;
        counts.frames += p.frames.len();
        counts.log_steps += p.logs.len();
        counts.objects += p.frames.iter().map(|f| f.objects.len()).sum::<usize>();
        counts.failed_episodes += usize::from(p.summary.collision.is_some() || p.summary.off_road);
    }
    let outputs = [
        (LABELS, jsonl(parts.iter().flat_map(|p| &p.frames))),
        (LOG_LABELS, jsonl(parts.iter().flat_map(|p| &p.logs))),
        (EPISODES, jsonl(parts.iter().map(|p| &p.summary))),
    ];
    for (name, bytes) in outputs {
        if name == LOG_LABELS && !cfg.logs {
            continue;
        }
        write_atomic(&out.join(name), &bytes)?;
        files.insert(name.to_string(), sha256_hex(&bytes));
    }
    let manifest = Manifest {
        format_version: FORMAT_VERSION,
        generator: format!("bevpilot dataset-gen {}", env!("CARGO_PKG_VERSION")),
        seed: cfg.seed,
        shard,
        counts,
        camera: CameraSpec {
            height_m: cfg.camera.height_m,
            fov_x_deg: cfg.camera.fov_x_deg,
            fov_y_deg: cfg.camera.fov_y_deg,
            width_px: cfg.camera.width_px,
            height_px: cfg.camera.height_px,
        },
        config: cfg.clone(),
        files,
    };
    write_atomic(&out.join(MANIFEST), &json_pretty(&manifest))?;
    Ok(manifest)
}

/// Joins complete sets of shards into one dataset equal to the unsharded one.
pub fn merge(shards: &[PathBuf], out: &Path) -> Result<Manifest> {
    let sets: Vec<Dataset> = shards.iter().map(|d| Dataset::open(d)).collect::<Result<_>>()?;
    let first = &sets
        .first()
        .ok_or_else(|| Error::Invalid("merge needs at least one shard".into()))?
        .manifest;
    let count = first.shard.map_or(1, |s| s.count);
    let mut seen = vec![false; count];
    for (m, dir) in sets.iter().map(|d| &d.manifest).zip(shards) {
        if m.config != first.config {
            return Err(Error::Invalid(format!(
                "{}: config differs from {}",
                dir.display(),
                shards[0].display()
            )));
        }
        let s = m
            .shard
            .ok_or_else(|| Error::Invalid(format!("{}: not a shard (its manifest has no shard)", dir.display())))?;
        if s.count != count || std::mem::replace(&mut seen[s.index], true) {
            return Err(Error::Invalid(format!(
                "{}: shard {}/{} does not fit the set",
                dir.display(),
                s.index,
                s.count
            )));
        }
    }
    if let Some(missing) = seen.iter().position(|s| !s) {
        return Err(Error::Invalid(format!("shard {missing}/{count} is missing")));
    }
    // Episode parts keyed (and so ordered) by episode index.
    let mut parts: BTreeMap<u64, Part> = BTreeMap::new();
    let mut images = BTreeMap::new();
    for ds in &sets {
        for (rel, hash) in ds.manifest.files.iter().filter(|(k, _)| k.ends_with(".png")) {
            let (src, dst) = (ds.dir.join(rel), out.join(rel));
            std::fs::create_dir_all(dst.parent().expect("file in a directory")).at(&dst)?;
            if dst.exists() {
                std::fs::remove_file(&dst).at(&dst)?;
            }
            if std::fs::hard_link(&src, &dst).is_err() {
                std::fs::copy(&src, &dst).at(&src)?;
            }
            images.insert(rel.clone(), hash.clone());
        }
        for summary in ds.episodes()? {
            let part = Part {
                summary,
                frames: Vec::new(),
                logs: Vec::new(),
                files: BTreeMap::new(),
            };
            parts.insert(part.summary.episode, part);
        }
        let logs = if ds.manifest.config.logs {
            ds.logs()?
        } else {
            Vec::new()
        };
        let unknown =
            |r: &FrameRecord| Error::Invalid(format!("{}: record of unknown episode {}", ds.dir.display(), r.episode));
        for r in ds.frames()? {
            parts.get_mut(&r.episode).ok_or_else(|| unknown(&r))?.frames.push(r);
        }
        for r in logs {
            parts.get_mut(&r.episode).ok_or_else(|| unknown(&r))?.logs.push(r);
        }
    }
    let parts: Vec<Part> = parts.into_values().collect();
    finish(&first.config, out, None, &parts, images)
}

/// Rebuilds a dataset from its manifest alone and checks every file is identical.
pub fn regenerate(dir: &Path, out: &Path, show_progress: bool) -> Result<Manifest> {
    let original = Manifest::load(dir)?;
    if original.format_version != FORMAT_VERSION {
        return Err(Error::Invalid(format!(
            "{}: format version {} cannot be regenerated by this build (version {FORMAT_VERSION})",
            dir.join(MANIFEST).display(),
            original.format_version
        )));
    }
    let rebuilt = generate(&original.config, out, original.shard, show_progress)?;
    let differ: Vec<&String> = original
        .files
        .iter()
        .filter(|(k, v)| rebuilt.files.get(*k) != Some(v))
        .map(|(k, _)| k)
        .chain(rebuilt.files.keys().filter(|k| !original.files.contains_key(*k)))
        .collect();
    if !differ.is_empty() {
        return Err(Error::Invalid(format!(
            "regenerated dataset differs from {} in {} files, first: {}",
            dir.display(),
            differ.len(),
            differ[0]
        )));
    }
    Ok(rebuilt)
}

/// A finished dataset opened for reading by later stages.
#[derive(Debug, Clone)]
pub struct Dataset {
    pub dir: PathBuf,
    pub manifest: Manifest,
}

impl Dataset {
    /// Opens `dir`; fails when it has no readable manifest (an unfinished run).
    pub fn open(dir: &Path) -> Result<Self> {
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest: Manifest::load(dir)?,
        })
    }

    /// Detector-frame records, in frame order.
    pub fn frames(&self) -> Result<Vec<FrameRecord>> {
        Ok(read_jsonl(&self.dir.join(LABELS))?)
    }

    /// Driving-log records (every decision), in episode and step order.
    pub fn logs(&self) -> Result<Vec<FrameRecord>> {
        if !self.manifest.config.logs {
            return Err(Error::Invalid(format!(
                "{}: recorded without driving logs",
                self.dir.display()
            )));
        }
        Ok(read_jsonl(&self.dir.join(LOG_LABELS))?)
    }

    /// Episodes held out of every training set (see `record::split`).
    pub fn val_episodes(&self) -> Result<std::collections::BTreeSet<u64>> {
        Ok(self
            .episodes()?
            .into_iter()
            .filter(|e| e.split == crate::schema::Split::Val)
            .map(|e| e.episode)
            .collect())
    }

    pub fn episodes(&self) -> Result<Vec<EpisodeRecord>> {
        Ok(read_jsonl(&self.dir.join(EPISODES))?)
    }

    /// Path of a detector frame's image.
    pub fn frame_image(&self, rec: &FrameRecord) -> PathBuf {
        self.dir.join(&rec.image)
    }

    /// Path of a driving-log step's image.
    pub fn log_image(&self, rec: &FrameRecord) -> PathBuf {
        self.dir.join("logs").join(&rec.image)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bevpilot_core::Preset;

    #[test]
    fn generated_dataset_reads_back() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().join("data");
        let cfg = DatasetConfig {
            frames: 12,
            ..DatasetConfig::preset(Preset::Tiny)
        };
        let m = generate(&cfg, &dir, None, false).unwrap();
        let ds = Dataset::open(&dir).unwrap();
        assert_eq!(ds.manifest, m);
        let frames = ds.frames().unwrap();
        assert_eq!(frames.len(), 12);
        assert!(frames.windows(2).all(|w| w[0].frame < w[1].frame));
        assert!(ds.frame_image(&frames[0]).exists());
        let logs = ds.logs().unwrap();
        assert_eq!(logs.len(), m.counts.log_steps);
        assert!(ds.log_image(&logs[5]).exists());
        assert_eq!(ds.episodes().unwrap().len(), m.counts.episodes);
    }
}
