//! The agent bundle: one self-contained directory that runs with nothing
//! else from the run directory.
//!
//! ```text
//! detector/detector.safetensors, detector/detector.json   the BEV detector
//! camera.json                                              the camera it expects (geometry, size, filter mode)
//! model/                                                   the Int4 decision LM in the GPTQ layout:
//!   model.safetensors, config.json, quantize_config.json,    tokenizer, generation config and the
//!   tokenizer.json, control.json, generation_config.json     control-token spec
//! prompt.json                                              the prompt format: version, input mode, system prompt
//! README.md                                                the model card
//! manifest.json                                            bevpilot version, creation time, sha256 and size of
//!                                                          every other file, each component's metrics, provenance
//! ```
//!
//! `verify` checks every file against the manifest and names the first that
//! is missing or changed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use bevpilot_core::error::IoContext;
use bevpilot_core::io::{sha256_file, write_atomic, write_json};
use bevpilot_core::RunDir;
use dataset_gen::camera::CameraConfig;
use dataset_gen::labels::FilterMode;
use serde::{Deserialize, Serialize};
use sft_lora::prompt::{InputMode, PROMPT_VERSION, SYSTEM};

use crate::error::{Error, Result};

pub const MANIFEST: &str = "manifest.json";
pub const FORMAT: &str = "bevpilot-agent";
pub const FORMAT_VERSION: u32 = 1;
const DETECTOR: &str = "detector";
const MODEL: &str = "model";
const CAMERA: &str = "camera.json";
const PROMPT: &str = "prompt.json";
const CARD: &str = "README.md";

/// What the detector sees: the camera it was trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSpec {
    pub camera: CameraConfig,
    pub filter_mode: FilterMode,
}

/// The prompt format the LM was trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PromptSpec {
    pub prompt_version: u32,
    pub input: InputMode,
    pub system: String,
}

/// One file of the bundle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FileEntry {
    pub sha256: String,
    pub bytes: u64,
}

/// Where the bundle's parts came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    pub dataset_seed: u64,
    /// sha256 of the dataset's manifest (which hashes every frame and label).
    pub dataset_manifest_sha256: String,
    pub train_episodes: usize,
    pub val_episodes: Vec<u64>,
    pub detector_seed: u64,
    pub sft_seed: u64,
    pub gptq: serde_json::Value,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BundleManifest {
    pub format: String,
    pub format_version: u32,
    pub generator: String,
    /// UTC, ISO 8601.
    pub created: String,
    pub prompt_version: u32,
    /// The headline metrics each component reached (its `metrics.json`).
    pub metrics: BTreeMap<String, serde_json::Value>,
    pub provenance: Provenance,
    /// Every file but the manifest, by path relative to the bundle.
    pub files: BTreeMap<String, FileEntry>,
}

/// An opened bundle.
#[derive(Debug, Clone)]
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: BundleManifest,
    pub camera: CameraSpec,
}

impl Bundle {
    /// Opens `dir` (its manifest and camera spec; `verify` checks the files).
    pub fn open(dir: &Path) -> Result<Self> {
        let path = dir.join(MANIFEST);
        let manifest: BundleManifest = bevpilot_core::config::load(&path)?;
        if manifest.format != FORMAT || manifest.format_version != FORMAT_VERSION {
            return Err(Error::Invalid(format!(
                "{}: a `{}` v{} manifest, this build reads `{FORMAT}` v{FORMAT_VERSION}",
                path.display(),
                manifest.format,
                manifest.format_version
            )));
        }
        if manifest.prompt_version != PROMPT_VERSION {
            return Err(Error::Invalid(format!(
                "{}: prompt_version {}: the model was trained on prompts and answers of that format, this build \
                 writes v{PROMPT_VERSION} (retrain with this build: `bevpilot pipeline`)",
                path.display(),
                manifest.prompt_version
            )));
        }
        let camera = bevpilot_core::config::load(&dir.join(CAMERA))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            manifest,
            camera,
        })
    }

    pub fn detector(&self) -> PathBuf {
        self.dir.join(DETECTOR)
    }

    pub fn model(&self) -> PathBuf {
        self.dir.join(MODEL)
    }
}

