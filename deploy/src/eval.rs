//! `deploy eval`: closed-loop trials in groups, on seeds disjoint from every
//! training seed, episodes run in parallel over the cores; statistics over
//! the groups (mean, SD, 95 % CI, Welch's t-test between methods); shards
//! for many machines and a merge.
//!
//! Output: `eval.json` (the configuration, the seeds, every episode's
//! metrics and decision latencies: enough to recompute every table) and
//! `eval.md` (the tables).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use bevpilot_core::config::variant_name;
use bevpilot_core::error::IoContext;
use bevpilot_core::seeds::derive;
use bevpilot_core::stats::{quantile, summary, welch};
use dataset_gen::camera::Weather;
use dataset_gen::sim::{Density, Episode, EpisodeSpec, ScenarioConfig, ScenarioKind};
use dataset_gen::Shard;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Method, Safety, Settings};
use crate::bundle::Bundle;
use crate::closed_loop::{drive, EpisodeLog, Latency, LoopConfig};
use crate::error::{Error, Result};
use crate::metrics::{episode_metrics, EpisodeMetrics, Failure};

/// What an evaluation runs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalConfig {
    pub tasks: Vec<ScenarioKind>,
    pub methods: Vec<Method>,
    /// Also run every method with the safety layer on (reported beside the headline).
    pub with_safety: bool,
    pub groups: usize,
    pub trials_per_group: usize,
    pub latency: Latency,
    pub weather: Weather,
    /// Master seed of the evaluation episodes.
    pub seed: u64,
    /// Episode length per task [s].
    pub duration_s: BTreeMap<String, f64>,
    pub period_s: f64,
    /// How every agent decodes and carries out its answers (flattened:
    /// the same keys as before the settings had a type of their own).
    #[serde(flatten)]
    pub agent: Settings,
}

impl EvalConfig {
    /// The preset's trials: `groups` x `trials` per task.
    pub fn new(groups: usize, trials: usize, seed: u64) -> Self {
        Self {
            tasks: ScenarioKind::ALL.to_vec(),
            methods: vec![Method::Int4W4a8, Method::Expert],
            with_safety: false,
            groups,
            trials_per_group: trials,
            latency: Latency::Measured,
            weather: Weather::Clear,
            seed,
            duration_s: ScenarioKind::ALL
                .iter()
                .map(|&k| {
                    let d = if k == ScenarioKind::CarFollowing { 30.0 } else { 40.0 };
                    (variant_name(&k), d)
                })
                .collect(),
            period_s: 0.1,
            agent: Settings::default(),
        }
    }

    pub fn trials(&self) -> usize {
        self.groups * self.trials_per_group
    }

    fn duration(&self, kind: ScenarioKind) -> f64 {
        self.duration_s.get(&variant_name(&kind)).copied().unwrap_or(40.0)
    }

    /// The seed of trial `i` of `kind`.
    pub fn episode_seed(&self, kind: ScenarioKind, i: usize) -> u64 {
        derive(self.seed, &[0xe7a1, kind as u64, i as u64])
    }

