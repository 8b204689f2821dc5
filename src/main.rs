//! `bevpilot`: one subcommand per pipeline stage, plus `pipeline` for all of them.
//! The command line only; the library crates do the work.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, Parser, Subcommand};
use dataset_gen::camera::Weather;
use dataset_gen::labels::FilterMode;
use dataset_gen::sim::{Density, ScenarioKind};
use dataset_gen::{DatasetConfig, Preset, Shard};
use train_bev::stage::{StageOptions, StageOutput};
use train_bev::DeviceKind;

mod gptq_cmd;
mod sft_cmd;
use sft_cmd::SftAction;

#[derive(Parser)]
#[command(
    name = "bevpilot",
    version,
    about = "From simulated traffic to a deployable BEV + language-model driving agent"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Simulate traffic and record camera frames, labels and driving logs.
    DatasetGen(DatasetGenCmd),
    /// Train the BEV vehicle detector on RUN/data and evaluate it on a held-out split.
    TrainBev(TrainBevCmd),
    /// The decision language model: SFT data, built-in base model, LoRA fine-tuning, evaluation.
    SftLora {
        #[command(subcommand)]
        action: SftAction,
    },
    /// GPTQ Int4 quantization of RUN/sft/merged -> RUN/gptq, with the RTN baseline; `layer` for one linear; `eval`.
    QuantizeGptq(gptq_cmd::GptqCmd),
    /// Render one expert episode as an animated GIF.
    Sim(SimArgs),
    /// Benchmarks that print a table.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
    /// Run every stage that exists, skipping finished ones.
    Pipeline(PipelineArgs),
}

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
struct TrainBevCmd {
    #[command(subcommand)]
    action: Option<TrainBevAction>,
    #[command(flatten)]
    train: TrainArgs,
}

/// What every stage command takes.
#[derive(Args)]
struct StageArgs {
    /// Size preset: tiny, quick or paper.
    #[arg(long, default_value = "quick")]
    preset: Preset,
    /// Run directory (default runs/<preset>); a stage reads its inputs from it and writes its own sub-directory.
    #[arg(long)]
    run: Option<PathBuf>,
    /// Seed (default: the preset's; train-bev: the dataset's).
    #[arg(long)]
    seed: Option<u64>,
}

#[derive(Args)]
struct TrainArgs {
    #[command(flatten)]
    stage: StageArgs,
    /// JSON overrides merged into the preset's training configuration (a whole config.json works too).
    #[arg(long)]
    config: Option<PathBuf>,
    /// CPU backend.
    #[arg(long, value_enum, default_value = "flex")]
    device: DeviceKind,
    /// Continue from the stage's checkpoint (the default whenever one exists for the same configuration).
    #[arg(long, conflicts_with = "fresh")]
    resume: bool,
    /// Start over, discarding any checkpoint.
    #[arg(long)]
    fresh: bool,
    /// Training threads (0 = every core); results are bit-identical for the same count.
    #[arg(long, default_value_t = 0)]
    threads: usize,
}

#[derive(Subcommand)]
enum TrainBevAction {
    /// Recall, precision, position and size error per density and weather.
    Eval {
        /// Dataset directory with the frames to evaluate on.
        #[arg(long)]
        data: PathBuf,
        /// Detector directory (detector.json + detector.safetensors).
        #[arg(long)]
        model: PathBuf,
        /// Where metrics.json goes (default: the model directory).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "flex")]
        device: DeviceKind,
    },
    /// Write the detector as one safetensors file with PyTorch names and its config as metadata.
    Export {
        /// Detector directory.
        #[arg(long)]
        model: PathBuf,
        /// Output .safetensors file.
        #[arg(long)]
        out: PathBuf,
    },
}

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
struct DatasetGenCmd {
    #[command(subcommand)]
    action: Option<DatasetAction>,
    #[command(flatten)]
    gen: GenArgs,
}

