//! The training loop: AdamW with warm-up + cosine, global gradient-norm
//! clipping, per-epoch validation loss, an atomic checkpoint after every epoch
//! and `resume` from it. Written by hand rather than on burn-train's learner
//! because the step needs the Hungarian matcher between forward and loss, a
//! clip over the global gradient norm (burn's clipping is per tensor) and a
//! resume that replays the same shuffles and augmentations bit for bit.

use std::path::{Path, PathBuf};
use std::time::Instant;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::store::ModuleRecord;
use burn::tensor::{Device, Tensor};
use dataset_gen::seeds::derive;
use image::RgbImage;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::augment::augment;
use crate::config::TrainConfig;
use crate::data::{images_tensor, targets, Frames};
use crate::error::{Error, IoContext, Result};
use crate::loss::{detection_loss, LossParts};
use crate::model::BevDetr;

/// CPU backend for training and inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum DeviceKind {
    /// burn-flex: im2col + gemm convolutions (fast).
    Flex,
    /// burn-ndarray: direct-loop convolutions.
    Ndarray,
}

impl DeviceKind {
    pub fn device(self) -> Device {
        match self {
            Self::Flex => Device::flex(),
            #[allow(deprecated)]
            Self::Ndarray => Device::ndarray(),
        }
    }
}

/// One epoch's statistics.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochStats {
    pub epoch: usize,
    pub train: LossParts,
    pub val: Option<LossParts>,
    pub lr: f64,
    pub seconds: f64,
    pub samples_per_s: f64,
}

/// What the checkpoint directory holds besides the weights and optimiser state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainState {
    pub config: TrainConfig,
    /// Epochs finished.
    pub epochs_done: usize,
    pub step: usize,
    pub history: Vec<EpochStats>,
}

pub const CHECKPOINT: &str = "checkpoint";

/// Splits frames into training and validation indices by episode (every
/// episode whose seeded draw falls under `val_fraction` is held out).
pub fn split(frames: &Frames, val_fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
    let (mut train, mut val) = (Vec::new(), Vec::new());
    for (i, s) in frames.samples.iter().enumerate() {
        let draw = derive(seed, &[0x5e11, s.episode]) as f64 / u64::MAX as f64;
        if draw < val_fraction {
            val.push(i)
        } else {
            train.push(i)
        }
    }
    if train.is_empty() {
        std::mem::swap(&mut train, &mut val);
    }
    (train, val)
}

/// Sum of squares of every gradient, then every gradient scaled by `scale`.
struct GradNorm<'a> {
    grads: &'a GradientsParams,
    sum: Option<Tensor<1>>,
}

impl ModuleVisitor for GradNorm<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            let s = g.powf_scalar(2.0).sum();
            self.sum = Some(match self.sum.take() {
                Some(t) => t + s,
                None => s,
            });
        }
    }
}

struct GradScale<'a> {
    grads: &'a mut GradientsParams,
    scale: f64,
}

impl ModuleMapper for GradScale<'_> {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register(param.id, g.mul_scalar(self.scale));
        }
        param
    }
}

/// Clips the global L2 norm of all gradients to `max_norm`; returns the norm before clipping.
pub fn clip_global_norm<M: Module>(model: M, grads: &mut GradientsParams, max_norm: f64) -> (M, f64) {
    let mut v = GradNorm { grads, sum: None };
    model.visit(&mut v);
    let norm = v.sum.map(|s| (s.into_scalar::<f32>() as f64).sqrt()).unwrap_or(0.0);
    if max_norm > 0.0 && norm > max_norm {
        let mut m = GradScale {
            grads,
            scale: max_norm / (norm + 1e-6),
        };
        return (model.map(&mut m), norm);
    }
    (model, norm)
}

