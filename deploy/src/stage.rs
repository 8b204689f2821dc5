//! The deploy stages of a run directory: `deploy package` (RUN/agent, the
//! bundle), `deploy eval` (RUN/eval, the closed-loop evaluation) and
//! `deploy dagger` (RUN/dagger/R/sft/data, one DAgger round's records).

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use bevpilot_core::error::IoContext;
use bevpilot_core::stage::{BoxError, Input, Stage};
use bevpilot_core::{Preset, RunDir};
use dataset_gen::camera::Weather;
use dataset_gen::sim::ScenarioKind;
use serde::{Deserialize, Serialize};

use crate::agent::{Method, Settings};
use crate::bundle::{self, Bundle};
use crate::checkpoint;
use crate::closed_loop::Latency;
use crate::dagger::{self, DaggerConfig, DaggerLog, FineTuneFrom};
use crate::error::{Error, Result};
use crate::eval::{self, EvalConfig, EvalReport, Sources};

/// `RUN/agent`: the bundle.
pub struct PackageStage {
    pub run: RunDir,
    pub out: PathBuf,
}

impl PackageStage {
    pub fn in_run(run: &RunDir) -> Self {
        Self {
            run: run.clone(),
            out: run.agent(),
        }
    }
}

impl Stage for PackageStage {
    fn name(&self) -> &'static str {
        "deploy package"
    }

    fn dir(&self) -> PathBuf {
        self.out.clone()
    }

    fn inputs(&self) -> Result<Vec<Input>, BoxError> {
        Ok(bundle::inputs(&self.run)
            .into_iter()
            .map(|p| {
                let label = p.strip_prefix(&self.run.root).unwrap_or(&p).display().to_string();
                Input::new(label, p, "pipeline")
            })
            .collect())
    }

    fn config(&self) -> Result<serde_json::Value, BoxError> {
        Ok(serde_json::json!({ "format": bundle::FORMAT, "format_version": bundle::FORMAT_VERSION }))
    }

    fn outputs(&self) -> Vec<String> {
        // The manifest records its creation time; the files it lists are what matter.
        let Ok(b) = Bundle::open(&self.out) else {
            return vec![bundle::MANIFEST.into()];
        };
        let mut v: Vec<String> = b.manifest.files.keys().cloned().collect();
        v.push(bundle::MANIFEST.into());
        v
    }

    fn verify(&self) -> Result<(), BoxError> {
        bundle::verify(&self.out)?;
        Ok(())
    }

    fn run(&self, _progress: bool) -> Result<(), BoxError> {
        bundle::package(&self.run, &self.out)?;
        Ok(())
    }

    fn report(&self) -> Result<String, BoxError> {
        let b = Bundle::open(&self.out)?;
        let bytes: u64 = b.manifest.files.values().map(|f| f.bytes).sum();
        Ok(format!(
            "{} files, {:.2} MB, made {}; `bevpilot deploy verify {}` checks them",
            b.manifest.files.len(),
            bytes as f64 / 1e6,
            b.manifest.created,
            self.out.display()
        ))
    }
}

/// What a user may set on the evaluation; kept in its record for `pipeline`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvalOptions {
    /// Methods (default: int4_w4a8 and expert).
    pub methods: Option<Vec<Method>>,
    pub tasks: Option<Vec<ScenarioKind>>,
    /// Also run each method with the safety layer on.
    pub safety: bool,
    pub latency: Option<Latency>,
    pub weather: Option<Weather>,
    pub groups: Option<usize>,
    pub trials: Option<usize>,
    pub seed: Option<u64>,
    /// The bundle (default RUN/agent).
    pub bundle: Option<PathBuf>,
    /// Worker threads (0: one per core).
    pub threads: usize,
    /// Decode without ruling out lane changes towards a side without a lane.
    pub no_lane_mask: bool,
    /// How the agent reads the speed token.
    pub speed_decoding: sft_lora::grammar::SpeedDecoding,
    /// The factor on the speed read-out (None: 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_gain: Option<f64>,
    /// How long the agent keeps a lane change it starts [s] (None: the
    /// evaluation's default).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub commit_s: Option<f64>,
    /// Whether the agent steers a kept lane change by the expert's lateral
    /// law (None: the evaluation's default).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub commit_steer: Option<bool>,
    /// Whether the agent gives up a committed lane change the expert would
    /// (None: the evaluation's default).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub commit_abort: Option<bool>,
}