#[derive(Subcommand)]
enum DatasetAction {
    /// Join the shards of one dataset into a dataset equal to the unsharded one.
    Merge {
        /// Shard directories (all shards of one dataset).
        #[arg(required = true)]
        shards: Vec<PathBuf>,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
    },
    /// Rebuild a dataset from its manifest alone and check it is byte-identical.
    Regenerate {
        /// Dataset directory whose manifest.json is the recipe.
        dir: PathBuf,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
    },
    /// Check hashes, schema, image sizes and that every label lies in the view.
    Verify {
        /// Dataset directory.
        dir: PathBuf,
    },
    /// Draw a frame's label boxes onto its image.
    Show {
        /// Dataset directory.
        dir: PathBuf,
        /// Frame index (the number in the image file name).
        #[arg(long)]
        frame: u64,
        /// Look the frame up in the driving logs instead of the detector frames.
        #[arg(long)]
        logs: bool,
        /// Output PNG.
        #[arg(long)]
        out: PathBuf,
    },
}

fn parse_name<T: serde::de::DeserializeOwned>(s: &str) -> Result<T, String> {
    serde_json::from_value(serde_json::Value::String(s.to_string())).map_err(|e| e.to_string())
}

/// One value, or `all` (None).
#[derive(Clone, Copy)]
struct OrAll<T>(Option<T>);

fn parse_or_all<T: serde::de::DeserializeOwned>(s: &str) -> Result<OrAll<T>, String> {
    if s == "all" {
        Ok(OrAll(None))
    } else {
        parse_name(s).map(|v| OrAll(Some(v)))
    }
}

#[derive(Args, Clone)]
struct GenArgs {
    /// Size preset: tiny (tests), quick (default main job), paper (the study's sizes).
    #[arg(long, default_value = "quick")]
    preset: Preset,
    /// JSON file of config overrides merged into the preset (unknown keys are errors).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Number of detector frames.
    #[arg(long)]
    frames: Option<usize>,
    /// Scenario: car_following, overtaking, mixed or all.
    #[arg(long, value_parser = parse_or_all::<ScenarioKind>)]
    scenario: Option<OrAll<ScenarioKind>>,
    /// Weather: clear, rain, fog or all.
    #[arg(long, value_parser = parse_or_all::<Weather>)]
    weather: Option<OrAll<Weather>>,
    /// Traffic density: low, medium, high or all.
    #[arg(long, value_parser = parse_or_all::<Density>)]
    density: Option<OrAll<Density>>,
    /// Master seed.
    #[arg(long)]
    seed: Option<u64>,
    /// Record only shard i of n (disjoint episodes), e.g. 0/4.
    #[arg(long)]
    shard: Option<Shard>,
    /// Which objects to label: center, full or clip.
    #[arg(long, value_parser = parse_name::<FilterMode>)]
    filter_mode: Option<FilterMode>,
    /// Skip the 10 Hz driving logs.
    #[arg(long)]
    no_logs: bool,
    /// Run directory (default runs/<preset>); the dataset goes to RUN/data.
    #[arg(long)]
    run: Option<PathBuf>,
    /// Output directory (overrides RUN/data).
    #[arg(long)]
    out: Option<PathBuf>,
}

impl GenArgs {
    fn config(&self) -> Result<DatasetConfig> {
        let mut cfg = DatasetConfig::preset(self.preset);
        if let Some(path) = &self.config {
            cfg = cfg.with_overrides(path)?;
        }
        if let Some(f) = self.frames {
            cfg.frames = f;
        }
        if let Some(OrAll(s)) = self.scenario {
            cfg.scenarios = s.map_or(ScenarioKind::ALL.to_vec(), |k| vec![k]);
        }
        if let Some(OrAll(w)) = self.weather {
            cfg.weathers = w.map_or(Weather::ALL.to_vec(), |k| vec![k]);
        }
        if let Some(OrAll(d)) = self.density {
            cfg.densities = d.map_or(Density::ALL.to_vec(), |k| vec![k]);
        }
        if let Some(s) = self.seed {
            cfg.seed = s;
        }
        if let Some(m) = self.filter_mode {
            cfg.filter_mode = m;
        }
        if self.no_logs {
            cfg.logs = false;
        }
        cfg.validate("command line")?;
        Ok(cfg)
    }