    /// Every (variant, task, trial) in a fixed order.
    pub(crate) fn jobs(&self) -> Vec<Job> {
        let mut v = Vec::new();
        for &method in &self.methods {
            for safety in [false, true] {
                if safety && !self.with_safety {
                    continue;
                }
                for &task in &self.tasks {
                    for i in 0..self.trials() {
                        v.push(Job {
                            method,
                            safety,
                            task,
                            index: i,
                        });
                    }
                }
            }
        }
        v
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Job {
    pub method: Method,
    pub safety: bool,
    pub task: ScenarioKind,
    pub index: usize,
}

/// One evaluated episode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeResult {
    /// The method, `+safety` when the safety layer was on.
    pub method: String,
    pub task: ScenarioKind,
    pub index: usize,
    pub group: usize,
    pub seed: u64,
    pub density: Density,
    #[serde(flatten)]
    pub metrics: EpisodeMetrics,
    /// Every decision's latency by stage [ms], for the latency tables.
    pub render_ms: Vec<f32>,
    pub detect_ms: Vec<f32>,
    pub lm_ms: Vec<f32>,
    pub total_ms: Vec<f32>,
}

/// Summary statistics of one (method, task).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Cell {
    pub trials: usize,
    pub groups: usize,
    pub success_rate: f64,
    pub success_sd: f64,
    pub success_ci95: [f64; 2],
    pub collision_rate: f64,
    pub offroad_rate: f64,
    /// No crash, the task's criterion not met.
    pub timeout_rate: f64,
    pub failures: BTreeMap<String, usize>,
    pub progress_m: f64,
    pub avg_jerk_mps3: f64,
    pub comfort_share: f64,
    /// The share of time over the set speed (`metrics::SPEEDING_MARGIN_MPS`);
    /// 0 in reports written before it existed.
    #[serde(default)]
    pub over_set_share: f64,
    /// The smallest over all episodes [s].
    pub min_ttc_s: Option<f64>,
    /// Mean over the episodes that have a value.
    pub lane_rms_m: Option<f64>,
    /// Decision latency, render + detect + LM [ms].
    pub latency_ms: Quantiles,
    pub render_ms: Quantiles,
    pub detect_ms: Quantiles,
    pub lm_ms: Quantiles,
    pub decision_hz: f64,
    pub interventions: usize,
    /// Of the interventions, lane changes held back (0 in reports written
    /// before the count existed).
    #[serde(default)]
    pub lane_holds: usize,
    /// Welch's test of the group success rates against the deployed agent's.
    pub vs_int4_w4a8: Option<crate::eval::Comparison>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Quantiles {
    pub p50: f64,
    pub p99: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Comparison {
    /// Welch's t; None when it is infinite (both sides constant and different, p = 0).
    pub t: Option<f64>,
    pub df: f64,
    pub p: f64,
}

/// `eval.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub config: EvalConfig,
    /// The evaluation seeds by task, checked disjoint from every training episode's seed.
    pub seeds: BTreeMap<String, Vec<u64>>,
    pub disjoint_from_training: bool,
    pub bundle: String,
    /// The shard this file holds (None: the whole evaluation).
    pub shard: Option<Shard>,
    pub peak_rss_mb: f64,
    /// Wall-clock time of this run [s]: without the episodes it resumed.
    pub wall_s: f64,
    /// Episodes taken from a stopped run of the same evaluation
    /// (`crate::checkpoint`) rather than driven in this one; written only
    /// when there were some.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub resumed_episodes: usize,
    pub methods: BTreeMap<String, BTreeMap<String, Cell>>,
    pub episodes: Vec<EpisodeResult>,
}

/// Where the evaluation's agents come from.
pub struct Sources<'a> {
    pub bundle: &'a Bundle,
    /// The FP32 model for the FP32 methods.
    pub fp32: Option<&'a Path>,
    /// Training episode seeds (the dataset's), to keep the evaluation apart from them.
    pub training_seeds: &'a BTreeSet<u64>,
    pub scenario: &'a ScenarioConfig,
    pub threads: usize,
    /// Every agent's settings.
    pub agent: Settings,
}

fn method_label(m: Method, safety: bool) -> String {
    if safety {
        format!("{}+safety", m.name())
    } else {
        m.name()
    }
}