impl EvalOptions {
    /// The agents' settings: the defaults with these options over them.
    pub fn settings(&self) -> Settings {
        let d = Settings::default();
        Settings {
            lane_mask: !self.no_lane_mask,
            speed_decoding: self.speed_decoding,
            speed_gain: self.speed_gain.unwrap_or(d.speed_gain),
            commit_s: self.commit_s.unwrap_or(d.commit_s),
            commit_steer: self.commit_steer.unwrap_or(d.commit_steer),
            commit_abort: self.commit_abort.unwrap_or(d.commit_abort),
        }
    }
}

/// `RUN/eval`: the closed-loop evaluation.
pub struct EvalStage {
    pub run: RunDir,
    pub preset: Preset,
    pub opts: EvalOptions,
}

/// Failed episodes per task the evaluation writes as GIFs (one per failure cause).
pub const FAILURE_GIFS_PER_TASK: usize = 3;

/// Groups x trials per group per preset (the study: 5 x 100).
pub fn preset_trials(preset: Preset) -> (usize, usize) {
    match preset {
        Preset::Tiny => (1, 2),
        Preset::Quick => (5, 20),
        Preset::Paper => (5, 100),
    }
}

impl EvalStage {
    pub fn new(run: RunDir, preset: Preset, opts: EvalOptions) -> Self {
        Self { run, preset, opts }
    }

    pub fn in_run(run: &RunDir, preset: Preset) -> Self {
        Self::new(run.clone(), preset, bevpilot_core::stage::remembered(&run.eval()))
    }

    fn bundle_dir(&self) -> PathBuf {
        self.opts.bundle.clone().unwrap_or_else(|| self.run.agent())
    }

    /// The resolved evaluation configuration.
    pub fn eval_config(&self) -> Result<EvalConfig> {
        let (g, t) = preset_trials(self.preset);
        let ds = dataset_gen::Dataset::open(&self.run.data())?;
        let mut cfg = EvalConfig::new(
            self.opts.groups.unwrap_or(g),
            self.opts.trials.unwrap_or(t),
            self.opts
                .seed
                .unwrap_or_else(|| bevpilot_core::seeds::derive(ds.manifest.seed, &[0xe7a1])),
        );
        if let Some(m) = &self.opts.methods {
            cfg.methods = m.clone();
        }
        if let Some(ts) = &self.opts.tasks {
            cfg.tasks = ts.clone();
        }
        cfg.with_safety = self.opts.safety;
        cfg.agent = self.opts.settings();
        cfg.agent
            .check()
            .map_err(|e| Error::Invalid(format!("the evaluation's {e}")))?;
        if let Some(l) = self.opts.latency {
            cfg.latency = l;
        }
        if let Some(w) = self.opts.weather {
            cfg.weather = w;
        }
        if self.preset == Preset::Tiny {
            for d in cfg.duration_s.values_mut() {
                *d = 8.0;
            }
        }
        Ok(cfg)
    }

    fn needs_fp32(&self) -> bool {
        self.opts
            .methods
            .as_ref()
            .is_some_and(|m| m.iter().any(|x| matches!(x, Method::Fp32Burn | Method::Fp32Engine)))
    }

    /// Every training episode's seed (the dataset's, the detector's
    /// held-out frames' and the DAgger rounds' behind the SFT records).
    fn training_seeds(&self) -> Result<BTreeSet<u64>> {
        let mut s = BTreeSet::new();
        for dir in [self.run.data(), self.run.bev().join(train_bev::stage::HELDOUT)] {
            if let Ok(ds) = dataset_gen::Dataset::open(&dir) {
                s.extend(ds.episodes()?.into_iter().map(|e| e.seed));
            }
        }
        s.extend(DaggerLog::load(&self.run.sft_data())?.seeds());
        Ok(s)
    }

