//! `bevpilot sft-lora train`: the whole SFT stage over a run directory.
//! Reads the base model (RUN/base, another directory or a hub id) and
//! RUN/sft/data, fine-tunes (resumably), then writes into RUN/sft:
//!   adapter/     PEFT `adapter_model.safetensors` + `adapter_config.json`
//!   merged/      the merged HF model directory (W + scaling * B A), for quantisation
//!   train.json   the SFT configuration
//!   history.json every step's losses, the validation losses, tokens and time
//!   loss.png     the loss curves
//!   metrics.json the evaluation on the validation split

use std::path::{Path, PathBuf};

use bevpilot_core::plot::Chart;
use bevpilot_core::stage::{BoxError, Input, Stage};
use bevpilot_core::train::{DeviceKind, TrainOptions, CHECKPOINT};
use bevpilot_core::{Preset, RunDir};
use serde::{Deserialize, Serialize};

use super::{read_records, records_bar, TOKENIZER};
use crate::control::ControlSpec;
use crate::error::{Error, Result};
use crate::eval::{evaluate, SftMetrics};
use crate::llm::{load_dir, save_dir, CausalLm, LlmConfig};
use crate::lora::save_adapter;
use crate::sftdata::{TRAIN, VAL};
use crate::tokenizer::TextTokenizer;
use crate::train::{train, SftConfig, SftState};

pub const ADAPTER: &str = "adapter";
pub const MERGED: &str = "merged";
pub const CONFIG: &str = "train.json";
pub const HISTORY: &str = "history.json";
pub const METRICS: &str = "metrics.json";
/// Each validation record's answer, one JSON line each (`eval::Answered`).
pub const ANSWERS: &str = "answers.jsonl";

/// What a user may set; kept in the stage's record for `pipeline`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Options {
    pub seed: Option<u64>,
    /// Base model: a directory or a hub id (default RUN/base).
    pub base: Option<String>,
    /// SFT records (default RUN/sft/data).
    pub data: Option<PathBuf>,
    /// JSON overrides merged into the preset's SFT configuration.
    pub config: serde_json::Value,
    /// The file the overrides came from, named in errors.
    pub config_from: Option<String>,
    pub device: DeviceKind,
    pub threads: usize,
}

/// The LoRA SFT stage of a run directory.
pub struct TrainStage {
    pub run: RunDir,
    pub preset: Preset,
    pub opts: Options,
}

impl TrainStage {
    pub fn new(run: RunDir, preset: Preset, opts: Options) -> Self {
        Self { run, preset, opts }
    }

    /// The stage as `pipeline` runs it: with the options recorded in RUN/sft.
    pub fn in_run(run: &RunDir, preset: Preset) -> Self {
        Self::new(run.clone(), preset, bevpilot_core::stage::remembered(&run.sft()))
    }

    fn data(&self) -> PathBuf {
        self.opts.data.clone().unwrap_or_else(|| self.run.sft_data())
    }

    /// The base model's name as given, and its directory.
    fn base(&self) -> Result<(String, PathBuf)> {
        match &self.opts.base {
            Some(b) => Ok((b.clone(), crate::hub::resolve(b)?)),
            None => Ok((self.run.base().display().to_string(), self.run.base())),
        }
    }

    /// The stage's configuration: the preset's, with the overrides merged in.
    pub fn sft_config(&self) -> Result<SftConfig> {
        let cfg = SftConfig::preset(self.preset, self.opts.seed.unwrap_or(0));
        let origin = self.opts.config_from.as_deref().unwrap_or("the sft-lora train options");
        Ok(bevpilot_core::config::merged(&cfg, self.opts.config.clone(), origin)?)
    }
}

impl Stage for TrainStage {
    fn name(&self) -> &'static str {
        "sft-lora train"
    }

    fn dir(&self) -> PathBuf {
        self.run.sft()
    }

    fn inputs(&self) -> Result<Vec<Input>, BoxError> {
        let (_, base) = self.base()?;
        let mut v = super::model_inputs(&base, "base model", "sft-lora base");
        v.extend(super::record_inputs(&self.data()));
        Ok(v)
    }

    fn config(&self) -> Result<serde_json::Value, BoxError> {
        Ok(serde_json::json!({
            "sft": self.sft_config()?,
            "base": self.base()?.0,
            "device": self.opts.device,
            "threads": self.opts.threads,
        }))
    }

    fn options(&self) -> serde_json::Value {
        serde_json::to_value(&self.opts).expect("options serialize")
    }

    fn outputs(&self) -> Vec<String> {
        vec![
            format!("{ADAPTER}/{}", crate::lora::ADAPTER_WEIGHTS),
            format!("{ADAPTER}/{}", crate::lora::ADAPTER_CONFIG),
            format!("{MERGED}/{}", crate::llm::checkpoint::WEIGHTS),
            format!("{MERGED}/{}", crate::llm::checkpoint::CONFIG),
            format!("{MERGED}/{TOKENIZER}"),
            format!("{MERGED}/{}", crate::control::CONTROL),
            CONFIG.into(),
            METRICS.into(),
            ANSWERS.into(),
        ]
    }

    fn verify(&self) -> Result<(), BoxError> {
        read_metrics(&self.dir())?;
        Ok(())
    }

    fn scratch(&self) -> Vec<PathBuf> {
        vec![self.dir().join(CHECKPOINT)]
    }

    fn run(&self, progress: bool) -> Result<(), BoxError> {
        run_stage(self, progress)?;
        Ok(())
    }

    fn report(&self) -> Result<String, BoxError> {
        let m = read_metrics(&self.dir())?;
        let t = &m.training;
        Ok(format!(
            "{} trainable of {} parameters, {} records, {} steps, {} tokens in {:.1} s ({:.0} tokens/s), final loss {:.4}\n{}",
            t.trainable_parameters,
            t.parameters,
            t.train_records,
            t.steps,
            t.tokens,
            t.seconds,
            t.tokens_per_s,
            t.final_loss,
            crate::eval::table(&m.eval).trim_end()
        ))
    }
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

