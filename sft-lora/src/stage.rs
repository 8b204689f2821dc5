//! `bevpilot sft-lora train`: the whole SFT stage over a run directory.
//! Reads the base model (RUN/base, another directory or a hub id) and
//! RUN/sft/data, fine-tunes (resumably), then writes into RUN/sft:
//!   adapter/     PEFT `adapter_model.safetensors` + `adapter_config.json`
//!   merged/      the merged HF model directory (W + scaling * B A), for quantisation
//!   train.json   the SFT configuration
//!   history.json every step's losses, the validation losses, tokens and time
//!   loss.png     the loss curves
//!   metrics.json the evaluation on the validation split
//! and skips all of it when the outputs are complete for the same configuration.

use std::path::{Path, PathBuf};

use dataset_gen::Preset;
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use train_bev::plot::Chart;
use train_bev::train::{DeviceKind, TrainOptions};

use crate::control::ControlSpace;
use crate::error::{Error, Result};
use crate::eval::{evaluate, SftMetrics};
use crate::llm::{load_dir, save_dir, CausalLm, LlmConfig};
use crate::lora::save_adapter;
use crate::sftdata::{SftRecord, TRAIN, VAL};
use crate::tokenizer::TextTokenizer;
use crate::train::{train, SftConfig, SftState};

pub const ADAPTER: &str = "adapter";
pub const MERGED: &str = "merged";
pub const CONFIG: &str = "train.json";
pub const HISTORY: &str = "history.json";
pub const METRICS: &str = "metrics.json";
pub const TOKENIZER: &str = "tokenizer.json";

#[derive(Debug, Clone)]
pub struct StageOptions {
    pub preset: Preset,
    pub run: PathBuf,
    pub seed: Option<u64>,
    /// Base model: a directory or a hub id (default RUN/base).
    pub base: Option<String>,
    /// SFT records (default RUN/sft/data).
    pub data: Option<PathBuf>,
    /// JSON overrides merged into the preset's SFT configuration.
    pub config: Option<PathBuf>,
    pub device: DeviceKind,
    pub fresh: bool,
    pub threads: usize,
    pub progress: bool,
}

/// What `sft-lora train` reports besides the evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingSummary {
    pub base: String,
    pub trainable_parameters: usize,
    pub parameters: usize,
    pub train_records: usize,
    pub steps: usize,
    pub tokens: usize,
    pub seconds: f64,
    pub tokens_per_s: f64,
    pub final_loss: f64,
    pub final_val_loss: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageMetrics {
    #[serde(flatten)]
    pub eval: SftMetrics,
    pub training: TrainingSummary,
}

pub struct StageOutput {
    pub dir: PathBuf,
    pub metrics: StageMetrics,
    /// False when the outputs were already complete.
    pub ran: bool,
}

/// Reads a split of SFT records, naming the command that writes them.
pub fn read_records(data: &Path, name: &str) -> Result<Vec<SftRecord>> {
    dataset_gen::dataset::read_jsonl(&data.join(name)).map_err(Error::from)
}

/// Loads an HF model directory and its tokenizer (which must hold the
/// control tokens).
pub fn load_model(dir: &Path, device: &burn::tensor::Device) -> Result<(LlmConfig, CausalLm, TextTokenizer)> {
    let tk = TextTokenizer::load(&dir.join(TOKENIZER), &ControlSpace::default())?;
    let (cfg, model) = load_dir(dir, device)?;
    if tk.vocab_size() > cfg.vocab_size {
        return Err(Error::Config {
            path: dir.join(crate::llm::checkpoint::CONFIG),
            field: "vocab_size".into(),
            message: format!(
                "{} is smaller than the tokenizer's {} ids",
                cfg.vocab_size,
                tk.vocab_size()
            ),
        });
    }
    Ok((cfg, model, tk))
}

/// The stage's configuration: the preset's, with the overrides merged in.
pub fn config(opts: &StageOptions) -> Result<SftConfig> {
    let cfg = SftConfig::preset(opts.preset, opts.seed.unwrap_or(0));
    let Some(path) = &opts.config else {
        return Ok(cfg);
    };
    let mut value = serde_json::to_value(&cfg).expect("config serialises");
    dataset_gen::config::merge(&mut value, dataset_gen::config::read_json(path)?);
    let cfg: SftConfig = dataset_gen::config::from_value(value, &path.display().to_string())?;
    cfg.validate()?;
    Ok(cfg)
}

pub fn read_metrics(dir: &Path) -> Result<StageMetrics> {
    let p = dir.join(METRICS);
    let v = dataset_gen::config::read_json(&p)?;
    Ok(dataset_gen::config::from_value(v, &p.display().to_string())?)
}

/// Complete: every output written, for this configuration.
pub fn is_complete(dir: &Path, cfg: &SftConfig) -> bool {
    let files = [
        format!("{ADAPTER}/{}", crate::lora::ADAPTER_WEIGHTS),
        format!("{MERGED}/{}", crate::llm::checkpoint::WEIGHTS),
        format!("{MERGED}/{TOKENIZER}"),
        "loss.png".into(),
    ];
    let same = dataset_gen::config::read_json(&dir.join(CONFIG))
        .ok()
        .and_then(|v| serde_json::from_value::<SftConfig>(v).ok())
        .is_some_and(|c| c == *cfg);
    same && files.iter().all(|f| dir.join(f).exists()) && read_metrics(dir).is_ok()
}

