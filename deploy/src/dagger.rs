//! DAgger rounds (Ross, Gordon & Bagnell 2011): the agent drives, the expert
//! labels every state it visits, and the labelled states join the training
//! records of the next fine-tune.
//!
//! Imitation data holds only the expert's own states. An agent that brakes
//! late or drifts meets states the expert never visits (a lead 8 m ahead
//! closing at 5 m/s) and has never seen what to do there. A round drives the
//! deployed agent (Int4 W4A8, measured latency, no safety layer) on seeds of
//! its own, disjoint from the dataset's and recorded so the evaluation
//! keeps apart from them, and records at every decision the prompt of the
//! scene the agent perceived with the expert's answer on that scene (its
//! undisturbed decision, labelled as the dataset's records are by default). An episode ends at
//! its first collision, as in the evaluation: the seconds before it are what
//! the agent has to learn.
//!
//! The round's records (`RUN/dagger/R/sft/data`) are every on-policy record
//! so far plus evenly spaced expert records, `expert_per_record` for each.
//! The round's fine-tune starts from the run's SFT model on them
//! ([`FineTuneFrom::Sft`], as the original DAgger retrains each policy on
//! the aggregate) or from the previous round's model
//! ([`FineTuneFrom::Previous`], one more LoRA on the last merged model).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use bevpilot_core::error::IoContext;
use bevpilot_core::seeds::derive;
use serde::{Deserialize, Serialize};
use sft_lora::control::ControlSpec;
use sft_lora::sftdata::{self, DataOptions, DataStats, LabelSource, SftRecord, TRAIN, VAL};

use crate::agent::Method;
use crate::closed_loop::drive;
use crate::error::{Error, Result};
use crate::eval::{self, episode_of, EvalConfig, Sources};

/// The file beside a round's records that lists its episodes' seeds.
pub const DAGGER_JSON: &str = "dagger.json";
/// Episode ids of on-policy records start here (the dataset's are its indices).
pub const EPISODE_BASE: u64 = 1 << 40;

/// One round's settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DaggerConfig {
    /// Episodes the agent drives per task.
    pub episodes_per_task: usize,
    /// Expert records kept beside each on-policy record.
    pub expert_per_record: f64,
    /// Master seed of the rounds' episodes.
    pub seed: u64,
}

/// The model a round's fine-tune starts from. Round 1 starts from the run's
/// SFT model either way.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FineTuneFrom {
    /// The run's SFT model, every round.
    Sft,
    /// The previous round's merged model.
    Previous,
}

impl FineTuneFrom {
    /// The merged model a round's fine-tune starts from, where `run` is the
    /// run directory and `prev` the previous round's (or `run` in round 1).
    pub fn base(self, run: &bevpilot_core::RunDir, prev: &bevpilot_core::RunDir) -> PathBuf {
        match self {
            Self::Sft => run.sft_merged(),
            Self::Previous => prev.sft_merged(),
        }
    }
}

/// What the rounds so far drove, saved as `dagger.json`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
pub struct DaggerLog {
    pub rounds: Vec<RoundLog>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoundLog {
    pub round: u32,
    /// Every episode's seed (the evaluation refuses these).
    pub seeds: Vec<u64>,
    pub episodes: usize,
    pub collisions: usize,
    /// On-policy records this round added.
    pub records: usize,
}

impl DaggerLog {
    /// The log beside the records in `data`, empty where there is none.
    pub fn load(data: &Path) -> Result<Self> {
        let path = data.join(DAGGER_JSON);
        if !path.exists() {
            return Ok(Self::default());
        }
        Ok(bevpilot_core::config::load(&path)?)
    }