/// Loads an HF model directory with its tokenizer and control spec
/// (`control.json`; the tokenizer must hold its tokens).
pub fn load_model(dir: &Path, device: &burn::tensor::Device) -> Result<(LlmConfig, CausalLm, TextTokenizer)> {
    load_model_with(dir, &ControlSpec::load(dir)?, device)
}

/// Loads an HF model directory whose tokenizer must hold the control
/// tokens of `spec` (a base model from elsewhere has no `control.json`).
pub fn load_model_with(
    dir: &Path,
    spec: &ControlSpec,
    device: &burn::tensor::Device,
) -> Result<(LlmConfig, CausalLm, TextTokenizer)> {
    let tk = TextTokenizer::load(&dir.join(TOKENIZER), spec)?;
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

pub fn read_metrics(dir: &Path) -> Result<StageMetrics> {
    Ok(bevpilot_core::config::load(&dir.join(METRICS))?)
}

/// Fine-tunes (resuming from RUN/sft/checkpoint), writes the adapter, the
/// merged model and the evaluation.
fn run_stage(stage: &TrainStage, progress: bool) -> Result<StageMetrics> {
    let opts = &stage.opts;
    let cfg = stage.sft_config()?;
    let dir = stage.dir();
    let (base_name, base_dir) = stage.base()?;
    let data = stage.data();
    let (train_recs, val_recs) = (read_records(&data, TRAIN)?, read_records(&data, VAL)?);
    let device = opts.device.device();
    let (llm_cfg, base, tk) = load_model_with(&base_dir, &ControlSpec::load(&data)?, &device)?;
    let parameters = burn::module::Module::num_params(&base);
    let topts = TrainOptions {
        device: opts.device,
        resume: true,
        progress,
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
    let tk = adjusted(tk, &train_recs, &cfg);
    write_outputs(&model, &merged, &llm_cfg, &tk, &cfg, &state, &base_name, &dir)?;
    let eval = evaluate_shown(&merged, &tk, &val_recs, &device, progress, &dir)?;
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
    bevpilot_core::io::write_json(&dir.join(METRICS), &metrics)?;
    Ok(metrics)
}

/// `tk` with the maneuver logit adjustment of `cfg` in its spec (`adjust`),
/// what the merged model is saved and evaluated with.
fn adjusted(mut tk: TextTokenizer, train: &[crate::sftdata::SftRecord], cfg: &SftConfig) -> TextTokenizer {
    let counts = crate::train::epoch_maneuvers(train, &tk, cfg);
    tk.spec.maneuver_bias = crate::adjust::ManeuverBias::logit_adjustment(&counts, cfg.maneuver_adjust_tau);
    tk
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
    tk.save_dir(&merged_dir)?;
    bevpilot_core::io::write_json(&dir.join(CONFIG), cfg)?;
    bevpilot_core::io::write_json(&dir.join(HISTORY), state)?;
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
/// (e.g. RUN/sft/merged) on a validation split; writes `metrics.json` and
/// `answers.jsonl` to `out`.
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
    let m = evaluate_shown(&model, &tk, &val, &device, progress, out)?;
    bevpilot_core::io::write_json(&out.join(METRICS), &m)?;
    Ok(m)
}

/// [`evaluate`] behind a progress bar that counts finished decodes (they
/// finish out of order, a few at a time); each record's answer goes to
/// `out`/`answers.jsonl`.
fn evaluate_shown(
    model: &CausalLm,
    tk: &TextTokenizer,
    records: &[crate::sftdata::SftRecord],
    device: &burn::tensor::Device,
    progress: bool,
    out: &Path,
) -> Result<SftMetrics> {
    let bar = records_bar(progress, "sft-lora eval");
    bar.set_length(records.len() as u64);
    let (m, answers) = evaluate(model, tk, records, device, &|_, _| bar.inc(1))?;
    bar.finish_and_clear();
    bevpilot_core::io::write_atomic(&out.join(ANSWERS), &bevpilot_core::io::jsonl(&answers))?;
    Ok(m)
}