    /// Runs the evaluation (or one shard of it) without writing it.
    pub fn evaluate(&self, shard: Option<dataset_gen::Shard>, progress: bool) -> Result<EvalReport> {
        self.with_sources(|cfg, src| run_with_bar(cfg, src, shard, None, progress))
    }

    /// Calls `f` with the evaluation's configuration and what its agents
    /// are made from (the bundle checked, the training seeds read).
    pub(crate) fn with_sources<T>(&self, f: impl FnOnce(&EvalConfig, &Sources) -> Result<T>) -> Result<T> {
        let cfg = self.eval_config()?;
        let bundle = Bundle::open(&self.bundle_dir())?;
        bundle::verify(&bundle.dir)?;
        let ds = dataset_gen::Dataset::open(&self.run.data())?;
        // The training seeds come from RUN/data: a bundle trained on other data
        // cannot be checked against them.
        let manifest = self.run.data().join(dataset_gen::dataset::MANIFEST);
        if bevpilot_core::io::sha256_file(&manifest)? != bundle.manifest.provenance.dataset_manifest_sha256 {
            return Err(Error::Invalid(format!(
                "{}: the bundle was trained on another dataset than {}, so its training seeds \
                 cannot be checked against the evaluation's; evaluate it with the run it came from (--run)",
                bundle.dir.display(),
                manifest.display()
            )));
        }
        let seeds = self.training_seeds()?;
        let fp32 = self.run.sft_merged();
        let threads = match self.opts.threads {
            0 => std::thread::available_parallelism().map_or(1, |n| n.get()),
            n => n,
        };
        let src = Sources {
            bundle: &bundle,
            fp32: self.needs_fp32().then_some(fp32.as_path()),
            training_seeds: &seeds,
            scenario: &ds.manifest.config.sim,
            threads,
            agent: cfg.agent,
        };
        f(&cfg, &src)
    }
}

/// The evaluation with a progress bar.
fn run_with_bar(
    cfg: &EvalConfig,
    src: &Sources,
    shard: Option<dataset_gen::Shard>,
    checkpoint: Option<&Path>,
    progress: bool,
) -> Result<EvalReport> {
    let bar = bevpilot_core::progress::bar(progress, 0, "deploy eval", "episodes");
    let r = eval::run(cfg, src, shard, checkpoint, &|done, total| {
        let line = || format!("deploy eval: {done}/{total} episodes");
        bevpilot_core::progress::advance(&bar, progress, done as u64, total as u64, line);
    })?;
    bar.finish_and_clear();
    Ok(r)
}

