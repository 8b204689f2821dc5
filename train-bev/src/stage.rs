//! `bevpilot train-bev`: the whole stage over a run directory. Reads
//! `RUN/data`, renders a held-out split with its own seed into
//! `RUN/bev/heldout`, trains (resumably), writes the detector, the loss curve,
//! the detection figures and `metrics.json`. As a [`Stage`] it is complete
//! while the dataset's manifest and the resolved configuration are the ones
//! it was trained on.

use std::path::{Path, PathBuf};
use std::time::Instant;

use bevpilot_core::seeds::derive;
use bevpilot_core::stage::{BoxError, Input, Stage};
use bevpilot_core::train::{DeviceKind, TrainOptions, CHECKPOINT};
use bevpilot_core::{Preset, RunDir};
use dataset_gen::camera::Weather;
use dataset_gen::sim::scenario::Density;
use dataset_gen::{Dataset, DatasetConfig};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::config::TrainConfig;
use crate::data::{load_frames, training_frames, view_of, Frames};
use crate::detector::{Detection, Detector, MANIFEST, WEIGHTS};
use crate::error::{Error, Result};
use crate::metrics::{evaluate, EvalReport};
use crate::plot::{detections_figure, loss_curve};
use crate::train::{train, TrainState};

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

/// What a user may set on the stage; kept in its record for `pipeline`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BevOptions {
    /// Training seed (default: the dataset's).
    pub seed: Option<u64>,
    /// JSON overrides merged into the preset's training configuration.
    pub config: serde_json::Value,
    /// The file the overrides came from, named in errors.
    pub config_from: Option<String>,
    pub device: DeviceKind,
    /// Training threads (0 = every core; see `TrainOptions::threads`).
    pub threads: usize,
}

/// The detector stage of a run directory.
pub struct BevStage {
    pub run: RunDir,
    pub preset: Preset,
    pub opts: BevOptions,
}

impl BevStage {
    pub fn new(run: RunDir, preset: Preset, opts: BevOptions) -> Self {
        Self { run, preset, opts }
    }

    /// The stage as `pipeline` runs it: with the options recorded in `RUN/bev`.
    pub fn in_run(run: &RunDir, preset: Preset) -> Self {
        Self::new(run.clone(), preset, bevpilot_core::stage::remembered(&run.bev()))
    }

    fn dataset(&self) -> Result<Dataset> {
        Dataset::open(&self.run.data()).map_err(|e| {
            Error::Invalid(format!(
                "{e}\n  (run `bevpilot dataset-gen --preset {p} --run {r}` first)",
                p = self.preset.name(),
                r = self.run
            ))
        })
    }

    /// The resolved training configuration for the dataset in `RUN/data`.
    pub fn train_config(&self) -> Result<TrainConfig> {
        config_for(self.preset, &self.opts, &self.dataset()?)
    }
}

impl Stage for BevStage {
    fn name(&self) -> &'static str {
        "train-bev"
    }

    fn dir(&self) -> PathBuf {
        self.run.bev()
    }

    fn inputs(&self) -> Result<Vec<Input>, BoxError> {
        Ok(vec![Input::new(
            "dataset manifest",
            self.run.data().join(dataset_gen::dataset::MANIFEST),
            "dataset-gen",
        )])
    }

    fn config(&self) -> Result<serde_json::Value, BoxError> {
        let data = self.dataset()?;
        Ok(serde_json::json!({
            "train": config_for(self.preset, &self.opts, &data)?,
            "heldout": heldout_config(&data.manifest.config, self.preset),
            "device": self.opts.device,
            "threads": self.opts.threads,
        }))
    }

    fn options(&self) -> serde_json::Value {
        serde_json::to_value(&self.opts).expect("options serialize")
    }

    fn outputs(&self) -> Vec<String> {
        outputs().iter().map(|s| s.to_string()).collect()
    }

    fn verify(&self) -> Result<(), BoxError> {
        Detector::load(&self.dir())?;
        read_metrics(&self.dir())?;
        Ok(())
    }

    fn scratch(&self) -> Vec<PathBuf> {
        vec![self.dir().join(CHECKPOINT)]
    }

    fn run(&self, progress: bool) -> Result<(), BoxError> {
        let m = run_stage(self, progress)?;
        if progress {
            print!("{}", crate::metrics::table(&m.eval));
        }
        Ok(())
    }

    fn report(&self) -> Result<String, BoxError> {
        let m = read_metrics(&self.dir())?;
        let e = &m.eval;
        let t = m.training.as_ref();
        Ok(format!(
            "{}: recall {:.1} %, precision {:.1} %, position error {:.3} m, size error {:.3} m; trained {} epochs in {:.1} s ({:.1} samples/s)",
            e.scope,
            100.0 * e.recall,
            100.0 * e.precision,
            e.position_error_m,
            e.size_error_m,
            t.map(|t| t.epochs).unwrap_or(0),
            t.map(|t| t.seconds).unwrap_or(0.0),
            t.map(|t| t.samples_per_s).unwrap_or(0.0),
        ))
    }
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

fn config_for(preset: Preset, opts: &BevOptions, data: &Dataset) -> Result<TrainConfig> {
    let view = view_of(data);
    let mut cfg = TrainConfig::preset(preset, &view, data.manifest.seed);
    if let Some(s) = opts.seed {
        cfg.seed = s;
    }
    let origin = opts.config_from.as_deref().unwrap_or("the train-bev options");
    let cfg = bevpilot_core::config::merged(&cfg, opts.config.clone(), origin)?;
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

pub fn read_metrics(dir: &Path) -> Result<StageMetrics> {
    Ok(bevpilot_core::config::load(&dir.join(METRICS))?)
}

/// Trains (resuming from `RUN/bev/checkpoint`), evaluates on the held-out
/// split and writes every output.
fn run_stage(stage: &BevStage, progress: bool) -> Result<StageMetrics> {
    let opts = &stage.opts;
    let data = stage.dataset()?;
    let cfg = config_for(stage.preset, opts, &data)?;
    let dir = stage.run.bev();
    std::fs::create_dir_all(&dir).map_err(|e| Error::Invalid(format!("{}: {e}", dir.display())))?;
    bevpilot_core::io::write_json(&dir.join(CONFIG), &cfg)?;
    let frames = training_frames(&data.dir)?;
    let held = heldout(&data, stage.preset, &dir.join(HELDOUT), progress)?;
    let t0 = Instant::now();
    let topts = TrainOptions {
        resume: true,
        progress,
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
    bevpilot_core::io::write_json(&dir.join(METRICS), &metrics)?;
    Ok(metrics)
}

fn summary(
    state: &TrainState,
    det: &Detector,
    train_frames: usize,
    opts: &BevOptions,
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
        let name = bevpilot_core::config::variant_name(&density);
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
    bevpilot_core::io::write_json(&out.join(METRICS), &metrics)?;
    Ok(metrics)
}

/// `bevpilot train-bev export`: re-writes the detector's weights with the
/// PyTorch names and its manifest as metadata to `out`.
pub fn export_command(model: &Path, out: &Path) -> Result<usize> {
    let det = Detector::load(model)?;
    det.export(out)?;
    Ok(bevpilot_core::train::weights::export_tensors(&det.model).len())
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