    fn out_dir(&self) -> PathBuf {
        self.out
            .clone()
            .unwrap_or_else(|| run_dir(self.run.as_deref(), self.preset).join("data"))
    }
}

fn run_dir(run: Option<&Path>, preset: Preset) -> PathBuf {
    run.map(Path::to_path_buf)
        .unwrap_or_else(|| PathBuf::from("runs").join(preset.name()))
}

#[derive(Args)]
struct SimArgs {
    /// Scenario: car_following, overtaking or mixed.
    #[arg(long, value_parser = parse_name::<ScenarioKind>, default_value = "car_following")]
    scenario: ScenarioKind,
    /// Traffic density: low, medium or high.
    #[arg(long, value_parser = parse_name::<Density>, default_value = "medium")]
    density: Density,
    /// Weather: clear, rain or fog.
    #[arg(long, value_parser = parse_name::<Weather>, default_value = "clear")]
    weather: Weather,
    /// Seed of the episode.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Preset whose camera and scenario settings to use.
    #[arg(long, default_value = "quick")]
    preset: Preset,
    /// Upscale factor of the GIF frames.
    #[arg(long, default_value_t = 2)]
    scale: u32,
    /// Output GIF.
    #[arg(long)]
    out: PathBuf,
}

#[derive(Subcommand)]
enum BenchWhat {
    /// Detector latency (p50/p99) and training samples/s per CPU backend.
    Bev {
        /// Preset whose model and frame size to measure.
        #[arg(long, default_value = "quick")]
        preset: Preset,
        /// A trained detector directory to time instead of a fresh model.
        #[arg(long)]
        model: Option<PathBuf>,
        /// Timed single-frame detections.
        #[arg(long, default_value_t = 100)]
        iters: usize,
        /// Timed training steps on flex (a quarter of them on ndarray).
        #[arg(long, default_value_t = 8)]
        steps: usize,
        /// Skip the (slow) ndarray training measurement.
        #[arg(long)]
        no_ndarray: bool,
    },
    /// Simulator steps/s, rendered frames/s, PNG-encoded frames/s, expert safety.
    Sim {
        /// Seconds per measurement.
        #[arg(long, default_value_t = 2.0)]
        secs: f64,
        /// Expert episodes per scenario for the collision-rate lines (0 skips them).
        #[arg(long, default_value_t = 200)]
        expert_episodes: usize,
    },
    /// Decision latency of burn FP32, the engine over FP32 and the engine over Int4 (RUN/sft/merged, RUN/gptq).
    Llm {
        #[command(flatten)]
        stage: StageArgs,
        /// Validation prompts to time.
        #[arg(long, default_value_t = 200)]
        prompts: usize,
    },
    /// GFLOP/s of the Int4 g128 kernels at M in {1, 16, 128}, K = N in {512, 1024, 2048}.
    Kernels {
        #[arg(long, default_value_t = 2)]
        threads: usize,
        /// Seconds per shape.
        #[arg(long, default_value_t = 0.5)]
        secs: f64,
        /// Instruction set to run (avx512+vnni, avx512, avx2+fma, portable);
        /// default: the best this CPU has.
        #[arg(long)]
        isa: Option<String>,
    },
}

#[derive(Args)]
struct PipelineArgs {
    #[command(flatten)]
    stage: StageArgs,
}