pub fn run_stage(opts: &StageOptions) -> Result<StageOutput> {
    let cfg = config(opts)?;
    let dir = opts.run.join("sft");
    if !opts.fresh && is_complete(&dir, &cfg) {
        return Ok(StageOutput {
            metrics: read_metrics(&dir)?,
            dir,
            ran: false,
        });
    }
    let base_name = opts
        .base
        .clone()
        .unwrap_or_else(|| opts.run.join("base").display().to_string());
    let base_dir = crate::hub::resolve(&base_name)?;
    let data = opts.data.clone().unwrap_or_else(|| dir.join("data"));
    let (train_recs, val_recs) = (read_records(&data, TRAIN)?, read_records(&data, VAL)?);
    let device = opts.device.device();
    let (llm_cfg, base, tk) = load_model(&base_dir, &device)?;
    let parameters = burn::module::Module::num_params(&base);
    if opts.fresh {
        let _ = std::fs::remove_dir_all(dir.join(train_bev::train::CHECKPOINT));
    }
    let topts = TrainOptions {
        device: opts.device,
        resume: !opts.fresh,
        progress: opts.progress,
        stop_after_steps: None,
        threads: opts.threads,
    };
    let (model, state) = train(base, &tk, &train_recs, &val_recs, &cfg, &dir, &topts)?;
    let model = burn::module::Module::valid(&model);
    let trainable = crate::lora::adapter_tensors(&model)
        .values()
        .map(|e| e.values.len())
        .sum();
    let merged = model.clone().merged();
    write_outputs(&model, &merged, &llm_cfg, &tk, &cfg, &state, &base_name, &dir)?;
    let bar = records_bar(opts.progress, "sft-lora eval");
    let eval = evaluate(&merged, &tk, &val_recs, &device, &mut |i, n| {
        bar.set_length(n as u64);
        bar.set_position(i as u64);
    })?;
    bar.finish_and_clear();
    let n = state.history.len().clamp(1, 50);
    let training = TrainingSummary {
        base: base_name,
        trainable_parameters: trainable,
        parameters,
        train_records: if cfg.max_records == 0 {
            train_recs.len()
        } else {
            cfg.max_records.min(train_recs.len())
        },
        steps: state.step,
        tokens: state.tokens,
        seconds: state.seconds,
        tokens_per_s: state.tokens as f64 / state.seconds.max(1e-9),
        final_loss: state.history.iter().rev().take(n).map(|s| s.loss).sum::<f64>() / n as f64,
        final_val_loss: state.val.last().map(|v| v.loss),
    };
    let metrics = StageMetrics { eval, training };
    dataset_gen::io::write_atomic(&dir.join(METRICS), &dataset_gen::io::json_pretty(&metrics))?;
    Ok(StageOutput {
        dir,
        metrics,
        ran: true,
    })
}

/// A progress bar over records (hidden when `show` is false).
pub fn records_bar(show: bool, what: &str) -> ProgressBar {
    dataset_gen::dataset::progress_bar(show, 0, what, "records")
}

/// The adapter (of `model`), the merged model, the configuration, the history and the loss curve.
#[allow(clippy::too_many_arguments)]
fn write_outputs(
    model: &CausalLm,
    merged: &CausalLm,
    llm_cfg: &LlmConfig,
    tk: &TextTokenizer,
    cfg: &SftConfig,
    state: &SftState,
    base_name: &str,
    dir: &Path,
) -> Result<()> {
    save_adapter(model, &cfg.lora, base_name, &dir.join(ADAPTER))?;
    let merged_dir = dir.join(MERGED);
    save_dir(merged, llm_cfg, &merged_dir)?;
    tk.save(&merged_dir.join(TOKENIZER))?;
    dataset_gen::io::write_atomic(&dir.join(CONFIG), &dataset_gen::io::json_pretty(cfg))?;
    dataset_gen::io::write_atomic(&dir.join(HISTORY), &dataset_gen::io::json_pretty(state))?;
    loss_plot(state, &dir.join("loss.png"))
}

/// Training losses (mean over windows of steps) and validation losses.
pub fn loss_plot(state: &SftState, path: &Path) -> Result<()> {
    let window = (state.history.len() / 100).max(1);
    let smooth = |f: fn(&crate::train::StepStats) -> f64| -> Vec<(f64, f64)> {
        state
            .history
            .chunks(window)
            .map(|c| {
                let x = c.iter().map(|s| s.step as f64 + 1.0).sum::<f64>() / c.len() as f64;
                (x, c.iter().map(f).sum::<f64>() / c.len() as f64)
            })
            .collect()
    };
    let val: Vec<(f64, f64)> = state.val.iter().map(|v| (v.step as f64, v.loss)).collect();
    let chart = Chart {
        title: "SFT loss",
        x_label: "step",
        y_label: "loss",
        markers: false,
    };
    chart.draw(
        &[
            ("L = L_ctrl + lambda L_task", smooth(|s| s.loss)),
            ("L_ctrl", smooth(|s| s.ctrl)),
            ("L_task", smooth(|s| s.task)),
            ("validation L", val),
        ],
        path,
    )?;
    Ok(())
}

/// `sft-lora eval --model DIR --data DIR`: evaluates an HF model directory
/// (e.g. RUN/sft/merged) on a validation split; writes `metrics.json` to `out`.
pub fn eval_command(
    model_dir: &Path,
    data: &Path,
    out: &Path,
    device: DeviceKind,
    progress: bool,
) -> Result<SftMetrics> {
    let device = device.device();
    let (_, model, tk) = load_model(model_dir, &device)?;
    let val = read_records(data, VAL)?;
    let bar = records_bar(progress, "sft-lora eval");
    let m = evaluate(&model, &tk, &val, &device, &mut |i, n| {
        bar.set_length(n as u64);
        bar.set_position(i as u64);
    })?;
    bar.finish_and_clear();
    std::fs::create_dir_all(out).map_err(crate::error::io_at(out))?;
    dataset_gen::io::write_atomic(&out.join(METRICS), &dataset_gen::io::json_pretty(&m))?;
    Ok(m)
}
