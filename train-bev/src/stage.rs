//! `bevpilot train-bev`: the whole stage over a run directory. Reads
//! `RUN/data`, renders a held-out split with its own seed into
//! `RUN/bev/heldout`, trains (resumably), writes the detector, the loss curve,
//! the detection figures and `metrics.json`, and skips all of it when the
//! outputs are already complete for the same configuration.

use std::path::{Path, PathBuf};
use std::time::Instant;

use dataset_gen::camera::Weather;
use dataset_gen::seeds::derive;
use dataset_gen::sim::scenario::Density;
use dataset_gen::{Dataset, DatasetConfig, Preset};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::data::{load_frames, view_of, Frames};
use crate::detector::{Detection, Detector, MANIFEST, WEIGHTS};
use crate::error::{Error, Result};
use crate::metrics::{evaluate, EvalReport};
use crate::plot::{detections_figure, loss_curve};
use crate::train::{train, DeviceKind, TrainOptions, TrainState};

pub const HELDOUT: &str = "heldout";
pub const METRICS: &str = "metrics.json";
pub const CONFIG: &str = "config.json";

/// How the model was trained, kept in `metrics.json` beside the evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingSummary {
    pub device: DeviceKind,
    pub threads: usize,
    pub epochs: usize,
    pub parameters: usize,
    pub train_frames: usize,
    /// Wall-clock of the training in this process (a resumed run counts its part).
    pub seconds: f64,
    /// Sum of the per-epoch times in the history.
    pub epoch_seconds: f64,
    pub samples_per_s: f64,
    pub final_train_loss: f64,
    pub final_val_loss: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StageMetrics {
    #[serde(flatten)]
    pub eval: EvalReport,
    pub training: Option<TrainingSummary>,
}

#[derive(Debug, Clone)]
pub struct StageOptions {
    pub preset: Preset,
    pub run: PathBuf,
    pub seed: Option<u64>,
    /// JSON overrides merged into the preset's training configuration.
    pub config: Option<PathBuf>,
    pub device: DeviceKind,
    /// Start over instead of resuming from a checkpoint.
    pub fresh: bool,
    /// Training threads (see `TrainOptions::threads`).
    pub threads: usize,
    pub progress: bool,
}

#[derive(Debug, Clone)]
pub struct StageOutput {
    pub dir: PathBuf,
    pub metrics: StageMetrics,
    /// False when complete outputs were found and nothing was run.
    pub ran: bool,
}

/// Held-out frames per preset: own seed, twice the frame stride (more
/// episodes per frame), no driving logs.
pub fn heldout_config(train_cfg: &DatasetConfig, preset: Preset) -> DatasetConfig {
    DatasetConfig {
        seed: derive(train_cfg.seed, &[0x4e1d]),
        frames: match preset {
            Preset::Tiny => 24,
            Preset::Quick => 900,
            Preset::Paper => 3000,
        },
        frame_stride: train_cfg.frame_stride * 2,
        logs: false,
        ..train_cfg.clone()
    }
}

fn heldout(data: &Dataset, preset: Preset, dir: &Path, progress: bool) -> Result<Frames> {
    let cfg = heldout_config(&data.manifest.config, preset);
    let fresh = Dataset::open(dir).map(|d| d.manifest.config != cfg).unwrap_or(true);
    if fresh {
        let _ = std::fs::remove_dir_all(dir);
        dataset_gen::generate(&cfg, dir, None, progress)?;
    }
    load_frames(dir)
}

fn config_for(opts: &StageOptions, data: &Dataset) -> Result<TrainConfig> {
    let view = view_of(data);
    let mut cfg = TrainConfig::preset(opts.preset, &view, data.manifest.seed);
    if let Some(p) = &opts.config {
        cfg = cfg.with_overrides(p)?;
    }
    if let Some(s) = opts.seed {
        cfg.seed = s;
    }
    let m = &cfg.model;
    if m.image_w != view.width as usize || m.image_h != view.height as usize {
        return Err(Error::Invalid(format!(
            "the configuration expects {}x{} frames, {} has {}x{}",
            m.image_w,
            m.image_h,
            data.dir.display(),
            view.width,
            view.height
        )));
    }
    Ok(cfg)
}

/// Whether `dir` holds a finished stage for `cfg` (config, detector and metrics readable).
pub fn is_complete(dir: &Path, cfg: &TrainConfig) -> bool {
    let same = TrainConfig::load(&dir.join(CONFIG)).map(|c| c == *cfg).unwrap_or(false);
    same && Detector::load(dir).is_ok() && read_metrics(dir).is_ok()
}

pub fn read_metrics(dir: &Path) -> Result<StageMetrics> {
    let path = dir.join(METRICS);
    let v = dataset_gen::config::read_json(&path)?;
    serde_json::from_value(v).map_err(|e| Error::Config {
        path,
        field: "(metrics)".into(),
        message: e.to_string(),
    })
}