    pub fn seeds(&self) -> BTreeSet<u64> {
        self.rounds.iter().flat_map(|r| r.seeds.iter().copied()).collect()
    }
}

/// The evaluation configuration a round drives with: one group of
/// `episodes_per_task` per task, the deployed agent, seeds of its own.
fn round_config(cfg: &DaggerConfig, round: u32, eval_cfg: &EvalConfig) -> EvalConfig {
    EvalConfig {
        methods: vec![Method::Int4W4a8],
        with_safety: false,
        groups: 1,
        trials_per_group: cfg.episodes_per_task,
        seed: derive(cfg.seed, &[0xda99e5, round as u64]),
        ..eval_cfg.clone()
    }
}

/// Drives round `round`'s episodes with the bundle's agent and labels every
/// decision with the expert. `on_episode(done, total)` reports progress.
pub fn collect(
    cfg: &DaggerConfig,
    round: u32,
    eval_cfg: &EvalConfig,
    src: &Sources,
    on_episode: &(dyn Fn(usize, usize) + Sync),
) -> Result<(Vec<SftRecord>, RoundLog)> {
    let rc = round_config(cfg, round, eval_cfg);
    let spec = ControlSpec::load(&src.bundle.model())?;
    let opts = DataOptions {
        source: sft_lora::scenes::SceneSource::Detector,
        input: spec.input,
        train_stride: 1,
        // The records' steering comes from the run's `spec`; these only
        // name the options.
        steer_reference: Default::default(),
        steer_fit: Default::default(),
        // The expert's rule on the scene the agent perceived, as the
        // dataset's records are labelled by default.
        labels: LabelSource::Scene,
        closing: Default::default(),
    };
    let jobs: Vec<_> = rc.jobs().into_iter().enumerate().collect();
    let seeds: Vec<u64> = jobs.iter().map(|(_, j)| rc.episode_seed(j.task, j.index)).collect();
    if let Some(s) = seeds.iter().find(|s| src.training_seeds.contains(s)) {
        return Err(Error::Invalid(format!(
            "DAgger round {round}: episode seed {s} is a dataset episode's; choose another seed"
        )));
    }
    let collisions = Mutex::new(0usize);
    let per_episode = eval::in_parallel(
        &jobs,
        src,
        &|job, agent| {
            let (mut ep, loop_cfg, seed) = episode_of(&rc, src, job.task, job.index);
            let id = EPISODE_BASE + ((round as u64) << 20) + (job.task as u64) * 4096 + job.index as u64;
            let params = dataset_gen::sim::ExpertParams::new(&ep.world.cfg.ego);
            let mut recs = Vec::new();
            let mut on = |_: Option<&image::RgbImage>, rec: &dataset_gen::schema::FrameRecord, d: &crate::Decision| {
                if let Some(scene) = &d.scene {
                    let mut r = sftdata::record(rec, scene.clone(), &opts, &spec, &params);
                    (r.episode, r.step) = (id, recs.len() as u32);
                    recs.push(r);
                }
            };
            let log = drive(
                &mut ep,
                agent,
                &src.bundle.camera.camera,
                rc.weather,
                eval::render_seed(seed),
                &loop_cfg,
                Some(&mut on),
            )?;
            if log.collision.is_some() {
                *collisions.lock().expect("lock") += 1;
            }
            Ok(recs)
        },
        on_episode,
    )?;
    let records: Vec<SftRecord> = per_episode.into_iter().flatten().collect();
    let log = RoundLog {
        round,
        seeds,
        episodes: jobs.len(),
        collisions: collisions.into_inner().expect("lock"),
        records: records.len(),
    };
    Ok((records, log))
}

/// Writes round `log.round`'s records into `out`: the previous records'
/// on-policy part (`prev`, the dataset's or an earlier round's), the new
/// ones, and `expert_per_record` expert records for each, evenly spaced
/// over the dataset's records (`expert`, the run's own SFT data, so the
/// share holds in every round rather than shrinking to the previous
/// round's sample); the validation split and the control spec unchanged.
pub fn write_round(
    prev: &Path,
    expert: &Path,
    out: &Path,
    new: Vec<SftRecord>,
    log: RoundLog,
    cfg: &DaggerConfig,
) -> Result<DataStats> {
    let train = sft_lora::stage::read_records(prev, TRAIN)?;
    let val = sft_lora::stage::read_records(prev, VAL)?;
    let spec = ControlSpec::load(prev)?;
    let stats: DataStats = bevpilot_core::config::load(&prev.join("stats.json"))?;
    // Round 1 aggregates onto the expert's own records: read them once.
    let expert = if expert == prev {
        train.clone()
    } else {
        sft_lora::stage::read_records(expert, TRAIN)?
    };
    let records = aggregate(train, new, expert, cfg.expert_per_record, |r| r.episode);
    let written = sftdata::write(
        out,
        &records,
        &val,
        &stats.options,
        &spec,
        stats.lead_reasons_without_lead,
    )?;
    let mut dagger = DaggerLog::load(prev)?;
    dagger.rounds.push(log);
    bevpilot_core::io::write_json(&out.join(DAGGER_JSON), &dagger)?;
    Ok(written)
}

/// A round's training records: the on-policy ones among `prev` (episode
/// ids from [`EPISODE_BASE`]) and `new`, after `per_record` evenly spaced
/// expert records (ids under it) of `expert` for each.
fn aggregate<T: Clone>(prev: Vec<T>, new: Vec<T>, expert: Vec<T>, per_record: f64, episode: fn(&T) -> u64) -> Vec<T> {
    let mut on_policy: Vec<T> = prev.into_iter().filter(|r| episode(r) >= EPISODE_BASE).collect();
    on_policy.extend(new);
    let expert: Vec<T> = expert.into_iter().filter(|r| episode(r) < EPISODE_BASE).collect();
    let keep = (per_record * on_policy.len() as f64).round() as usize;
    let mut records = sftdata::evenly_spaced(&expert, keep.max(1));
    records.extend(on_policy);
    records
}

/// The run directory of round `round` of `run`: `RUN/dagger/ROUND`, with
/// the dataset and the detector linked from `run`.
pub fn round_dir(run: &bevpilot_core::RunDir, round: u32) -> Result<bevpilot_core::RunDir> {
    let root: PathBuf = run.root.join("dagger").join(round.to_string());
    std::fs::create_dir_all(&root).at(&root)?;
    let dir = bevpilot_core::RunDir::new(root);
    for (link, target) in [(dir.data(), run.data()), (dir.bev(), run.bev())] {
        if link.exists() {
            continue;
        }
        let target = std::fs::canonicalize(&target).at(&target)?;
        link_dir(&target, &link).at(&link)?;
    }
    Ok(dir)
}

#[cfg(unix)]
fn link_dir(target: &Path, link: &Path) -> std::io::Result<()> {
    std::os::unix::fs::symlink(target, link)
}

#[cfg(not(unix))]
fn link_dir(target: &Path, link: &Path) -> std::io::Result<()> {
    std::os::windows::fs::symlink_dir(target, link)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Round 2 keeps `per_record` expert records for each on-policy one of
    /// both rounds, drawn from the dataset's records: its previous round
    /// holds fewer expert records than that, which must not cap the share.
    #[test]
    fn the_expert_share_holds_in_every_round() {
        let id = |x: &u64| *x;
        let dataset: Vec<u64> = (0..1000).collect();
        let round1: Vec<u64> = (0..100).map(|i| EPISODE_BASE + i).collect();
        let one = aggregate(dataset.clone(), round1, dataset.clone(), 0.5, id);
        assert_eq!(one.iter().filter(|&&e| e < EPISODE_BASE).count(), 50);
        assert_eq!(one.len(), 150);

        let round2: Vec<u64> = (0..300).map(|i| EPISODE_BASE + (1 << 20) + i).collect();
        let two = aggregate(one.clone(), round2, dataset, 0.5, id);
        let (on, expert): (Vec<u64>, Vec<u64>) = two.iter().partition(|&&e| e >= EPISODE_BASE);
        assert_eq!(on.len(), 400, "both rounds' on-policy records");
        assert_eq!(expert.len(), 200, "0.5 per on-policy record, more than round 1 held");
        assert_eq!(expert.iter().collect::<BTreeSet<_>>().len(), 200, "distinct records");
        assert!(expert.iter().any(|&e| e >= 500), "spread over the whole dataset");
    }
}