/// Checks every file of the bundle in `dir` against its manifest; returns
/// how many were checked, or an error naming the first missing or changed one.
pub fn verify(dir: &Path) -> Result<usize> {
    let b = Bundle::open(dir)?;
    for (rel, entry) in &b.manifest.files {
        let p = dir.join(rel);
        if !p.exists() {
            return Err(Error::Invalid(format!(
                "{}: missing (listed in {MANIFEST})",
                p.display()
            )));
        }
        let got = sha256_file(&p)?;
        if got != entry.sha256 {
            return Err(Error::Invalid(format!(
                "{}: changed (sha256 {got}, {MANIFEST} says {})",
                p.display(),
                entry.sha256
            )));
        }
    }
    Ok(b.manifest.files.len())
}

/// The files copied from the run directory: (source, path in the bundle).
fn sources(run: &RunDir) -> Vec<(PathBuf, String)> {
    let mut v = vec![
        (
            run.bev().join(train_bev::detector::WEIGHTS),
            format!("{DETECTOR}/{}", train_bev::detector::WEIGHTS),
        ),
        (
            run.bev().join(train_bev::detector::MANIFEST),
            format!("{DETECTOR}/{}", train_bev::detector::MANIFEST),
        ),
    ];
    for f in [
        bevpilot_core::gptq_format::WEIGHTS,
        "config.json",
        bevpilot_core::gptq_format::QUANTIZE_CONFIG,
        sft_lora::tokenizer::TOKENIZER,
        sft_lora::control::CONTROL,
        "generation_config.json",
    ] {
        v.push((run.gptq().join(f), format!("{MODEL}/{f}")));
    }
    v
}

/// The run directory's files the bundle is made of (the stage's inputs).
pub fn inputs(run: &RunDir) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = sources(run).into_iter().map(|(p, _)| p).collect();
    v.push(run.data().join(dataset_gen::dataset::MANIFEST));
    v.extend(
        ["bev", "sft", "gptq"]
            .iter()
            .map(|s| run.root.join(s).join("metrics.json")),
    );
    v
}

/// The current time, UTC, as `YYYY-MM-DDTHH:MM:SSZ`.
fn utc_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

fn metrics(path: &Path, keys: &[&str]) -> Result<serde_json::Value> {
    let all = bevpilot_core::config::read_json(path)?;
    Ok(keys
        .iter()
        .filter_map(|k| all.get(*k).map(|v| (k.to_string(), v.clone())))
        .collect::<serde_json::Map<_, _>>()
        .into())
}

/// Writes the bundle of `run` into `out`.
pub fn package(run: &RunDir, out: &Path) -> Result<BundleManifest> {
    std::fs::create_dir_all(out).at(out)?;
    for (src, rel) in sources(run) {
        let bytes = std::fs::read(&src).map_err(|e| {
            Error::Invalid(format!(
                "{}: {e} (the bundle is made from a finished run: `bevpilot pipeline`)",
                src.display()
            ))
        })?;
        write_atomic(&out.join(&rel), &bytes)?;
    }
    let ds = dataset_gen::Dataset::open(&run.data())?;
    write_json(
        &out.join(CAMERA),
        &CameraSpec {
            camera: ds.manifest.config.camera.clone(),
            filter_mode: ds.manifest.config.filter_mode,
        },
    )?;
    write_json(
        &out.join(PROMPT),
        &PromptSpec {
            prompt_version: PROMPT_VERSION,
            input: sft_lora::control::ControlSpec::load(&out.join(MODEL))?.input,
            system: SYSTEM.into(),
        },
    )?;
    let mut metrics_of = BTreeMap::new();
    metrics_of.insert(
        "detector".into(),
        metrics(
            &run.bev().join("metrics.json"),
            &["scope", "recall", "precision", "position_error_m", "size_error_m"],
        )?,
    );
    metrics_of.insert(
        "sft".into(),
        metrics(
            &run.sft().join("metrics.json"),
            &[
                "maneuver_accuracy",
                "macro_maneuver_accuracy",
                "speed_mae_mps",
                "steer_mae",
                "perplexity",
            ],
        )?,
    );
    metrics_of.insert(
        "gptq".into(),
        metrics(
            &run.gptq().join("metrics.json"),
            &[
                "perplexity",
                "perplexity_increase_pct",
                "bits_per_weight",
                "weight_bytes",
                "agreement",
            ],
        )?,
    );
    let bev_cfg = bevpilot_core::config::read_json(&run.bev().join("config.json"))?;
    let sft_cfg = bevpilot_core::config::read_json(&run.sft().join("train.json"))?;
    let gptq_cfg = bevpilot_core::config::read_json(&run.gptq().join(bevpilot_core::gptq_format::QUANTIZE_CONFIG))?;
    let episodes = ds.episodes()?;
    let val: Vec<u64> = ds.val_episodes()?.into_iter().collect();
    let provenance = Provenance {
        dataset_seed: ds.manifest.seed,
        dataset_manifest_sha256: sha256_file(&run.data().join(dataset_gen::dataset::MANIFEST))?,
        train_episodes: episodes.len() - val.len(),
        val_episodes: val,
        detector_seed: bev_cfg["seed"].as_u64().unwrap_or(0),
        sft_seed: sft_cfg["seed"].as_u64().unwrap_or(0),
        gptq: gptq_cfg,
    };
    let mut manifest = BundleManifest {
        format: FORMAT.into(),
        format_version: FORMAT_VERSION,
        generator: format!("bevpilot {}", env!("CARGO_PKG_VERSION")),
        created: utc_now(),
        prompt_version: PROMPT_VERSION,
        metrics: metrics_of,
        provenance,
        files: BTreeMap::new(),
    };
    write_atomic(&out.join(CARD), model_card(&manifest).as_bytes())?;
    let mut rels: Vec<String> = sources(run).into_iter().map(|(_, r)| r).collect();
    rels.extend([CAMERA, PROMPT, CARD].map(String::from));
    for rel in rels {
        let p = out.join(&rel);
        let bytes = std::fs::metadata(&p).at(&p)?.len();
        manifest.files.insert(
            rel,
            FileEntry {
                sha256: sha256_file(&p)?,
                bytes,
            },
        );
    }
    write_json(&out.join(MANIFEST), &manifest)?;
    Ok(manifest)
}