/// Loss of the model on frames without augmentation (validation mode).
pub fn evaluate_loss(
    model: &BevDetr,
    cfg: &TrainConfig,
    frames: &Frames,
    idx: &[usize],
    device: &Device,
) -> Option<LossParts> {
    if idx.is_empty() {
        return None;
    }
    let model = model.valid();
    let mut acc = LossParts::default();
    let mut n = 0.0;
    for chunk in idx.chunks(cfg.batch_size) {
        let imgs: Vec<&RgbImage> = chunk.iter().map(|&i| &frames.samples[i].image).collect();
        let tg: Vec<Vec<f32>> = chunk
            .iter()
            .map(|&i| targets(&frames.samples[i].objects, &cfg.model))
            .collect();
        let outs = model.forward(images_tensor(&imgs, device), &cfg.model);
        let (total, [obj, attr]) = detection_loss(&outs, &tg, &cfg.loss);
        let w = chunk.len() as f64;
        acc.total += total.into_scalar::<f32>() as f64 * w;
        acc.obj += obj.into_scalar::<f32>() as f64 * w;
        acc.attr += attr.into_scalar::<f32>() as f64 * w;
        n += w;
    }
    Some(LossParts {
        total: acc.total / n,
        obj: acc.obj / n,
        attr: acc.attr / n,
    })
}

/// How to run a training.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainOptions {
    pub device: DeviceKind,
    /// Continue from `out/checkpoint` when one exists.
    pub resume: bool,
    pub progress: bool,
    /// Stop after this many steps of this call, mid-epoch, without writing
    /// the partial epoch: what a killed run leaves behind.
    pub stop_after_steps: Option<usize>,
    /// Worker threads for the tensor kernels (0 = every core). A run is
    /// bit-reproducible for a given thread count; another count splits the
    /// sums differently and changes the last bits.
    pub threads: usize,
}

impl TrainOptions {
    pub fn new(device: DeviceKind) -> Self {
        Self {
            device,
            resume: true,
            progress: false,
            stop_after_steps: None,
            threads: 0,
        }
    }
}

/// Trains on `frames`, checkpointing into `out/checkpoint` after every epoch,
/// on a thread pool of `opts.threads` workers.
pub fn train(cfg: &TrainConfig, frames: &Frames, out: &Path, opts: &TrainOptions) -> Result<(BevDetr, TrainState)> {
    thread_pool(opts.threads)?.install(|| train_in_pool(cfg, frames, out, opts))
}

/// A pool of `threads` workers (0 = one per core) for a training run.
pub fn thread_pool(threads: usize) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::Invalid(format!("cannot start {threads} training threads: {e}")))
}