fn main() {
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e}");
        for cause in e.chain().skip(1) {
            eprintln!("  caused by: {cause}");
        }
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::DatasetGen(cmd) => match cmd.action {
            None => dataset_gen(&cmd.gen.config()?, cmd.gen.shard, &cmd.gen.out_dir()).map(|_| ()),
            Some(action) => dataset_action(action),
        },
        Command::Sim(a) => {
            let mut cfg = DatasetConfig::preset(a.preset);
            cfg.seed = a.seed;
            let n = dataset_gen::show::episode_gif(&cfg, a.scenario, a.density, a.weather, &a.out, a.scale.clamp(1, 8))
                .with_context(|| format!("rendering {}", a.out.display()))?;
            println!("wrote {} ({n} frames at {} Hz)", a.out.display(), cfg.sim.decision_hz);
            Ok(())
        }
        Command::Bench {
            what: BenchWhat::Sim { secs, expert_episodes },
        } => {
            bench_sim(secs, expert_episodes);
            Ok(())
        }
        Command::Bench {
            what:
                BenchWhat::Bev {
                    preset,
                    model,
                    iters,
                    steps,
                    no_ndarray,
                },
        } => {
            let det = match &model {
                Some(dir) => Some(
                    train_bev::Detector::load(dir)
                        .with_context(|| format!("loading the detector in {}", dir.display()))?,
                ),
                None => None,
            };
            println!("{:<60} {:>14}", "benchmark (bench bev)", "value");
            for row in train_bev::bench::run(preset, det, iters, steps, !no_ndarray) {
                println!("{:<60} {:>10.2} {}", row.what, row.value, row.unit);
            }
            Ok(())
        }
        Command::Bench {
            what: BenchWhat::Llm { stage, prompts },
        } => {
            let run = run_dir(stage.run.as_deref(), stage.preset);
            let val = dataset_gen::dataset::read_jsonl(&run.join("sft").join("data").join(sft_lora::sftdata::VAL))
                .context("reading the validation prompts (run the pipeline first)")?;
            let rows =
                quantize_gptq::engine::bench::llm(&run.join("sft").join("merged"), &run.join("gptq"), &val, prompts)
                    .context("benchmarking the decision LM (run `bevpilot quantize-gptq` first)")?;
            println!("{:<60} {:>14}", "benchmark (bench llm)", "value");
            for r in rows {
                println!("{:<60} {:>10.2} {}", r.what, r.value, r.unit);
            }
            Ok(())
        }
        Command::Bench {
            what: BenchWhat::Kernels { threads, secs, isa },
        } => {
            let isa = match isa {
                None => quantize_gptq::engine::kernels::Isa::detect(),
                Some(name) => quantize_gptq::engine::kernels::Isa::from_name(&name)?,
            };
            println!("{:<72} {:>10}", "benchmark (bench kernels)", "value");
            for r in quantize_gptq::engine::bench::kernels(isa, threads, secs)? {
                println!("{:<72} {:>10.1} {}", r.what, r.value, r.unit);
            }
            Ok(())
        }
        Command::TrainBev(cmd) => match cmd.action {
            None => {
                let a = &cmd.train;
                let run = run_dir(a.stage.run.as_deref(), a.stage.preset);
                if a.resume
                    && !run
                        .join("bev")
                        .join(train_bev::train::CHECKPOINT)
                        .join("state.json")
                        .exists()
                {
                    bail!("--resume: no checkpoint in {}", run.join("bev").display());
                }
                let opts = StageOptions {
                    preset: a.stage.preset,
                    run,
                    seed: a.stage.seed,
                    config: a.config.clone(),
                    device: a.device,
                    fresh: a.fresh,
                    threads: a.threads,
                    progress: true,
                };
                train_bev_stage(&opts).map(|_| ())
            }
            Some(TrainBevAction::Eval {
                data,
                model,
                out,
                device,
            }) => {
                let out = out.unwrap_or_else(|| model.clone());
                let m = train_bev::stage::eval_command(&data, &model, &out, device)
                    .with_context(|| format!("evaluating {} on {}", model.display(), data.display()))?;
                print!("{}", train_bev::metrics::table(&m.eval));
                println!("metrics: {}", out.join(train_bev::stage::METRICS).display());
                Ok(())
            }
            Some(TrainBevAction::Export { model, out }) => {
                let n = train_bev::stage::export_command(&model, &out)
                    .with_context(|| format!("exporting {}", model.display()))?;
                println!("wrote {} ({n} tensors)", out.display());
                Ok(())
            }
        },
        Command::SftLora { action } => sft_cmd::run(action),
        Command::QuantizeGptq(cmd) => gptq_cmd::run(cmd),
        Command::Pipeline(p) => pipeline(&p),
    }
}