impl Stage for EvalStage {
    fn name(&self) -> &'static str {
        "deploy eval"
    }

    fn dir(&self) -> PathBuf {
        self.run.eval()
    }

    fn inputs(&self) -> Result<Vec<Input>, BoxError> {
        let b = self.bundle_dir();
        let mut v = vec![
            Input::new("agent bundle", b.join(bundle::MANIFEST), "deploy package"),
            Input::new(
                "dataset manifest",
                self.run.data().join(dataset_gen::dataset::MANIFEST),
                "dataset-gen",
            ),
        ];
        if self.needs_fp32() {
            v.extend(sft_lora::stage::model_inputs(
                &self.run.sft_merged(),
                "FP32 model",
                "sft-lora train",
            ));
        }
        Ok(v)
    }

    fn config(&self) -> Result<serde_json::Value, BoxError> {
        Ok(serde_json::to_value(self.eval_config()?)?)
    }

    fn options(&self) -> serde_json::Value {
        serde_json::to_value(&self.opts).expect("options serialize")
    }

    fn outputs(&self) -> Vec<String> {
        vec![eval::EVAL_JSON.into(), eval::EVAL_MD.into()]
    }

    fn scratch(&self) -> Vec<PathBuf> {
        vec![self.dir().join(checkpoint::PARTIAL)]
    }

    fn run(&self, progress: bool) -> Result<(), BoxError> {
        let dir = self.dir();
        let partial = dir.join(checkpoint::PARTIAL);
        // A run that resumes keeps the failure GIFs its stopped run wrote
        // (the same episodes); any other starts without the last run's.
        let failures = dir.join(eval::FAILURES);
        if !partial.exists() && failures.exists() {
            std::fs::remove_dir_all(&failures).at(&failures)?;
        }
        let gifs = self.with_sources(|cfg, src| {
            let r = run_with_bar(cfg, src, None, Some(&partial), progress)?;
            if r.resumed_episodes > 0 {
                println!(
                    "deploy eval: {} episodes taken from the stopped run",
                    r.resumed_episodes
                );
            }
            std::fs::create_dir_all(&dir).at(&dir)?;
            eval::write(&r, &dir)?;
            // Typical failures of the headline agent, to look at.
            eval::failure_gifs(cfg, src, &r, &failures, FAILURE_GIFS_PER_TASK)
        })?;
        // Every episode is in eval.json now.
        if partial.exists() {
            std::fs::remove_dir_all(&partial).at(&partial)?;
        }
        if !gifs.is_empty() {
            eprintln!(
                "deploy eval: {} failure GIFs in {}",
                gifs.len(),
                self.dir().join(eval::FAILURES).display()
            );
        }
        Ok(())
    }

    fn report(&self) -> Result<String, BoxError> {
        let r: EvalReport = serde_json::from_slice(&std::fs::read(self.dir().join(eval::EVAL_JSON))?)?;
        let mut lines = Vec::new();
        for (m, cells) in &r.methods {
            let per: Vec<String> = cells
                .iter()
                .map(|(t, c)| {
                    format!(
                        "{t} {:.1} % (collisions {:.1} %, jerk {:.2})",
                        100.0 * c.success_rate,
                        100.0 * c.collision_rate,
                        c.avg_jerk_mps3
                    )
                })
                .collect();
            lines.push(format!("{m}: {}", per.join("; ")));
        }
        lines.push(format!(
            "{} episodes in {:.0} s; tables in {}",
            r.episodes.len(),
            r.wall_s,
            self.dir().join(eval::EVAL_MD).display()
        ));
        Ok(lines.join("\n"))
    }
}

/// DAgger per preset: rounds, how each drives, and what its fine-tune
/// starts from (`pipeline --dagger-rounds` and `--dagger-from` override).
#[derive(Debug, Clone, PartialEq)]
pub struct DaggerPlan {
    pub rounds: u32,
    pub collect: DaggerConfig,
    pub from: FineTuneFrom,
}

pub fn preset_dagger(preset: Preset) -> DaggerPlan {
    // No round on quick yet: with scene labels one round took the SFT
    // agent from 77 / 54 / 87 % to 88 / 55 / 90 % with collisions 1 / 2 /
    // 4 % (10 / 18 / 4 % before), and the seed-1 SFT agent from 87 / 58 /
    // 88 % to 100 / 49 / 92 % (collisions 0 / 2 / 0 %); it adds about 25
    // minutes to the main job, and a round driven with kept lane changes
    // (`agent::COMMIT_S`) took the seed-1 agent to 97 / 69 / 92 %, its
    // overtakes unfinished where the SFT agent's collide. With the logged labels one
    // round helped mixed (88 -> 91 and 89 -> 92 % on two machines' runs of
    // the same seeds) and cut overtaking's collisions (26 -> 5 % both
    // times), but car-following went 71 -> 91 % on one and 69 -> 50 % on
    // the other (37 % unfinished: the agent braked hard at every lead of
    // unknown velocity) and overtaking stayed about 50 %; with the
    // prompt-v6 model one round (12181 on-policy and 6091 expert records)
    // drove worse in every task than the SFT agent (67 / 17 / 76 % of
    // car-following / overtaking / mixed episodes against 75 / 59 / 81 %);
    // `--dagger-rounds 1` runs it. Earlier
    // models: a second round drove worse than the first, and 0.5 expert
    // records per on-policy one did better than 2.0 (17 / 9 / 52 % against
    // 22 / 2 / 45 %). Tiny keeps one round, so the tests cover it.
    let (rounds, episodes_per_task, expert_per_record) = match preset {
        Preset::Tiny => (1, 1, 1.0),
        Preset::Quick => (0, 12, 0.5),
        Preset::Paper => (1, 100, 1.0),
    };
    let collect = DaggerConfig {
        episodes_per_task,
        expert_per_record,
        seed: 0xda99,
    };
    // Each round from the SFT model: on the seed-1 quick model three such
    // rounds drove 97 / 59 / 87 % with 1 / 12 / 9 % collisions, where two
    // stacked rounds drove 81 / 44 / 82 % with 6 / 25 / 3 % (deploy's README).
    DaggerPlan {
        rounds,
        collect,
        from: FineTuneFrom::Sft,
    }
}

