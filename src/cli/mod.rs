//! The command line: clap definitions only; `crate::cmd` runs them.

pub mod values;

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

use values::{
    positive_gain, seconds, share, CommitSteer, DaggerFrom, Density, Device, FilterMode, InputMode, LabelSource,
    Method, Preset, Scenario, SceneSource, SpeedDecoding, SteerFit, SteerReference, Weather,
};

#[derive(Parser)]
#[command(
    name = "bevpilot",
    version,
    about = "From simulated traffic to a deployable BEV + language-model driving agent"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand)]
pub enum Command {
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
    QuantizeGptq(GptqCmd),
    /// Render one expert episode as an animated GIF.
    Sim(SimArgs),
    /// The agent: bundle, verify, drive one episode, closed-loop evaluation, merge shards, serve.
    Deploy {
        #[command(subcommand)]
        action: DeployAction,
    },
    /// Benchmarks that print a table.
    Bench {
        #[command(subcommand)]
        what: BenchWhat,
    },
    /// Run every stage in order, skipping those that are complete for their inputs.
    Pipeline(PipelineArgs),
}

/// Where a stage command works.
#[derive(Args, Clone)]
pub struct RunArgs {
    /// Size preset.
    #[arg(long, value_enum, default_value = "quick")]
    pub preset: Preset,
    /// Run directory (default runs/<preset>); a stage reads its inputs from it and writes its own sub-directory.
    #[arg(long)]
    pub run: Option<PathBuf>,
}

/// What `pipeline` takes.
#[derive(Args, Clone)]
pub struct PipelineArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// DAgger rounds after the first evaluation: the agent drives, the expert
    /// labels its states, the model is fine-tuned on them and evaluated
    /// again (default: the preset's: 0 on quick, 1 on tiny and paper)
    #[arg(long)]
    pub dagger_rounds: Option<u32>,
    /// What each DAgger round's fine-tune starts from: the run's SFT model
    /// (`sft`, the presets') or the previous round's model (`previous`)
    #[arg(long, value_enum)]
    pub dagger_from: Option<DaggerFrom>,
}

/// What every training stage takes.
#[derive(Args, Clone)]
pub struct TrainArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// Seed (default: the preset's; train-bev: the dataset's).
    #[arg(long)]
    pub seed: Option<u64>,
    /// JSON overrides merged into the preset's training configuration (a whole config.json works too).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// CPU backend.
    #[arg(long, value_enum, default_value = "flex")]
    pub device: Device,
    /// Continue from the stage's checkpoint (the default whenever one exists for the same inputs and configuration).
    #[arg(long, conflicts_with = "fresh")]
    pub resume: bool,
    /// Start over, discarding any checkpoint.
    #[arg(long)]
    pub fresh: bool,
    /// Training threads (0 = every core); results are bit-identical for the same count.
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
}

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct DatasetGenCmd {
    #[command(subcommand)]
    pub action: Option<DatasetAction>,
    #[command(flatten)]
    pub gen: GenArgs,
}