fn train_bev_stage(opts: &StageOptions) -> Result<StageOutput> {
    let start = Instant::now();
    println!(
        "train-bev: {} -> {}",
        opts.run.join("data").display(),
        opts.run.join("bev").display()
    );
    let out = train_bev::stage::run_stage(opts).context("train-bev")?;
    let e = &out.metrics.eval;
    if out.ran {
        print!("{}", train_bev::metrics::table(e));
    } else {
        println!("train-bev: {} is complete, skipped", out.dir.display());
    }
    let t = out.metrics.training.as_ref();
    println!(
        "train-bev: {}: recall {:.1} %, precision {:.1} %, position error {:.3} m, size error {:.3} m; trained {} epochs in {:.1} s ({:.1} samples/s); {:.1} s",
        e.scope,
        100.0 * e.recall,
        100.0 * e.precision,
        e.position_error_m,
        e.size_error_m,
        t.map(|t| t.epochs).unwrap_or(0),
        t.map(|t| t.seconds).unwrap_or(0.0),
        t.map(|t| t.samples_per_s).unwrap_or(0.0),
        start.elapsed().as_secs_f64()
    );
    Ok(out)
}

fn dataset_gen(cfg: &DatasetConfig, shard: Option<Shard>, out: &Path) -> Result<dataset_gen::Manifest> {
    let start = Instant::now();
    println!(
        "dataset-gen: {} episodes -> {}",
        dataset_gen::dataset::shard_episodes(cfg, shard).len(),
        out.display()
    );
    let m = dataset_gen::generate(cfg, out, shard, true)
        .with_context(|| format!("generating the dataset in {}", out.display()))?;
    let bytes: u64 = m
        .files
        .keys()
        .filter_map(|f| std::fs::metadata(out.join(f)).ok())
        .map(|md| md.len())
        .sum();
    let c = &m.counts;
    println!(
        "dataset-gen: {} episodes, {} frames ({} objects), {} log steps, {} expert failures, {:.1} MB, {:.1} s",
        c.episodes,
        c.frames,
        c.objects,
        c.log_steps,
        c.failed_episodes,
        bytes as f64 / 1e6,
        start.elapsed().as_secs_f64()
    );
    Ok(m)
}

fn verify(dir: &Path) -> Result<()> {
    let report = dataset_gen::verify::verify(dir).with_context(|| format!("verifying {}", dir.display()))?;
    for p in report.problems.iter().take(50) {
        eprintln!("{}: {p}", dir.display());
    }
    if !report.ok() {
        bail!(
            "{}: {} problems found ({} files, {} records checked)",
            dir.display(),
            report.problems.len(),
            report.files_checked,
            report.records_checked
        );
    }
    println!(
        "verify: {} ok ({} files, {} records)",
        dir.display(),
        report.files_checked,
        report.records_checked
    );
    Ok(())
}

