//! `bevpilot sft-lora data`: one chat record per logged decision,
//! `{"messages": [system, user, assistant], ...structured fields}`, the user
//! message being the scene prompt and the assistant message the expert's
//! answer in control tokens. Split into train / val by episode.

use std::collections::BTreeMap;
use std::path::Path;

use bevpilot_core::seeds::derive;
use dataset_gen::schema::FrameRecord;
use dataset_gen::sim::expert::ExpertControl;
use dataset_gen::Dataset;
use image::RgbImage;
use serde::{Deserialize, Serialize};
use train_bev::{Detection, Detector};

use crate::control::ControlSpace;
use crate::error::{Error, Result};
use crate::prompt::{InputMode, Scene, PROMPT_VERSION, SYSTEM};
use crate::scenes::{gt_scene, track, SceneSource};

pub const TRAIN: &str = "train.jsonl";
pub const VAL: &str = "val.jsonl";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Message {
    pub role: String,
    pub content: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SftRecord {
    pub messages: Vec<Message>,
    pub episode: u64,
    pub step: u32,
    pub source: SceneSource,
    pub input: InputMode,
    pub prompt_version: u32,
    pub scene: Scene,
    /// The expert's decision the answer encodes.
    pub control: ExpertControl,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DataOptions {
    pub source: SceneSource,
    pub input: InputMode,
    pub val_fraction: f64,
    pub seed: u64,
    pub space: ControlSpace,
}

/// Counts and prompt lengths of a written split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataStats {
    pub train: usize,
    pub val: usize,
    pub train_episodes: usize,
    pub val_episodes: usize,
    pub mean_prompt_chars: f64,
    pub mean_agents: f64,
    pub options: DataOptions,
}

fn record(rec: &FrameRecord, scene: Scene, opts: &DataOptions) -> SftRecord {
    let msg = |role: &str, content: String| Message {
        role: role.into(),
        content,
    };
    SftRecord {
        messages: vec![
            msg("system", SYSTEM.into()),
            msg("user", scene.prompt(opts.input)),
            msg("assistant", opts.space.encode(&rec.control)),
        ],
        episode: rec.episode,
        step: rec.step,
        source: opts.source,
        input: opts.input,
        prompt_version: PROMPT_VERSION,
        scene,
        control: rec.control,
    }
}

/// Scenes of every logged decision, in log order.
pub fn scenes(
    ds: &Dataset,
    logs: &[FrameRecord],
    detector: Option<&Detector>,
    source: SceneSource,
) -> Result<Vec<Scene>> {
    match source {
        SceneSource::Gt => Ok(logs.iter().map(gt_scene).collect()),
        SceneSource::Detector => {
            let det = detector.ok_or_else(|| {
                Error::Invalid("scenes from the detector need a trained detector (or use --scenes gt)".into())
            })?;
            let dt = 1.0 / ds.manifest.config.sim.decision_hz as f64;
            let mut out = Vec::with_capacity(logs.len());
            let mut previous: Option<(u64, Vec<Detection>)> = None;
            for chunk in logs.chunks(32) {
                let imgs: Vec<RgbImage> = chunk
                    .iter()
                    .map(|r| train_bev::data::read_png(&ds.log_image(r)))
                    .collect::<std::result::Result<_, _>>()?;
                let refs: Vec<&RgbImage> = imgs.iter().collect();
                for (rec, dets) in chunk.iter().zip(det.detect_batch(&refs)?) {
                    let prev = previous
                        .as_ref()
                        .filter(|(e, _)| *e == rec.episode)
                        .map(|(_, d)| d.as_slice());
                    let agents = track(&dets, prev, dt);
                    out.push(Scene {
                        agents,
                        ..gt_scene(rec)
                    });
                    previous = Some((rec.episode, dets));
                }
            }
            Ok(out)
        }
    }
}

/// Builds the records and splits them by episode.
pub fn build(
    ds: &Dataset,
    detector: Option<&Detector>,
    opts: &DataOptions,
) -> Result<(Vec<SftRecord>, Vec<SftRecord>)> {
    let logs = ds.logs()?;
    let scenes = scenes(ds, &logs, detector, opts.source)?;
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (rec, scene) in logs.iter().zip(scenes) {
        let draw = derive(opts.seed, &[0x5f7, rec.episode]) as f64 / u64::MAX as f64;
        let r = record(rec, scene, opts);
        if draw < opts.val_fraction {
            val.push(r)
        } else {
            train.push(r)
        }
    }
    if val.is_empty() && !train.is_empty() {
        // Too few episodes for the draw: hold out the last one.
        let last = train.last().map(|r| r.episode).unwrap_or(0);
        let (v, t): (Vec<_>, Vec<_>) = train.into_iter().partition(|r| r.episode == last);
        (train, val) = (t, v);
    }
    Ok((train, val))
}

/// Writes `train.jsonl`, `val.jsonl` and `stats.json` into `dir`.
pub fn write(dir: &Path, train: &[SftRecord], val: &[SftRecord], opts: &DataOptions) -> Result<DataStats> {
    std::fs::create_dir_all(dir).map_err(crate::error::io_at(dir))?;
    bevpilot_core::io::write_atomic(&dir.join(TRAIN), &bevpilot_core::io::jsonl(train))?;
    bevpilot_core::io::write_atomic(&dir.join(VAL), &bevpilot_core::io::jsonl(val))?;
    let episodes = |v: &[SftRecord]| {
        v.iter()
            .map(|r| r.episode)
            .collect::<std::collections::BTreeSet<_>>()
            .len()
    };
    let all: Vec<&SftRecord> = train.iter().chain(val).collect();
    let n = all.len().max(1) as f64;
    let stats = DataStats {
        train: train.len(),
        val: val.len(),
        train_episodes: episodes(train),
        val_episodes: episodes(val),
        mean_prompt_chars: all.iter().map(|r| r.messages[1].content.len() as f64).sum::<f64>() / n,
        mean_agents: all.iter().map(|r| r.scene.agents.len() as f64).sum::<f64>() / n,
        options: *opts,
    };
    bevpilot_core::io::write_atomic(&dir.join("stats.json"), &bevpilot_core::io::json_pretty(&stats))?;
    Ok(stats)
}

/// Maneuver counts of a split, for the command's summary.
pub fn maneuver_counts(records: &[SftRecord]) -> BTreeMap<String, usize> {
    let mut m = BTreeMap::new();
    for r in records {
        let k = bevpilot_core::config::variant_name(&r.control.maneuver);
        *m.entry(k).or_insert(0) += 1;
    }
    m
}