/// `RUN/dagger/R/sft/data`: round R's records, driven with the agent of
/// `prev` (the run itself for round 1, round R-1 after it), with expert
/// records from `run`'s SFT data.
pub struct DaggerStage {
    pub run: RunDir,
    pub prev: RunDir,
    pub dir: RunDir,
    pub round: u32,
    pub preset: Preset,
    pub cfg: DaggerConfig,
}

impl DaggerStage {
    pub fn new(run: RunDir, prev: RunDir, dir: RunDir, round: u32, preset: Preset) -> Self {
        Self {
            run,
            prev,
            dir,
            round,
            preset,
            cfg: preset_dagger(preset).collect,
        }
    }
}

impl Stage for DaggerStage {
    fn name(&self) -> &'static str {
        "deploy dagger"
    }

    fn dir(&self) -> PathBuf {
        self.dir.sft_data()
    }

    fn inputs(&self) -> Result<Vec<Input>, BoxError> {
        let mut v = vec![Input::new(
            "agent bundle",
            self.prev.agent().join(bundle::MANIFEST),
            "deploy package",
        )];
        v.extend(sft_lora::stage::record_inputs(&self.prev.sft_data()));
        // From round 2 on the expert records are read from the run's data.
        if self.run.sft_data() != self.prev.sft_data() {
            let train = self.run.sft_data().join(sft_lora::sftdata::TRAIN);
            v.push(Input::new("expert SFT records", train, "sft-lora data"));
        }
        Ok(v)
    }

    fn config(&self) -> Result<serde_json::Value, BoxError> {
        Ok(serde_json::json!({ "dagger": self.cfg, "round": self.round }))
    }

    fn outputs(&self) -> Vec<String> {
        [
            sft_lora::sftdata::TRAIN,
            sft_lora::sftdata::VAL,
            sft_lora::control::CONTROL,
            "stats.json",
            dagger::DAGGER_JSON,
        ]
        .map(String::from)
        .to_vec()
    }

    fn run(&self, progress: bool) -> Result<(), BoxError> {
        let eval = EvalStage::in_run(&self.prev, self.preset);
        let (records, log) = eval.with_sources(|cfg, src| {
            let bar = bevpilot_core::progress::bar(progress, 0, "deploy dagger", "episodes");
            let r = dagger::collect(&self.cfg, self.round, cfg, src, &|done, total| {
                let line = || format!("deploy dagger: {done}/{total} episodes");
                bevpilot_core::progress::advance(&bar, progress, done as u64, total as u64, line);
            });
            bar.finish_and_clear();
            r
        })?;
        dagger::write_round(
            &self.prev.sft_data(),
            &self.run.sft_data(),
            &self.dir(),
            records,
            log,
            &self.cfg,
        )?;
        Ok(())
    }

    fn report(&self) -> Result<String, BoxError> {
        let log = DaggerLog::load(&self.dir())?;
        let stats: sft_lora::sftdata::DataStats = bevpilot_core::config::load(&self.dir().join("stats.json"))?;
        let last = log.rounds.last().ok_or("no DAgger round recorded")?;
        Ok(format!(
            "round {}: the agent drove {} episodes ({} collided) and the expert labelled its {} decisions; \
             {} training records ({} on-policy in all rounds), maneuvers {:?}",
            last.round,
            last.episodes,
            last.collisions,
            last.records,
            stats.train,
            log.rounds.iter().map(|r| r.records).sum::<usize>(),
            stats.train_maneuvers
        ))
    }
}