/// Runs the evaluation (or shard `shard` of it); `on_episode(done, total)` reports progress.
///
/// With `checkpoint` (a directory, [`crate::checkpoint`]), every finished
/// episode is saved there as it ends, and the episodes already saved there
/// (by a run of the same evaluation that was stopped) are taken as they are
/// instead of being driven again.
pub fn run(
    cfg: &EvalConfig,
    src: &Sources,
    shard: Option<Shard>,
    checkpoint: Option<&Path>,
    on_episode: &(dyn Fn(usize, usize) + Sync),
) -> Result<EvalReport> {
    let start = std::time::Instant::now();
    // The peak is the evaluation's own, not that of the stages a pipeline
    // ran before it in this process (where the platform can reset it).
    bevpilot_core::memory::reset_peak();
    let mut seeds = BTreeMap::new();
    for &task in &cfg.tasks {
        let s: Vec<u64> = (0..cfg.trials()).map(|i| cfg.episode_seed(task, i)).collect();
        if let Some(clash) = s.iter().find(|x| src.training_seeds.contains(x)) {
            return Err(Error::Invalid(format!(
                "evaluation seed {clash} is a training episode's seed: choose another --seed"
            )));
        }
        seeds.insert(variant_name(&task), s);
    }
    let jobs: Vec<(usize, Job)> = cfg
        .jobs()
        .into_iter()
        .enumerate()
        .filter(|(i, _)| shard.is_none_or(|s| i % s.count == s.index))
        .collect();
    let mut saved = match checkpoint {
        Some(dir) => crate::checkpoint::load(dir)?,
        None => BTreeMap::new(),
    };
    let mut episodes: Vec<(usize, EpisodeResult)> = Vec::new();
    let mut todo = Vec::new();
    for (i, job) in jobs {
        let key = crate::checkpoint::key(&method_label(job.method, job.safety), job.task, job.index);
        match saved.remove(&key) {
            Some(r) if r.seed == cfg.episode_seed(job.task, job.index) => episodes.push((i, r)),
            _ => todo.push((i, job)),
        }
    }
    let resumed = episodes.len();
    let work = |job: &Job, agent: &mut Agent| -> Result<EpisodeResult> {
        let r = run_job(cfg, src, job, agent)?;
        if let Some(dir) = checkpoint {
            crate::checkpoint::save(dir, &r)?;
        }
        Ok(r)
    };
    let progress = |done: usize, total: usize| on_episode(resumed + done, resumed + total);
    on_episode(resumed, resumed + todo.len());
    let driven = in_parallel(&todo, src, &work, &progress)?;
    episodes.extend(todo.iter().map(|(i, _)| *i).zip(driven));
    episodes.sort_by_key(|(i, _)| *i);
    let episodes = episodes.into_iter().map(|(_, r)| r).collect();
    let mut report = EvalReport {
        config: cfg.clone(),
        seeds,
        disjoint_from_training: true,
        bundle: src.bundle.dir.display().to_string(),
        shard,
        peak_rss_mb: bevpilot_core::memory::peak_rss() / 1e6,
        wall_s: start.elapsed().as_secs_f64(),
        resumed_episodes: resumed,
        methods: BTreeMap::new(),
        episodes,
    };
    report.methods = tables(&report);
    Ok(report)
}