fn train_in_pool(cfg: &TrainConfig, frames: &Frames, out: &Path, opts: &TrainOptions) -> Result<(BevDetr, TrainState)> {
    let (device_kind, resume, progress) = (opts.device, opts.resume, opts.progress);
    cfg.validate().map_err(Error::Invalid)?;
    let ckpt = out.join(CHECKPOINT);
    std::fs::create_dir_all(&ckpt).at(&ckpt)?;
    let device = device_kind.device();
    let ad = device.clone().autodiff();
    let mut model = cfg.model.init_seeded(&ad, cfg.seed);
    let mut optim = AdamWConfig::new()
        .with_weight_decay(cfg.optim.weight_decay as f32)
        .init();
    let mut state = TrainState {
        config: cfg.clone(),
        epochs_done: 0,
        step: 0,
        history: Vec::new(),
    };
    if resume && ckpt.join("state.json").exists() {
        let (m, o, s) = load_checkpoint(&ckpt, model, optim, &ad, |s: &TrainState| s.epochs_done)?;
        if s.config != *cfg {
            return Err(Error::Invalid(format!(
                "{}: the checkpoint was trained with another configuration; remove it or train without --resume",
                ckpt.display()
            )));
        }
        (model, optim, state) = (m, o, s);
    }
    let (train_idx, val_idx) = split(frames, cfg.val_fraction, cfg.seed);
    let steps_per_epoch = train_idx.len().div_ceil(cfg.batch_size);
    let total_steps = steps_per_epoch * cfg.epochs;
    let bar = dataset_gen::dataset::progress_bar(progress, total_steps as u64, "train-bev", "steps");
    bar.set_position(state.step as u64);
    let mut budget = opts.stop_after_steps.unwrap_or(usize::MAX);
    for epoch in state.epochs_done..cfg.epochs {
        let t0 = Instant::now();
        let mut order = train_idx.clone();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(derive(
            cfg.seed,
            &[0xe90c, epoch as u64],
        )));
        let mut acc = LossParts::default();
        let mut lr = 0.0;
        for (b, chunk) in order.chunks(cfg.batch_size).enumerate() {
            if budget == 0 {
                bar.finish_and_clear();
                return Ok((model, state));
            }
            budget -= 1;
            let batch: Vec<(RgbImage, Vec<f32>)> = chunk
                .par_iter()
                .enumerate()
                .map(|(j, &i)| {
                    let s = &frames.samples[i];
                    let mut rng =
                        ChaCha8Rng::seed_from_u64(derive(cfg.seed, &[0xa06, epoch as u64, b as u64, j as u64]));
                    let (img, objs) = augment(
                        &s.image,
                        &s.objects,
                        &frames.view,
                        frames.filter_mode,
                        &cfg.augment,
                        &mut rng,
                    );
                    let t = targets(&objs, &cfg.model);
                    (img, t)
                })
                .collect();
            let imgs: Vec<&RgbImage> = batch.iter().map(|(i, _)| i).collect();
            let tg: Vec<Vec<f32>> = batch.iter().map(|(_, t)| t.clone()).collect();
            let outs = model.forward(images_tensor(&imgs, &ad), &cfg.model);
            let (loss, [obj, attr]) = detection_loss(&outs, &tg, &cfg.loss);
            let mut grads = GradientsParams::from_grads(loss.backward(), &model);
            let (m, _norm) = clip_global_norm(model, &mut grads, cfg.optim.grad_clip_norm);
            lr = cfg.optim.lr_at(state.step, total_steps);
            model = optim.step(lr, m, grads);
            let l = loss.into_scalar::<f32>() as f64;
            if !l.is_finite() {
                return Err(Error::Invalid(format!(
                    "loss became {l} at epoch {epoch}, step {}",
                    state.step
                )));
            }
            acc.total += l;
            acc.obj += obj.into_scalar::<f32>() as f64;
            acc.attr += attr.into_scalar::<f32>() as f64;
            state.step += 1;
            bar.set_position(state.step as u64);
            let n = (b + 1) as f64;
            bar.set_message(format!(
                "epoch {}/{} loss {:.4} lr {lr:.2e}",
                epoch + 1,
                cfg.epochs,
                acc.total / n
            ));
        }
        let n = steps_per_epoch.max(1) as f64;
        let train_parts = LossParts {
            total: acc.total / n,
            obj: acc.obj / n,
            attr: acc.attr / n,
        };
        let val = evaluate_loss(&model, cfg, frames, &val_idx, &device);
        let seconds = t0.elapsed().as_secs_f64();
        state.history.push(EpochStats {
            epoch,
            train: train_parts,
            val,
            lr,
            seconds,
            samples_per_s: train_idx.len() as f64 / seconds,
        });
        state.epochs_done = epoch + 1;
        save_checkpoint(&ckpt, &model, &optim, &state, state.epochs_done)?;
        let line = format!(
            "epoch {:>3}: train loss {:.4} (obj {:.4}, attr {:.4}), val loss {}, {:.1} samples/s",
            epoch + 1,
            train_parts.total,
            train_parts.obj,
            train_parts.attr,
            val.map(|v| format!("{:.4}", v.total)).unwrap_or_else(|| "-".into()),
            train_idx.len() as f64 / seconds
        );
        if progress {
            bar.println(line);
        } else {
            eprintln!("{line}");
        }
    }
    bar.finish_and_clear();
    Ok((model, state))
}

fn tmp(path: &Path) -> PathBuf {
    path.with_extension("tmp")
}

fn record_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Weights {
        path: path.to_path_buf(),
        message: e.to_string(),
    }
}

/// Writes weights, optimiser state and `state.json` (written last: a
/// checkpoint counts only once its state file names its `index`, the epoch
/// or step it holds). Files of other indices are removed afterwards.
pub fn save_checkpoint<M: Module, S: Serialize>(
    dir: &Path,
    model: &M,
    optim: &burn::optim::ModuleOptimizer,
    state: &S,
    index: usize,
) -> Result<()> {
    let mpath = dir.join(format!("model-{index}.bpk"));
    let opath = dir.join(format!("optim-{index}.bpk"));
    model
        .clone()
        .into_record()
        .save(tmp(&mpath))
        .map_err(|x| record_err(&mpath, x))?;
    std::fs::rename(tmp(&mpath), &mpath).at(&mpath)?;
    optim.save(tmp(&opath)).map_err(|x| record_err(&opath, x))?;
    std::fs::rename(tmp(&opath), &opath).at(&opath)?;
    let spath = dir.join("state.json");
    dataset_gen::io::write_atomic(&spath, &dataset_gen::io::json_pretty(state))?;
    // Older files are no longer referenced.
    let keep = [mpath, opath];
    for entry in std::fs::read_dir(dir).at(dir)?.flatten() {
        let p = entry.path();
        let name = entry.file_name().to_string_lossy().into_owned();
        let ours = (name.starts_with("model-") || name.starts_with("optim-")) && name.ends_with(".bpk");
        if ours && !keep.contains(&p) {
            let _ = std::fs::remove_file(p);
        }
    }
    Ok(())
}