pub fn run_stage(opts: &StageOptions) -> Result<StageOutput> {
    let data_dir = opts.run.join("data");
    let data = Dataset::open(&data_dir).map_err(|e| {
        Error::Invalid(format!(
            "{e}\n  (run `bevpilot dataset-gen --preset {p} --run {r}` first)",
            p = opts.preset.name(),
            r = opts.run.display()
        ))
    })?;
    let cfg = config_for(opts, &data)?;
    let dir = opts.run.join("bev");
    if !opts.fresh && is_complete(&dir, &cfg) {
        return Ok(StageOutput {
            metrics: read_metrics(&dir)?,
            dir,
            ran: false,
        });
    }
    if opts.fresh {
        let _ = std::fs::remove_dir_all(dir.join(crate::train::CHECKPOINT));
    }
    std::fs::create_dir_all(&dir).map_err(|source| Error::Io {
        path: dir.clone(),
        source,
    })?;
    dataset_gen::io::write_atomic(&dir.join(CONFIG), &dataset_gen::io::json_pretty(&cfg))?;
    let frames = load_frames(&data_dir)?;
    let held = heldout(&data, opts.preset, &dir.join(HELDOUT), opts.progress)?;
    let t0 = Instant::now();
    let topts = TrainOptions {
        resume: !opts.fresh,
        progress: opts.progress,
        threads: opts.threads,
        ..TrainOptions::new(opts.device)
    };
    let (model, state) = train(&cfg, &frames, &dir, &topts)?;
    let seconds = t0.elapsed().as_secs_f64();
    let detector = Detector::new(model, cfg.model.clone(), cfg.threshold, cfg.top_k, opts.device.device());
    detector.save(&dir)?;
    loss_curve(&state.history, &dir.join("loss.png"))?;
    let eval = evaluate(&detector, &held, cfg.batch_size)?;
    figures(&detector, &held, &dir)?;
    let metrics = StageMetrics {
        eval,
        training: Some(summary(&state, &detector, frames.samples.len(), opts, seconds)),
    };
    dataset_gen::io::write_atomic(&dir.join(METRICS), &dataset_gen::io::json_pretty(&metrics))?;
    Ok(StageOutput {
        dir,
        metrics,
        ran: true,
    })
}

fn summary(
    state: &TrainState,
    det: &Detector,
    train_frames: usize,
    opts: &StageOptions,
    seconds: f64,
) -> TrainingSummary {
    use burn::module::Module;
    let epoch_seconds: f64 = state.history.iter().map(|h| h.seconds).sum();
    let last = state.history.last();
    TrainingSummary {
        device: opts.device,
        threads: opts.threads,
        epochs: state.epochs_done,
        parameters: det.model.num_params(),
        train_frames,
        seconds,
        epoch_seconds,
        samples_per_s: state.history.iter().map(|h| h.samples_per_s).sum::<f64>() / state.history.len().max(1) as f64,
        final_train_loss: last.map(|h| h.train.total).unwrap_or(f64::NAN),
        final_val_loss: last.and_then(|h| h.val.map(|v| v.total)),
    }
}

/// `detections_{low,medium,high}.png`: three held-out clear-weather frames of
/// each density (fewer when the split has fewer), predictions in red.
pub fn figures(det: &Detector, held: &Frames, dir: &Path) -> Result<()> {
    for density in Density::ALL {
        let picks: Vec<_> = held
            .samples
            .iter()
            .filter(|s| s.density == density && s.weather == Weather::Clear)
            .step_by(7)
            .take(3)
            .collect();
        let imgs: Vec<&RgbImage> = picks.iter().map(|s| &s.image).collect();
        let dets: Vec<Vec<Detection>> = if imgs.is_empty() {
            Vec::new()
        } else {
            det.detect_batch(&imgs)?
        };
        let panels: Vec<_> = picks
            .iter()
            .zip(&dets)
            .map(|(s, d)| (&s.image, s.objects.as_slice(), d.as_slice()))
            .collect();
        let name = dataset_gen::config::variant_name(&density);
        detections_figure(&panels, &held.view, &dir.join(format!("detections_{name}.png")))?;
    }
    Ok(())
}

/// `bevpilot train-bev eval`: evaluates the detector in `model` on `data`;
/// writes `metrics.json` into `out` (keeping a training summary found there).
pub fn eval_command(data: &Path, model: &Path, out: &Path, device: DeviceKind) -> Result<StageMetrics> {
    let det = Detector::load_on(model, device)?;
    let frames = load_frames(data)?;
    let m = &det.manifest.model;
    if frames.view.width as usize != m.image_w || frames.view.height as usize != m.image_h {
        return Err(Error::Invalid(format!(
            "{}: frames are {}x{}, the detector expects {}x{}",
            data.display(),
            frames.view.width,
            frames.view.height,
            m.image_w,
            m.image_h
        )));
    }
    let eval = evaluate(&det, &frames, 16)?;
    let training = read_metrics(out).ok().and_then(|m| m.training);
    let metrics = StageMetrics { eval, training };
    std::fs::create_dir_all(out).map_err(|source| Error::Io {
        path: out.to_path_buf(),
        source,
    })?;
    dataset_gen::io::write_atomic(&out.join(METRICS), &dataset_gen::io::json_pretty(&metrics))?;
    Ok(metrics)
}

/// `bevpilot train-bev export`: re-writes the detector's weights with the
/// PyTorch names and its manifest as metadata to `out`.
pub fn export_command(model: &Path, out: &Path) -> Result<usize> {
    let det = Detector::load(model)?;
    det.export(out)?;
    Ok(crate::weights::export_tensors(&det.model).len())
}

/// Files a finished stage directory holds.
pub fn outputs() -> [&'static str; 8] {
    [
        CONFIG,
        METRICS,
        WEIGHTS,
        MANIFEST,
        "loss.png",
        "detections_low.png",
        "detections_medium.png",
        "detections_high.png",
    ]
}