#[derive(Subcommand)]
pub enum DatasetAction {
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

#[derive(Args, Clone)]
pub struct GenArgs {
    #[command(flatten)]
    pub run: RunArgs,
    /// JSON file of config overrides merged into the preset (unknown keys are errors).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Number of detector frames.
    #[arg(long)]
    pub frames: Option<usize>,
    /// Scenarios, comma-separated (default: all).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub scenario: Vec<Scenario>,
    /// Weathers, comma-separated (default: all).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub weather: Vec<Weather>,
    /// Traffic densities, comma-separated (default: all).
    #[arg(long, value_enum, value_delimiter = ',')]
    pub density: Vec<Density>,
    /// Master seed.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Record only shard i of n (disjoint episodes), e.g. 0/4.
    #[arg(long)]
    pub shard: Option<dataset_gen::Shard>,
    /// Which objects to label.
    #[arg(long, value_enum)]
    pub filter_mode: Option<FilterMode>,
    /// Skip the 10 Hz driving logs.
    #[arg(long)]
    pub no_logs: bool,
    /// Output directory (overrides RUN/data).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct TrainBevCmd {
    #[command(subcommand)]
    pub action: Option<TrainBevAction>,
    #[command(flatten)]
    pub train: TrainArgs,
}

#[derive(Subcommand)]
pub enum TrainBevAction {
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
        device: Device,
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

#[derive(Subcommand)]
pub enum SftAction {
    /// LoRA fine-tuning of the base model on RUN/sft/data, then evaluation -> RUN/sft (adapter/, merged/, metrics.json, answers.jsonl).
    Train {
        #[command(flatten)]
        train: TrainArgs,
        /// Base model: an HF model directory or a hub id owner/name (default RUN/base).
        #[arg(long)]
        base: Option<String>,
        /// SFT data directory (default RUN/sft/data).
        #[arg(long)]
        data: Option<PathBuf>,
    },
    /// Maneuver / control-token / reason accuracy, speed and steering MAE, perplexity and latency on a validation split.
    Eval {
        /// HF model directory with tokenizer.json (e.g. RUN/sft/merged).
        #[arg(long)]
        model: PathBuf,
        /// SFT data directory holding val.jsonl.
        #[arg(long)]
        data: PathBuf,
        /// Where metrics.json and answers.jsonl go (default: the model directory).
        #[arg(long)]
        out: Option<PathBuf>,
        #[arg(long, value_enum, default_value = "flex")]
        device: Device,
    },
    /// Mean prompt tokens of every SFT data directory in RUN/sft (full BEV and simplified prompts).
    Tokens {
        #[command(flatten)]
        run: RunArgs,
        /// Tokenizer (default RUN/base/tokenizer.json).
        #[arg(long)]
        tokenizer: Option<PathBuf>,
    },
    /// Train the built-in tokenizer and base model on RUN/sft/data's text -> RUN/base (an HF model directory).
    Base {
        #[command(flatten)]
        run: RunArgs,
        /// Seed of the initial weights.
        #[arg(long)]
        seed: Option<u64>,
        /// SFT data directory (default RUN/sft/data).
        #[arg(long)]
        data: Option<PathBuf>,
        /// Output directory (default RUN/base).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Chat-format SFT records (scene prompt -> control-token answer) from RUN/data's driving logs,
    /// split by the dataset's held-out episodes.
    Data {
        #[command(flatten)]
        run: RunArgs,
        /// Agents from the trained detector in RUN/bev (with tracking) or from the labels.
        #[arg(long, value_enum, default_value = "detector")]
        scenes: SceneSource,
        /// Prompt: the full BEV scene or the simplified 1-D state.
        #[arg(long, value_enum, default_value = "bev")]
        input: InputMode,
        /// Output directory (default RUN/sft/data, RUN/sft/data_simplified for --input simplified).
        #[arg(long)]
        out: Option<PathBuf>,
        /// Keep every k-th decision of each training episode (validation keeps all).
        #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u32).range(1..))]
        train_stride: u32,
        /// The lane the steering token's reference centres on: the ego's own
        /// (a lane change is a residual) or the maneuver's (sft-lora's README).
        #[arg(long, value_enum, default_value = "own_lane")]
        steer_reference: SteerReference,
        /// Which residuals span the steering axis: all decisions' or each
        /// maneuver's (sft-lora's README).
        #[arg(long, value_enum, default_value = "pooled")]
        steer_fit: SteerFit,
        /// What the answers encode: the expert's rule on the record's scene
        /// (what the prompt shows) or its logged decision on the truth
        /// (sft-lora's README).
        #[arg(long, value_enum, default_value = "scene")]
        labels: LabelSource,
        /// Share of the training decisions with a tracked lead that get a
        /// closing counterfactual (the lead moved closer and slower,
        /// labelled by the expert's rule; sft-lora's README). 0: none.
        #[arg(long, default_value_t = sft_lora::counterfactual::CLOSING_SHARE, value_parser = share)]
        closing_share: f64,
        /// Share that get one with the nearest vehicle ahead in a
        /// neighbouring lane closing instead, which the expert does not
        /// brake for (sft-lora's README). 0: none.
        #[arg(long, default_value_t = sft_lora::counterfactual::SIDE_SHARE, value_parser = share)]
        closing_side_share: f64,
        /// Share of the overtaking decisions waiting behind a slow lead that
        /// get a counterfactual with the passing lane cleared, labelled by
        /// the expert's rule (sft-lora's README). 0: none.
        #[arg(long, default_value_t = sft_lora::counterfactual::CLEARED_SHARE, value_parser = share)]
        cleared_share: f64,
        /// Share of the training decisions with a tracked lead that get a
        /// counterfactual with it closing at a time to collision of 5-10 s,
        /// near the expert's braking threshold (sft-lora's README). 0: none.
        #[arg(long, default_value_t = sft_lora::counterfactual::THRESHOLD_SHARE, value_parser = share)]
        threshold_share: f64,
        /// Share of the overtaking decisions behind a tracked lead in the
        /// lane to return to that get a counterfactual with the lead's speed
        /// near the expert's passing threshold (sft-lora's README). 0: none.
        #[arg(long, default_value_t = sft_lora::counterfactual::PASSING_SHARE, value_parser = share)]
        passing_share: f64,
        /// Share of the training decisions that get a counterfactual with
        /// the ego's speed changed by up to 5 m/s, every other vehicle's
        /// kept (sft-lora's README). 0: none.
        #[arg(long, default_value_t = sft_lora::counterfactual::SPEED_SHARE, value_parser = share)]
        speed_share: f64,
        /// Share of the lane-change decisions with a tracked lead that get
        /// a closing counterfactual, kept where the expert's rule brakes
        /// (sft-lora's README). 0: none.
        #[arg(long, default_value_t = sft_lora::counterfactual::PASS_BRAKE_SHARE, value_parser = share)]
        pass_brake_share: f64,
    },
}

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct GptqCmd {
    #[command(subcommand)]
    pub action: Option<GptqAction>,
    #[command(flatten)]
    pub run: RunArgs,
    /// Seed of the calibration draw.
    #[arg(long)]
    pub seed: Option<u64>,
    /// FP32 model directory (default RUN/sft/merged).
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// SFT data directory (default RUN/sft/data).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// Output directory (default RUN/gptq).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Calibration records from the training split (default 128; tiny 16).
    #[arg(long)]
    pub samples: Option<usize>,
    /// Validation records the FP32, GPTQ and RTN models are compared on,
    /// evenly spaced over the split (default: quick 900, else all; 0 = all).
    #[arg(long)]
    pub validation: Option<usize>,
    #[command(flatten)]
    pub quant: QuantArgs,
    /// Start over, discarding finished layers.
    #[arg(long)]
    pub fresh: bool,
}

/// The quantizer's settings.
#[derive(Args, Clone)]
pub struct QuantArgs {
    /// Bits per weight: 2, 3, 4 or 8.
    #[arg(long, default_value_t = 4)]
    pub bits: u32,
    /// Columns per group, -1 for one group per row (default 128; tiny 32).
    #[arg(long, allow_hyphen_values = true)]
    pub group_size: Option<i64>,
    /// Symmetric quantization (default asymmetric, as the study).
    #[arg(long)]
    pub sym: bool,
    /// Act-order (desc_act): columns by descending Hessian diagonal.
    #[arg(long)]
    pub act_order: bool,
    /// Groups' parameters from the original weights, before any update.
    #[arg(long)]
    pub static_groups: bool,
    /// Damping as a fraction of the mean Hessian diagonal.
    #[arg(long, default_value_t = 0.01)]
    pub damp: f64,
}

#[derive(Subcommand)]
pub enum GptqAction {
    /// One linear layer: W [out, in] and X [tokens, in] or H [in, in] -> dequantized, codes, scale, zero, g_idx, output_sq_error.
    Layer {
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        quant: QuantArgs,
        /// Round-to-nearest instead of GPTQ.
        #[arg(long)]
        rtn: bool,
        /// Tokens per calibration sequence in X (0: X is one sequence).
        #[arg(long, default_value_t = 0)]
        seq_len: usize,
    },
    /// Perplexity and decoding agreement of a GPTQ directory against its FP32 model (and RTN).
    Eval {
        /// GPTQ model directory.
        #[arg(long)]
        model: PathBuf,
        /// The FP32 model it was quantized from.
        #[arg(long)]
        fp32: PathBuf,
        /// SFT data directory holding val.jsonl.
        #[arg(long)]
        data: PathBuf,
    },
}

/// How the agent reads and carries out the model's answers (`deploy run` and `deploy eval`).
#[derive(Args)]
pub struct DecodingArgs {
    /// Decode without ruling out lane changes towards a side the road has no lane on.
    #[arg(long)]
    pub no_lane_mask: bool,
    /// How the speed token is read: the bin nearest the mean of the model's distribution or its median bin.
    #[arg(long, value_enum, default_value = "mean")]
    pub speed_decoding: SpeedDecoding,
    /// Factor on the speed change read out before it is rounded to a bin (1: the read-out itself).
    #[arg(long, default_value_t = 1.0, value_parser = positive_gain)]
    pub speed_gain: f64,
    /// Keep a lane change the model has taken 0.5 m into until the ego is in its lane, for at most this long [s] (default 6; 0: off).
    #[arg(long, value_parser = seconds)]
    pub commit_s: Option<f64>,
    /// Who steers a kept lane change: `reference`, the expert's lateral law (the default), or `model`, the steering token.
    #[arg(long, value_enum)]
    pub commit_steer: Option<CommitSteer>,
    /// Keep a committed lane change even where the expert would give it up (a car beside, or one closing from behind within 3 s).
    #[arg(long)]
    pub no_commit_abort: bool,
}

#[derive(Args)]
pub struct SimArgs {
    #[arg(long, value_enum, default_value = "car_following")]
    pub scenario: Scenario,
    #[arg(long, value_enum, default_value = "medium")]
    pub density: Density,
    #[arg(long, value_enum, default_value = "clear")]
    pub weather: Weather,
    /// Seed of the episode.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Preset whose camera and scenario settings to use.
    #[arg(long, value_enum, default_value = "quick")]
    pub preset: Preset,
    /// Upscale factor of the GIF frames.
    #[arg(long, default_value_t = 2)]
    pub scale: u32,
    /// Output GIF.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Subcommand)]
pub enum BenchWhat {
    /// Detector latency (p50/p99) and training samples/s per CPU backend.
    Bev {
        /// Preset whose model and frame size to measure.
        #[arg(long, value_enum, default_value = "quick")]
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
        run: RunArgs,
        /// Validation prompts to time.
        #[arg(long, default_value_t = 200)]
        prompts: usize,
    },
    /// SFT training steps (forward, backward, AdamW) with the output head at every position and at the scored ones only (RUN/base, RUN/sft/data).
    Sft {
        #[command(flatten)]
        run: RunArgs,
        /// Timed steps per way.
        #[arg(long, default_value_t = 20)]
        steps: usize,
    },
    /// GPTQ at real-model widths: Hessian time per 1k tokens, solve time and peak memory per shape, and a 7B projection.
    Gptq {
        /// Shapes, N (square) or ROWSxCOLS ([out, in]); the 7B projection needs 4096, 11008x4096 and 4096x11008.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "256,512,1024,4096,4096x11008,11008x4096"
        )]
        shapes: Vec<String>,
        /// Calibration tokens per shape for the Hessian timing.
        #[arg(long, default_value_t = 16384)]
        tokens: usize,
        /// Tokens per calibration sequence (one Hessian update each).
        #[arg(long, default_value_t = 2048)]
        seq: usize,
        /// Threads (0: every core).
        #[arg(long, default_value_t = 2)]
        threads: usize,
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

#[derive(Subcommand)]
pub enum DeployAction {
    /// Bundle RUN's detector, Int4 model, control spec and prompt format with a manifest and a model card -> RUN/agent.
    Package {
        #[command(flatten)]
        run: RunArgs,
        /// Output directory (default RUN/agent).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Check every file of a bundle against its manifest.
    Verify {
        /// Bundle directory.
        dir: PathBuf,
    },
    /// Drive one closed-loop episode and write it as a GIF (camera, detections, command, reason).
    Run {
        /// Bundle directory.
        #[arg(long)]
        bundle: PathBuf,
        #[arg(long, value_enum, default_value = "car_following")]
        scenario: Scenario,
        #[arg(long, value_enum, default_value = "medium")]
        density: Density,
        #[arg(long, value_enum, default_value = "clear")]
        weather: Weather,
        /// Episode seed; with an evaluated episode's `seed`, `task` and `density` from eval.json it replays that episode.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Who drives.
        #[arg(long, value_enum, default_value = "int4_w4a8")]
        method: Method,
        /// FP32 model directory for the FP32 methods.
        #[arg(long)]
        fp32: Option<PathBuf>,
        /// `measured` or a fixed delay such as 400ms.
        #[arg(long, default_value = "measured")]
        latency: String,
        /// Turn the safety layer on.
        #[arg(long)]
        safety: bool,
        #[command(flatten)]
        decoding: DecodingArgs,
        /// Episode length [s] (default: 30 for car following, 40 otherwise).
        #[arg(long)]
        duration: Option<f64>,
        /// Preset whose scenario settings to use.
        #[arg(long, value_enum, default_value = "quick")]
        preset: Preset,
        /// Output GIF.
        #[arg(long)]
        out: PathBuf,
        /// Also write every decision as a JSON line: the ego's state, the
        /// agent's command and the expert's label for the same state.
        #[arg(long)]
        trace: Option<PathBuf>,
    },
    /// Closed-loop evaluation: trials in groups per task, on seeds disjoint from training -> RUN/eval.
    Eval {
        #[command(flatten)]
        run: RunArgs,
        /// Bundle directory (default RUN/agent).
        #[arg(long)]
        bundle: Option<PathBuf>,
        /// Tasks, comma-separated (default: all three).
        #[arg(long, value_enum, value_delimiter = ',')]
        tasks: Vec<Scenario>,
        /// Methods, comma-separated (default: int4_w4a8,expert).
        #[arg(long, value_enum, value_delimiter = ',', conflicts_with = "all_methods")]
        methods: Vec<Method>,
        /// Every method: int4_w4a8, int4_exact, fp32_engine, fp32_burn, expert, expert_detector.
        #[arg(long)]
        all_methods: bool,
        /// Also run every method with the safety layer on.
        #[arg(long)]
        safety: bool,
        #[command(flatten)]
        decoding: DecodingArgs,
        /// `measured` or a fixed delay such as 400ms.
        #[arg(long)]
        latency: Option<String>,
        #[arg(long, value_enum)]
        weather: Option<Weather>,
        /// Groups and trials per group (default: the preset's; quick 5 x 20).
        #[arg(long)]
        groups: Option<usize>,
        #[arg(long)]
        trials: Option<usize>,
        /// Master seed of the evaluation episodes.
        #[arg(long)]
        seed: Option<u64>,
        /// Worker threads (0: one per core).
        #[arg(long, default_value_t = 0)]
        threads: usize,
        /// Run only shard i of n and write it to --out (join the shards with `deploy merge`).
        #[arg(long, requires = "out")]
        shard: Option<dataset_gen::Shard>,
        /// Shard output file (with --shard only: the whole evaluation goes to RUN/eval).
        #[arg(long, requires = "shard")]
        out: Option<PathBuf>,
        /// Run again even when complete.
        #[arg(long)]
        fresh: bool,
    },
    /// Join the shard files of one evaluation into eval.json and eval.md.
    Merge {
        #[arg(required = true)]
        shards: Vec<PathBuf>,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
    },
    /// Answer JSON-lines requests on stdin/stdout, or on TCP with --listen.
    Serve {
        #[arg(long)]
        bundle: PathBuf,
        /// Address to listen on, e.g. 127.0.0.1:7878.
        #[arg(long)]
        listen: Option<String>,
        #[arg(long)]
        safety: bool,
    },
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `deploy eval --out` names a shard's file: without --shard it is an
    /// error rather than silently evaluating everything into RUN/eval.
    #[test]
    fn eval_out_and_shard_need_each_other() {
        let parse = |args: &[&str]| Cli::try_parse_from([&["bevpilot", "deploy", "eval"][..], args].concat());
        let err = parse(&["--out", "part.json"])
            .err()
            .expect("--out alone is an error")
            .to_string();
        assert!(err.contains("--shard"), "{err}");
        let err = parse(&["--shard", "1/2"])
            .err()
            .expect("--shard alone is an error")
            .to_string();
        assert!(err.contains("--out"), "{err}");
        assert!(parse(&["--shard", "1/2", "--out", "part.json"]).is_ok());
        assert!(parse(&[]).is_ok());
    }
}