/// Reads `state.json`, then the weights and optimiser state of the index
/// `index(&state)` names. Weights load on a plain device, then fork to the
/// training `device`: fork makes every parameter a fresh leaf that tracks
/// gradients again.
pub fn load_checkpoint<M: Module, S: DeserializeOwned>(
    dir: &Path,
    model: M,
    optim: burn::optim::ModuleOptimizer,
    device: &Device,
    index: impl Fn(&S) -> usize,
) -> Result<(M, burn::optim::ModuleOptimizer, S)> {
    let spath = dir.join("state.json");
    let text = std::fs::read_to_string(&spath).at(&spath)?;
    let state: S = serde_json::from_str(&text).map_err(|e| record_err(&spath, e))?;
    let e = index(&state);
    let mpath = dir.join(format!("model-{e}.bpk"));
    let opath = dir.join(format!("optim-{e}.bpk"));
    let record = ModuleRecord::load(&mpath).map_err(|x| record_err(&mpath, x))?;
    let plain = model.valid();
    let model = plain
        .try_load_record(record)
        .map_err(|x| record_err(&mpath, x))?
        .fork(device)
        .train();
    let optim = optim.load(&opath).map_err(|x| record_err(&opath, x))?;
    Ok((model, optim, state))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::augment::AugmentConfig;
    use crate::data::load_frames;
    use crate::detector::Detector;
    use crate::testutil::{temp_dir, tiny};
    use dataset_gen::Preset;

    fn tiny_config(frames: &Frames) -> TrainConfig {
        let mut cfg = TrainConfig::preset(Preset::Tiny, &frames.view, 3);
        cfg.epochs = 2;
        cfg.val_fraction = 0.2;
        cfg
    }

    fn outputs(det: &Detector, frames: &Frames) -> Vec<(Vec<f32>, Vec<f32>)> {
        let imgs: Vec<&RgbImage> = frames.samples.iter().take(4).map(|s| &s.image).collect();
        det.raw(&imgs).unwrap()
    }

    #[test]
    fn overfitting_one_batch_cuts_the_loss_tenfold() {
        let frames = load_frames(tiny()).unwrap();
        let mut cfg = tiny_config(&frames);
        cfg.augment = AugmentConfig::none();
        cfg.optim.warmup_steps = 10;
        let device = Device::flex().autodiff();
        let mut model = cfg.model.init_seeded(&device, 1);
        let mut optim = AdamWConfig::new().with_weight_decay(0.0).init();
        let batch: Vec<&crate::data::Sample> = frames
            .samples
            .iter()
            .filter(|s| !s.objects.is_empty())
            .take(4)
            .collect();
        let imgs: Vec<&RgbImage> = batch.iter().map(|s| &s.image).collect();
        let tg: Vec<Vec<f32>> = batch.iter().map(|s| targets(&s.objects, &cfg.model)).collect();
        let mut losses = Vec::new();
        for step in 0..150 {
            let outs = model.forward(images_tensor(&imgs, &device), &cfg.model);
            let (loss, _) = detection_loss(&outs, &tg, &cfg.loss);
            losses.push(loss.clone().into_scalar::<f32>());
            let mut grads = GradientsParams::from_grads(loss.backward(), &model);
            let (m, _) = clip_global_norm(model, &mut grads, 1.0);
            model = optim.step(cfg.optim.lr_at(step, 150), m, grads);
        }
        let (first, last) = (losses[0], *losses.last().unwrap());
        assert!(last < first / 10.0, "loss went from {first} to {last}");
    }

    #[test]
    fn global_clipping_scales_all_gradients_to_the_norm() {
        let frames = load_frames(tiny()).unwrap();
        let cfg = tiny_config(&frames);
        let device = Device::flex().autodiff();
        let model = cfg.model.init(&device);
        let imgs: Vec<&RgbImage> = frames.samples.iter().take(2).map(|s| &s.image).collect();
        let tg: Vec<Vec<f32>> = frames
            .samples
            .iter()
            .take(2)
            .map(|s| targets(&s.objects, &cfg.model))
            .collect();
        let outs = model.forward(images_tensor(&imgs, &device), &cfg.model);
        let (loss, _) = detection_loss(&outs, &tg, &cfg.loss);
        let mut grads = GradientsParams::from_grads(loss.backward(), &model);
        let (model, before) = clip_global_norm(model, &mut grads, 1e-3);
        assert!(before > 1e-3);
        let (_, after) = clip_global_norm(model, &mut grads, 0.0);
        assert!((after - 1e-3).abs() < 1e-5, "norm after clipping {after}");
    }

    #[test]
    fn resume_after_an_interrupted_epoch_equals_an_uninterrupted_run() {
        let frames = load_frames(tiny()).unwrap();
        let cfg = tiny_config(&frames);
        let opts = TrainOptions::new(DeviceKind::Flex);
        let clean = temp_dir("resume-clean");
        let (m1, s1) = train(&cfg, &frames, &clean, &opts).unwrap();
        // Killed in the middle of epoch 2: epoch 1 is checkpointed, epoch 2 is not.
        let cut = temp_dir("resume-cut");
        let steps = frames.samples.len().div_ceil(cfg.batch_size);
        let (_, partial) = train(
            &cfg,
            &frames,
            &cut,
            &TrainOptions {
                stop_after_steps: Some(steps / 2 + 1 + steps.min(1)),
                ..opts
            },
        )
        .unwrap();
        let saved: TrainState =
            serde_json::from_str(&std::fs::read_to_string(cut.join(CHECKPOINT).join("state.json")).unwrap()).unwrap();
        assert_eq!(saved.epochs_done, 1);
        assert!(partial.step > saved.step, "the cut run went past the checkpoint");
        let (m2, s2) = train(&cfg, &frames, &cut, &opts).unwrap();
        assert_eq!(s2.epochs_done, 2);
        assert_eq!(s1.step, s2.step);
        let d1 = Detector::new(m1, cfg.model.clone(), 0.5, 8, Device::flex());
        let d2 = Detector::new(m2, cfg.model.clone(), 0.5, 8, Device::flex());
        assert_eq!(outputs(&d1, &frames), outputs(&d2, &frames));
        assert_eq!(s1.history[1].train, s2.history[1].train);
    }

    #[test]
    fn weights_round_trip_gives_identical_outputs() {
        let frames = load_frames(tiny()).unwrap();
        let mut cfg = tiny_config(&frames);
        cfg.epochs = 1;
        let dir = temp_dir("roundtrip");
        let (model, _) = train(&cfg, &frames, &dir, &TrainOptions::new(DeviceKind::Flex)).unwrap();
        let det = Detector::new(model, cfg.model.clone(), 0.3, 8, Device::flex());
        det.save(&dir).unwrap();
        let back = Detector::load(&dir).unwrap();
        assert_eq!(outputs(&det, &frames), outputs(&back, &frames));
        // The burnpack checkpoint restores the same weights too.
        let fresh = cfg.model.init(&Device::flex());
        let ckpt = dir.join(CHECKPOINT);
        let (m, _, state) = load_checkpoint(
            &ckpt,
            fresh,
            AdamWConfig::new().init(),
            &Device::flex(),
            |s: &TrainState| s.epochs_done,
        )
        .unwrap();
        assert_eq!(state.epochs_done, 1);
        let ck = Detector::new(m, cfg.model.clone(), 0.3, 8, Device::flex());
        assert_eq!(outputs(&det, &frames), outputs(&ck, &frames));
    }

    #[test]
    fn flex_and_ndarray_agree() {
        let frames = load_frames(tiny()).unwrap();
        let cfg = tiny_config(&frames);
        let dir = temp_dir("parity");
        let flex = Device::flex();
        let det = Detector::new(cfg.model.init_seeded(&flex, 5), cfg.model.clone(), 0.5, 8, flex);
        det.save(&dir).unwrap();
        let nd = Detector::load_on(&dir, DeviceKind::Ndarray).unwrap();
        for ((p1, a1), (p2, a2)) in outputs(&det, &frames).into_iter().zip(outputs(&nd, &frames)) {
            for (x, y) in p1.iter().zip(&p2).chain(a1.iter().zip(&a2)) {
                assert!((x - y).abs() < 1e-4, "flex {x} vs ndarray {y}");
            }
        }
    }
}