fn dataset_action(action: DatasetAction) -> Result<()> {
    match action {
        DatasetAction::Merge { shards, out } => {
            let m = dataset_gen::merge(&shards, &out).with_context(|| format!("merging into {}", out.display()))?;
            println!(
                "merged {} shards: {} episodes, {} frames -> {}",
                shards.len(),
                m.counts.episodes,
                m.counts.frames,
                out.display()
            );
        }
        DatasetAction::Regenerate { dir, out } => {
            let m =
                dataset_gen::regenerate(&dir, &out, true).with_context(|| format!("regenerating {}", dir.display()))?;
            println!(
                "regenerated {} files identical to {} -> {}",
                m.files.len(),
                dir.display(),
                out.display()
            );
        }
        DatasetAction::Verify { dir } => verify(&dir)?,
        DatasetAction::Show { dir, frame, logs, out } => {
            dataset_gen::show::show_frame(&dir, frame, logs, &out)
                .with_context(|| format!("showing frame {frame} of {}", dir.display()))?;
            println!("wrote {}", out.display());
        }
    }
    Ok(())
}

fn bench_sim(secs: f64, expert_episodes: usize) {
    println!("{:<60} {:>14}", "benchmark (bench sim)", "rate");
    for row in dataset_gen::bench::run(secs) {
        println!("{:<60} {:>10.0} {}", row.what, row.rate, row.unit);
    }
    if expert_episodes > 0 {
        for (kind, collisions, off_road) in dataset_gen::bench::expert_quality(expert_episodes) {
            let name = dataset_gen::config::variant_name(&kind);
            println!(
                "{:<60} {:>9.1} % ({collisions} collisions, {off_road} off-road / {expert_episodes})",
                format!("expert failure rate, {name}"),
                100.0 * (collisions + off_road) as f64 / expert_episodes as f64
            );
        }
    }
}

fn pipeline(p: &PipelineArgs) -> Result<()> {
    let p = &p.stage;
    let run = run_dir(p.run.as_deref(), p.preset);
    let mut cfg = DatasetConfig::preset(p.preset);
    if let Some(s) = p.seed {
        cfg.seed = s;
    }
    let data = run.join("data");
    println!("pipeline: preset {}, run directory {}", p.preset.name(), run.display());
    dataset_gen(&cfg, None, &data)?;
    verify(&data)?;
    let bev = train_bev_stage(&StageOptions {
        preset: p.preset,
        run: run.clone(),
        seed: None,
        config: None,
        device: DeviceKind::Flex,
        fresh: false,
        threads: 0,
        progress: true,
    })?;
    let space = StageArgs {
        preset: p.preset,
        run: Some(run.clone()),
        seed: None,
    };
    sft_cmd::sft_data(
        &space,
        sft_lora::scenes::SceneSource::Detector,
        sft_lora::prompt::InputMode::Bev,
        0.1,
        None,
    )?;
    sft_cmd::sft_base(&space, None, None)?;
    sft_cmd::sft_train(&sft_lora::stage::StageOptions {
        preset: p.preset,
        run: run.clone(),
        seed: None,
        base: None,
        data: None,
        config: None,
        device: DeviceKind::Flex,
        fresh: false,
        threads: 0,
        progress: true,
    })?;
    gptq_cmd::stage(&quantize_gptq::stage::StageOptions {
        preset: p.preset,
        run: run.clone(),
        seed: None,
        model: None,
        data: None,
        out: None,
        gptq: quantize_gptq::stage::default_gptq(p.preset),
        samples: None,
        fresh: false,
        progress: true,
    })?;
    println!("pipeline: outputs");
    println!(
        "  data  {}  (frames/, labels.jsonl, logs/, episodes.jsonl, manifest.json)",
        data.display()
    );
    println!(
        "  bev   {}  ({})",
        bev.dir.display(),
        train_bev::stage::outputs().join(", ")
    );
    println!(
        "  sft   {}  (data/, adapter/, merged/, train.json, history.json, loss.png, metrics.json)",
        run.join("sft").display()
    );
    println!(
        "  base  {}  (config.json, model.safetensors, tokenizer.json, metrics.json)",
        run.join("base").display()
    );
    println!(
        "  gptq  {}  (config.json, quantize_config.json, model.safetensors, tokenizer.json, metrics.json)",
        run.join("gptq").display()
    );
    Ok(())
}