/// The model card: what the agent is, what it was trained on, how good each part is.
fn model_card(m: &BundleManifest) -> String {
    let pretty = |v: &serde_json::Value| serde_json::to_string_pretty(v).unwrap_or_default();
    let p = &m.provenance;
    format!(
        "# bevpilot agent\n\n\
         A closed-loop driving agent: a BEV vehicle detector on a top-down camera, a tracker that places the \
         detections on the road, and a small decoder LM (Int4, GPTQ layout) that reads the structured scene \
         (prompt format v{pv}) and answers with a maneuver, a target-speed token, a steering token and a reason. \
         Made by {gen} on {created}.\n\n\
         ## Use\n\n```sh\nbevpilot deploy verify DIR\nbevpilot deploy run --bundle DIR --scenario overtaking --seed 1 --out ep.gif\n\
         bevpilot deploy serve --bundle DIR\n```\n\n\
         In Rust: `deploy::Agent::load(DIR)?.act(&observation)`.\n\n\
         ## Training data\n\n\
         Simulated highway traffic (dataset seed {seed}, manifest sha256 `{mh}`): {te} training episodes; \
         episodes {val:?} held out of every training set.\n\n\
         ## Components and their held-out metrics\n\n\
         Detector (seed {ds}):\n```json\n{det}\n```\n\nDecision LM after LoRA SFT (seed {ss}):\n```json\n{sft}\n```\n\n\
         GPTQ Int4:\n```json\n{gptq}\n```\n\n\
         ## Limits\n\nTrained and evaluated only in bevpilot's own simulator (three-lane roads, its traffic \
         models, its camera and weather). Not for real vehicles.\n",
        pv = m.prompt_version,
        gen = m.generator,
        created = m.created,
        seed = p.dataset_seed,
        mh = p.dataset_manifest_sha256,
        te = p.train_episodes,
        val = p.val_episodes,
        ds = p.detector_seed,
        ss = p.sft_seed,
        det = pretty(&m.metrics["detector"]),
        sft = pretty(&m.metrics["sft"]),
        gptq = pretty(&m.metrics["gptq"]),
    )
}

#[cfg(test)]
mod tests {
    use super::utc_now;

    #[test]
    fn the_creation_time_is_an_iso_date() {
        let t = utc_now();
        assert_eq!(t.len(), 20, "{t}");
        assert!(
            t.starts_with("20") && t.ends_with('Z') && t.as_bytes()[10] == b'T',
            "{t}"
        );
    }
}
