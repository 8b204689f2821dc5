//! The training loop: AdamW with warm-up + cosine, global gradient-norm
//! clipping, per-epoch validation loss, an atomic checkpoint after every epoch
//! and `resume` from it. Written by hand rather than on burn-train's learner
//! because the step needs the Hungarian matcher between forward and loss, a
//! clip over the global gradient norm (burn's clipping is per tensor) and a
//! resume that replays the same shuffles and augmentations bit for bit.

use std::path::Path;
use std::time::Instant;

use bevpilot_core::seeds::derive;
use bevpilot_core::train::{clip_global_norm, load_checkpoint, save_checkpoint, thread_pool, TrainOptions, CHECKPOINT};
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::Device;
use image::RgbImage;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::augment::augment;
use crate::config::TrainConfig;
use crate::data::{images_tensor, targets, Frames};
use crate::error::{Error, IoContext, Result};
use crate::loss::{detection_loss, LossParts};
use crate::model::BevDetr;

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

/// Trains on `frames`, checkpointing into `out/checkpoint` after every epoch,
/// on a thread pool of `opts.threads` workers.
pub fn train(cfg: &TrainConfig, frames: &Frames, out: &Path, opts: &TrainOptions) -> Result<(BevDetr, TrainState)> {
    thread_pool(opts.threads)?.install(|| train_in_pool(cfg, frames, out, opts))
}

fn train_in_pool(cfg: &TrainConfig, frames: &Frames, out: &Path, opts: &TrainOptions) -> Result<(BevDetr, TrainState)> {
    let (device_kind, resume, progress) = (opts.device, opts.resume, opts.progress);
    bevpilot_core::config::Validate::validate(cfg).map_err(|e| e.at("the training configuration"))?;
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
    let bar = bevpilot_core::progress::bar(progress, total_steps as u64, "train-bev", "steps");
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
        bevpilot_core::progress::println(&bar, &line);
    }
    bar.finish_and_clear();
    Ok((model, state))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::augment::AugmentConfig;
    use crate::data::load_frames;
    use crate::detector::Detector;
    use crate::testutil::{temp_dir, tiny};
    use bevpilot_core::train::DeviceKind;
    use bevpilot_core::Preset;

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
        let clean_tmp = temp_dir("resume-clean");
        let clean = clean_tmp.path();
        let (m1, s1) = train(&cfg, &frames, clean, &opts).unwrap();
        // Killed in the middle of epoch 2: epoch 1 is checkpointed, epoch 2 is not.
        let cut_tmp = temp_dir("resume-cut");
        let cut = cut_tmp.path();
        let steps = frames.samples.len().div_ceil(cfg.batch_size);
        let (_, partial) = train(
            &cfg,
            &frames,
            cut,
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
        let (m2, s2) = train(&cfg, &frames, cut, &opts).unwrap();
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
        let dir_tmp = temp_dir("roundtrip");
        let dir = dir_tmp.path();
        let (model, _) = train(&cfg, &frames, dir, &TrainOptions::new(DeviceKind::Flex)).unwrap();
        let det = Detector::new(model, cfg.model.clone(), 0.3, 8, Device::flex());
        det.save(dir).unwrap();
        let back = Detector::load(dir).unwrap();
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
        let dir_tmp = temp_dir("parity");
        let dir = dir_tmp.path();
        let flex = Device::flex();
        let det = Detector::new(cfg.model.init_seeded(&flex, 5), cfg.model.clone(), 0.5, 8, flex);
        det.save(dir).unwrap();
        let nd = Detector::load_on(dir, DeviceKind::Ndarray).unwrap();
        for ((p1, a1), (p2, a2)) in outputs(&det, &frames).into_iter().zip(outputs(&nd, &frames)) {
            for (x, y) in p1.iter().zip(&p2).chain(a1.iter().zip(&a2)) {
                assert!((x - y).abs() < 1e-4, "flex {x} vs ndarray {y}");
            }
        }
    }
}