/// Runs `work` on every job over `src.threads` workers, each keeping one
/// agent per (method, safety); the results in job order. The first error
/// stops every worker and is returned.
pub(crate) fn in_parallel<T: Send>(
    jobs: &[(usize, Job)],
    src: &Sources,
    work: &(dyn Fn(&Job, &mut Agent) -> Result<T> + Sync),
    on_episode: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<T>> {
    let total = jobs.len();
    let done = Mutex::new(0usize);
    let results: Mutex<Vec<(usize, T)>> = Mutex::new(Vec::with_capacity(total));
    let workers = src.threads.max(1).min(total.max(1));
    let failure: Mutex<Option<Error>> = Mutex::new(None);
    std::thread::scope(|scope| {
        for w in 0..workers {
            let (results, done, failure) = (&results, &done, &failure);
            scope.spawn(move || {
                let mut agents: BTreeMap<(Method, bool), Agent> = BTreeMap::new();
                for (i, job) in jobs.iter().skip(w).step_by(workers) {
                    if failure.lock().expect("lock").is_some() {
                        return;
                    }
                    let r = (|| -> Result<T> {
                        let agent = match agents.entry((job.method, job.safety)) {
                            std::collections::btree_map::Entry::Occupied(e) => e.into_mut(),
                            std::collections::btree_map::Entry::Vacant(e) => {
                                let mut a = Agent::load_method(src.bundle, job.method, src.fp32, 1)?;
                                a.safety = job.safety.then(Safety::default);
                                a.configure(src.agent);
                                e.insert(a)
                            }
                        };
                        work(job, agent)
                    })();
                    match r {
                        Ok(res) => results.lock().expect("lock").push((*i, res)),
                        Err(e) => {
                            *failure.lock().expect("lock") = Some(e);
                            return;
                        }
                    }
                    let mut d = done.lock().expect("lock");
                    *d += 1;
                    on_episode(*d, total);
                }
            });
        }
    });
    if let Some(e) = failure.into_inner().expect("lock") {
        return Err(e);
    }
    let mut results = results.into_inner().expect("lock");
    results.sort_by_key(|(i, _)| *i);
    Ok(results.into_iter().map(|(_, r)| r).collect())
}

/// The camera noise seed of the episode with seed `seed` (`deploy run
/// --seed` uses it too, so an evaluated episode replays exactly).
pub fn render_seed(seed: u64) -> u64 {
    derive(seed, &[0x7e4])
}

/// Trial `index` of `task` as the evaluation drives it: the episode, the
/// loop's settings and the episode seed.
pub(crate) fn episode_of(
    cfg: &EvalConfig,
    src: &Sources,
    task: ScenarioKind,
    index: usize,
) -> (Episode, LoopConfig, u64) {
    let seed = cfg.episode_seed(task, index);
    let spec = EpisodeSpec {
        index: index as u64,
        seed,
        kind: task,
        density: Density::ALL[index % Density::ALL.len()],
    };
    let duration = cfg.duration(task);
    let scenario = ScenarioConfig {
        duration_s: duration,
        ..src.scenario.clone()
    };
    let cam = &src.bundle.camera;
    let ep = Episode::new(&scenario, spec, cam.camera.view(), cam.filter_mode);
    let loop_cfg = LoopConfig {
        latency: cfg.latency,
        period_s: cfg.period_s,
        duration_s: duration,
    };
    (ep, loop_cfg, seed)
}

fn run_job(cfg: &EvalConfig, src: &Sources, job: &Job, agent: &mut Agent) -> Result<EpisodeResult> {
    let (mut ep, loop_cfg, seed) = episode_of(cfg, src, job.task, job.index);
    let density = ep.spec.density;
    let cam = &src.bundle.camera;
    let log: EpisodeLog = drive(
        &mut ep,
        agent,
        &cam.camera,
        cfg.weather,
        render_seed(seed),
        &loop_cfg,
        None,
    )?;
    let metrics = episode_metrics(job.task, &log);
    let col = |f: fn(&crate::closed_loop::DecisionTimes) -> f64| -> Vec<f32> {
        log.decisions
            .iter()
            .map(|d| (f(d) * 100.0).round() as f32 / 100.0)
            .collect()
    };
    Ok(EpisodeResult {
        method: method_label(job.method, job.safety),
        task: job.task,
        index: job.index,
        group: job.index / cfg.trials_per_group.max(1),
        seed,
        density,
        metrics,
        render_ms: col(|d| d.render_ms),
        detect_ms: col(|d| d.stages.detect_ms),
        lm_ms: col(|d| d.stages.lm_ms),
        total_ms: col(|d| d.render_ms + d.stages.total_ms),
    })
}

/// Decisions per GIF frame and the GIF's rate: 5 Hz, played in real time.
const GIF_STRIDE: usize = 2;
const GIF_HZ: u32 = 5;

/// Drives the first failed episode of each (task, failure cause) of the
/// headline method (the first, without the safety layer) again and writes
/// it as a GIF into `dir` (`<method>_<task>_<cause>_<index>.gif`), at most
/// `per_task` per task. Episodes replay exactly (same seeds, same renders);
/// a GIF already in `dir` (from a stopped run of this evaluation) is kept.
/// Returns the files.
pub fn failure_gifs(
    cfg: &EvalConfig,
    src: &Sources,
    r: &EvalReport,
    dir: &Path,
    per_task: usize,
) -> Result<Vec<PathBuf>> {
    let Some(&method) = cfg.methods.first() else {
        return Ok(Vec::new());
    };
    if !method.uses_camera() {
        return Ok(Vec::new());
    }
    let label = method_label(method, false);
    let mut agent = Agent::load_method(src.bundle, method, src.fp32, src.threads)?;
    let mut written = Vec::new();
    for &task in &cfg.tasks {
        let mut seen = BTreeSet::new();
        let failed = r
            .episodes
            .iter()
            .filter(|e| e.method == label && e.task == task)
            .filter_map(|e| e.metrics.failure.map(|f| (f, e.index)));
        for (failure, index) in failed {
            if seen.len() >= per_task || !seen.insert(failure) {
                continue;
            }
            let out = dir.join(format!(
                "{label}_{}_{}_{index}.gif",
                variant_name(&task),
                variant_name(&failure)
            ));
            // Written by a run that was stopped after it (GIFs are written atomically).
            if out.exists() {
                written.push(out);
                continue;
            }
            let (mut ep, loop_cfg, seed) = episode_of(cfg, src, task, index);
            let frames = crate::picture::drive_recorded(
                &mut ep,
                &mut agent,
                &src.bundle.camera.camera,
                cfg.weather,
                render_seed(seed),
                &loop_cfg,
                GIF_STRIDE,
            )?
            .frames;
            std::fs::create_dir_all(dir).at(dir)?;
            crate::picture::write(frames, GIF_HZ, &out)?;
            written.push(out);
        }
    }
    Ok(written)
}

fn q(v: &[f64]) -> Quantiles {
    Quantiles {
        p50: quantile(v, 0.5),
        p99: quantile(v, 0.99),
    }
}

/// Group success rates of the episodes `eps`, over the groups that hold any
/// (a shard may hold only part of a group, or none of it).
fn group_rates(eps: &[&EpisodeResult], groups: usize) -> Vec<f64> {
    (0..groups)
        .filter_map(|g| {
            let in_g: Vec<_> = eps.iter().filter(|e| e.group == g).collect();
            (!in_g.is_empty()).then(|| in_g.iter().filter(|e| e.metrics.success).count() as f64 / in_g.len() as f64)
        })
        .collect()
}

/// Every (method, task) cell from the episodes.
pub fn tables(r: &EvalReport) -> BTreeMap<String, BTreeMap<String, Cell>> {
    let mut out: BTreeMap<String, BTreeMap<String, Cell>> = BTreeMap::new();
    let labels: BTreeSet<&str> = r.episodes.iter().map(|e| e.method.as_str()).collect();
    for label in &labels {
        for &task in &r.config.tasks {
            let eps: Vec<&EpisodeResult> = r
                .episodes
                .iter()
                .filter(|e| e.method == *label && e.task == task)
                .collect();
            if eps.is_empty() {
                continue;
            }
            let n = eps.len() as f64;
            let rate = |f: &dyn Fn(&EpisodeMetrics) -> bool| eps.iter().filter(|e| f(&e.metrics)).count() as f64 / n;
            let mean = |f: &dyn Fn(&EpisodeMetrics) -> f64| eps.iter().map(|e| f(&e.metrics)).sum::<f64>() / n;
            let all = |f: fn(&EpisodeResult) -> &Vec<f32>| -> Vec<f64> {
                eps.iter().flat_map(|e| f(e).iter().map(|&x| x as f64)).collect()
            };
            let rates = group_rates(&eps, r.config.groups);
            let sm = summary(&rates);
            let mut failures = BTreeMap::new();
            for e in &eps {
                if let Some(f) = e.metrics.failure {
                    *failures.entry(variant_name::<Failure>(&f)).or_insert(0) += 1;
                }
            }
            let sim_s: f64 = eps
                .iter()
                .map(|e| e.metrics.decisions as f64 / e.metrics.decision_hz.max(1e-9))
                .sum();
            out.entry(label.to_string()).or_default().insert(
                variant_name(&task),
                Cell {
                    trials: eps.len(),
                    groups: r.config.groups,
                    success_rate: rate(&|m| m.success),
                    success_sd: sm.sd,
                    success_ci95: sm.ci95,
                    collision_rate: rate(&|m| m.collision),
                    offroad_rate: rate(&|m| m.off_road),
                    timeout_rate: rate(&|m| m.failure == Some(Failure::Unfinished)),
                    failures,
                    progress_m: mean(&|m| m.progress_m),
                    avg_jerk_mps3: mean(&|m| m.avg_jerk_mps3),
                    comfort_share: mean(&|m| m.comfort_share),
                    over_set_share: mean(&|m| m.over_set_share),
                    min_ttc_s: eps.iter().filter_map(|e| e.metrics.min_ttc_s).min_by(f64::total_cmp),
                    lane_rms_m: {
                        let v: Vec<f64> = eps.iter().filter_map(|e| e.metrics.lane_rms_m).collect();
                        (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
                    },
                    latency_ms: q(&all(|e| &e.total_ms)),
                    render_ms: q(&all(|e| &e.render_ms)),
                    detect_ms: q(&all(|e| &e.detect_ms)),
                    lm_ms: q(&all(|e| &e.lm_ms)),
                    decision_hz: eps.iter().map(|e| e.metrics.decisions as f64).sum::<f64>() / sim_s.max(1e-9),
                    interventions: eps.iter().map(|e| e.metrics.interventions).sum(),
                    lane_holds: eps.iter().map(|e| e.metrics.lane_holds).sum(),
                    vs_int4_w4a8: None,
                },
            );
        }
    }
    // Welch's test of every method's group success rates against the deployed agent's.
    let base = Method::Int4W4a8.name();
    for &task in &r.config.tasks {
        let of = |label: &str| -> Vec<f64> {
            let eps: Vec<&EpisodeResult> = r
                .episodes
                .iter()
                .filter(|e| e.method == label && e.task == task)
                .collect();
            group_rates(&eps, r.config.groups)
        };
        if !labels.contains(base.as_str()) {
            continue;
        }
        let b = of(&base);
        for label in &labels {
            if *label == base {
                continue;
            }
            let t = welch(&of(label), &b);
            if let Some(c) = out.get_mut(*label).and_then(|m| m.get_mut(&variant_name(&task))) {
                c.vs_int4_w4a8 = Some(Comparison {
                    t: t.t.is_finite().then_some(t.t),
                    df: t.df,
                    p: t.p,
                });
            }
        }
    }
    out
}

/// Joins the shards of one evaluation into the whole (checking that they
/// are of one configuration and that every episode is there once).
pub fn merge(parts: &[EvalReport]) -> Result<EvalReport> {
    let first = parts
        .first()
        .ok_or_else(|| Error::Invalid("merge needs at least one shard".into()))?;
    let count = first.shard.map_or(1, |s| s.count);
    let mut seen = vec![false; count];
    for p in parts {
        if p.config != first.config {
            return Err(Error::Invalid(
                "the shards were run with different configurations".into(),
            ));
        }
        let s = p
            .shard
            .ok_or_else(|| Error::Invalid("a file to merge is not a shard".into()))?;
        if s.count != count || s.index >= count || std::mem::replace(&mut seen[s.index], true) {
            return Err(Error::Invalid(format!(
                "shard {}/{} does not fit the set",
                s.index, s.count
            )));
        }
    }
    if let Some(m) = seen.iter().position(|s| !s) {
        return Err(Error::Invalid(format!("shard {m}/{count} is missing")));
    }
    let mut episodes: Vec<EpisodeResult> = parts.iter().flat_map(|p| p.episodes.clone()).collect();
    let order: BTreeMap<(String, String, usize), usize> = first
        .config
        .jobs()
        .iter()
        .enumerate()
        .map(|(i, j)| ((method_label(j.method, j.safety), variant_name(&j.task), j.index), i))
        .collect();
    episodes.sort_by_key(|e| order.get(&(e.method.clone(), variant_name(&e.task), e.index)).copied());
    let mut r = EvalReport {
        shard: None,
        peak_rss_mb: parts.iter().map(|p| p.peak_rss_mb).fold(0.0, f64::max),
        wall_s: parts.iter().map(|p| p.wall_s).fold(0.0, f64::max),
        resumed_episodes: parts.iter().map(|p| p.resumed_episodes).sum(),
        episodes,
        methods: BTreeMap::new(),
        ..first.clone()
    };
    if r.episodes.len() != first.config.jobs().len() {
        return Err(Error::Invalid(format!(
            "the shards hold {} episodes, the evaluation has {}",
            r.episodes.len(),
            first.config.jobs().len()
        )));
    }
    r.methods = tables(&r);
    Ok(r)
}

/// The tables of `eval.md`.
pub fn markdown(r: &EvalReport) -> String {
    let mut s = String::new();
    s.push_str(&format!(
        "# Closed-loop evaluation\n\nBundle `{}`; {} groups x {} trials per task; latency {}; weather {}; \
         seeds disjoint from training: {}; {:.0} s wall-clock{}, peak RSS {:.0} MB.\n\n\
         Success is mean +- SD over the groups (95 % CI of the mean); p is Welch's t-test of the group \
         success rates against int4_w4a8 (n/a where it is undefined: one group, or equal constant rates).\n",
        r.bundle,
        r.config.groups,
        r.config.trials_per_group,
        r.config.latency,
        variant_name(&r.config.weather),
        r.disjoint_from_training,
        r.wall_s,
        match r.resumed_episodes {
            0 => String::new(),
            n => format!(" ({n} episodes taken from a stopped run, not timed here)"),
        },
        r.peak_rss_mb
    ));
    for &task in &r.config.tasks {
        let t = variant_name(&task);
        s.push_str(&format!(
            "\n## {t}\n\n| method | success | 95 % CI | p | collision | off-road | unfinished | failures | progress [m] | jerk [m/s^3] | comfort | over set speed | min TTC [s] | lane RMS [m] | latency p50 / p99 [ms] | render / detect / LM p50 [ms] | decisions [Hz] | safety interventions (lane holds) |\n|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|\n"
        ));
        for (m, cells) in &r.methods {
            let Some(c) = cells.get(&t) else { continue };
            let fails: Vec<String> = c.failures.iter().map(|(k, v)| format!("{k} {v}")).collect();
            s.push_str(&format!(
                "| {m} | {:.1} % +- {:.1} | {:.1}-{:.1} | {} | {:.1} % | {:.1} % | {:.1} % | {} | {:.0} | {:.2} | {:.1} % | {:.1} % | {} | {} | {:.2} / {:.2} | {:.2} / {:.2} / {:.2} | {:.1} | {} ({}) |\n",
                100.0 * c.success_rate,
                100.0 * c.success_sd,
                100.0 * c.success_ci95[0],
                100.0 * c.success_ci95[1],
                match c.vs_int4_w4a8 {
                    None => "-".into(),
                    // Undefined: one group per side, or equal constant rates.
                    Some(x) if x.df == 0.0 => "n/a".into(),
                    Some(x) => format!("{:.3}", x.p),
                },
                100.0 * c.collision_rate,
                100.0 * c.offroad_rate,
                100.0 * c.timeout_rate,
                if fails.is_empty() { "-".into() } else { fails.join(", ") },
                c.progress_m,
                c.avg_jerk_mps3,
                100.0 * c.comfort_share,
                100.0 * c.over_set_share,
                c.min_ttc_s.map_or("-".into(), |x| format!("{x:.2}")),
                c.lane_rms_m.map_or("-".into(), |x| format!("{x:.3}")),
                c.latency_ms.p50,
                c.latency_ms.p99,
                c.render_ms.p50,
                c.detect_ms.p50,
                c.lm_ms.p50,
                c.decision_hz,
                c.interventions,
                c.lane_holds
            ));
        }
    }
    s
}

/// Writes `eval.json` and `eval.md` into `dir`.
pub fn write(r: &EvalReport, dir: &Path) -> Result<PathBuf> {
    bevpilot_core::io::write_atomic(&dir.join(EVAL_JSON), &serde_json::to_vec(r).expect("serializes"))?;
    bevpilot_core::io::write_atomic(&dir.join(EVAL_MD), markdown(r).as_bytes())?;
    Ok(dir.join(EVAL_JSON))
}

/// The directory of the failure GIFs inside the evaluation's.
pub const FAILURES: &str = "failures";
pub const EVAL_JSON: &str = "eval.json";
pub const EVAL_MD: &str = "eval.md";

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::agent::COMMIT_S;
    use sft_lora::grammar::SpeedDecoding;

    #[test]
    fn jobs_cover_every_method_task_and_trial_once() {
        let mut cfg = EvalConfig::new(2, 3, 7);
        cfg.with_safety = true;
        let jobs = cfg.jobs();
        assert_eq!(jobs.len(), 2 * 2 * 3 * 6);
        let seeds: BTreeSet<u64> = ScenarioKind::ALL
            .iter()
            .flat_map(|&k| (0..6).map(move |i| (k, i)))
            .map(|(k, i)| cfg.episode_seed(k, i))
            .collect();
        assert_eq!(seeds.len(), 18);
    }

    #[test]
    fn the_agent_settings_keep_their_keys_and_earlier_evaluations_read_as_they_ran() {
        let mut cfg = EvalConfig::new(2, 3, 7);
        let v = serde_json::to_value(&cfg).unwrap();
        assert!(v.get("speed_gain").is_none(), "a gain of 1 is not written: {v}");
        assert_eq!(v["commit_s"], COMMIT_S, "flattened onto the config's own keys: {v}");
        assert_eq!(serde_json::from_value::<EvalConfig>(v).unwrap(), cfg);
        cfg.agent.speed_gain = 1.4;
        let back: EvalConfig = serde_json::from_value(serde_json::to_value(&cfg).unwrap()).unwrap();
        assert_eq!(back, cfg);
        // A file written before any of them: no lane mask, the median, gain 1, no commitment.
        let mut old = serde_json::to_value(EvalConfig::new(2, 3, 7)).unwrap();
        for k in [
            "lane_mask",
            "speed_decoding",
            "speed_gain",
            "commit_s",
            "commit_steer",
            "commit_abort",
        ] {
            old.as_object_mut().unwrap().remove(k);
        }
        let back: EvalConfig = serde_json::from_value(old).unwrap();
        let then = Settings {
            lane_mask: false,
            speed_decoding: SpeedDecoding::Median,
            speed_gain: 1.0,
            commit_s: 0.0,
            commit_steer: false,
            commit_abort: false,
        };
        assert_eq!(back.agent, then);
        assert!(then.check().is_ok() && Settings::default().check().is_ok());
        // A record read back with a setting out of range names it.
        for (bad, field) in [
            (
                Settings {
                    speed_gain: 0.0,
                    ..then
                },
                "speed_gain",
            ),
            (Settings { commit_s: -1.0, ..then }, "commit_s"),
        ] {
            let e = bad.check().unwrap_err().to_string();
            assert!(e.contains(field) && e.contains("got"), "{e}");
        }
    }

    pub(crate) fn episode(method: &str, group: usize, index: usize, success: bool) -> EpisodeResult {
        EpisodeResult {
            method: method.into(),
            task: ScenarioKind::CarFollowing,
            index,
            group,
            seed: index as u64,
            density: Density::Low,
            metrics: EpisodeMetrics {
                success,
                failure: (!success).then_some(Failure::RearEnd),
                collision: !success,
                off_road: false,
                progress_m: 100.0,
                avg_jerk_mps3: 0.5,
                comfort_share: 1.0,
                over_set_share: 0.0,
                min_ttc_s: Some(3.0),
                lane_rms_m: Some(0.1),
                decisions: 300,
                decision_hz: 10.0,
                interventions: 0,
                lane_holds: 0,
            },
            render_ms: vec![1.0],
            detect_ms: vec![2.0],
            lm_ms: vec![3.0],
            total_ms: vec![6.0],
        }
    }

    /// Constant, different group rates make Welch's t infinite: the report
    /// still writes and reads back, with p = 0; a shard's missing groups are
    /// left out of its rates rather than counted as failures.
    #[test]
    fn certain_differences_and_partial_groups_survive_the_json() {
        let mut cfg = EvalConfig::new(2, 2, 1);
        cfg.tasks = vec![ScenarioKind::CarFollowing];
        let mut episodes = Vec::new();
        for i in 0..4 {
            episodes.push(episode("int4_w4a8", i / 2, i, true));
            episodes.push(episode("expert", i / 2, i, false));
        }
        let mut r = EvalReport {
            config: cfg,
            seeds: BTreeMap::new(),
            disjoint_from_training: true,
            bundle: "b".into(),
            shard: None,
            peak_rss_mb: 1.0,
            wall_s: 1.0,
            resumed_episodes: 0,
            methods: BTreeMap::new(),
            episodes,
        };
        r.methods = tables(&r);
        let cell = &r.methods["expert"]["car_following"];
        let cmp = cell.vs_int4_w4a8.unwrap();
        assert_eq!((cmp.t, cmp.p), (None, 0.0));
        let back: EvalReport = serde_json::from_str(&serde_json::to_string(&r).unwrap()).unwrap();
        assert_eq!(back, r);
        // Only group 0 present: one rate, not a 0 % second group.
        let eps: Vec<&EpisodeResult> = r
            .episodes
            .iter()
            .filter(|e| e.method == "int4_w4a8" && e.group == 0)
            .collect();
        assert_eq!(group_rates(&eps, 2), vec![1.0]);
    }
}
