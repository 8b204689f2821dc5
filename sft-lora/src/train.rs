//! LoRA supervised fine-tuning (study section 3.4): the base model frozen,
//! LoRA adapters on the target projections and the control tokens' rows of
//! the embedding (and of an untied `lm_head`) trained on
//!   L = L_ctrl + lambda * L_task
//! with AdamW, linear warm-up + cosine decay and global-norm clipping.
//! Checkpoints every `checkpoint_every` steps into `out/checkpoint`; a
//! resumed run continues bit for bit where the killed one stopped.

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use bevpilot_core::config::{FieldError, Validate};
use bevpilot_core::seeds::derive;
use bevpilot_core::train::weights::set_trainable;
use bevpilot_core::train::OptimConfig;
use bevpilot_core::train::{clip_global_norm, load_checkpoint, save_checkpoint, TrainOptions, CHECKPOINT};
use bevpilot_core::Preset;
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::Device;
use rand::seq::SliceRandom;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::chat::{encode_with, AnswerLoss, Encoded};
use crate::error::{io_at, Error, Result};
use crate::eval::gain;
use crate::llm::CausalLm;
use crate::lora::{is_trainable, LoraConfig};
use crate::sft::{batch, sft_loss, sft_loss_with, speed_readout, MeanLoss, SpeedBins};
use crate::sftdata::{evenly_spaced, SftRecord};
use crate::tokenizer::{TextTokenizer, PAD};
use dataset_gen::sim::expert::Maneuver;

/// Everything an SFT run is defined by; saved as `train.json` beside its outputs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SftConfig {
    pub lora: LoraConfig,
    /// Train the control tokens' embedding (and untied lm_head) rows too.
    pub trainable_tokens: bool,
    /// Weight of L_task in the loss.
    pub lambda: f64,
    /// Score the reason text's tokens in L_ctrl too (the study leaves them
    /// out; here they are supervised unless this is false).
    #[serde(default = "yes")]
    pub reason_in_loss: bool,
    /// Weight of the speed and steering tokens in L_ctrl against the other
    /// answer tokens (1: the plain mean over the answer). Written only when
    /// it is not 1, so runs configured before it existed stay complete.
    #[serde(
        default = "bevpilot_core::config::one",
        skip_serializing_if = "bevpilot_core::config::is_one"
    )]
    pub control_weight: f64,
    /// Width [bins] of the speed and steering tokens' soft targets (a
    /// Gaussian over the ordered bins around the expert's value, HL-Gauss);
    /// 0: one-hot targets, as runs configured before it existed.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub control_sigma_bins: f64,
    /// Weight mu of the expected-value term on the speed token
    /// (`sft::MeanLoss`: the Huber loss, `SPEED_MEAN_HUBER_MPS` wide, of the
    /// speed change the bins' distribution stands for on average against
    /// the expert's); 0: off, as runs configured before it existed.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub speed_mean_weight: f64,
    pub epochs: usize,
    pub batch_size: usize,
    /// Train on at most this many records, the first ones of the split (0 = all).
    pub max_records: usize,
    /// Repeat-factor sampling over the answer's maneuver (LVIS, Gupta et al.
    /// 2019): a maneuver with a share f of the records appears
    /// max(1, sqrt(t / f)) times as often in every epoch, so lane changes
    /// and braking, a few percent of the expert's decisions, are not drowned
    /// by following. 0 turns it off.
    #[serde(default)]
    pub repeat_threshold: f64,
    /// Split the repeat-factor classes by the size of the speed change too:
    /// the expert's target less the speed the bin on 0 stands for, in
    /// buckets of this width [m/s] (`speed_class`: hold, change, change of
    /// twice the width or more, on either side), so the few decisions that
    /// accelerate or brake hard are repeated like a rare maneuver (the
    /// imbalanced-regression remedy of Yang et al. 2021), each class at most
    /// `SPEED_CLASS_MAX_REPEAT` times: one change-right decision that brakes
    /// is no reason to see it 70 times. 0: the maneuver alone, as runs
    /// configured before it existed.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub repeat_speed_bucket_mps: f64,
    /// Strength tau of the maneuver logit adjustment written into the
    /// model's spec (`adjust`): the maneuver token decodes as the argmax of
    /// logit - tau ln pi, pi each epoch's maneuver shares (repeats
    /// included). 0: the plain argmax, as runs configured before it existed.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub maneuver_adjust_tau: f64,
    pub optim: OptimConfig,
    /// Steps between checkpoints (the last step always writes one).
    pub checkpoint_every: usize,
    /// Validation records scored for the validation loss after each epoch,
    /// evenly spaced over the split.
    pub val_records: usize,
    pub seed: u64,
}

impl SftConfig {
    pub fn preset(preset: Preset, seed: u64) -> Self {
        let (epochs, batch_size, max_records, lr, r) = match preset {
            Preset::Tiny => (2, 8, 48, 3e-3, 8),
            Preset::Quick => (2, 16, 0, 1e-3, 16),
            Preset::Paper => (3, 16, 0, 2e-4, 16),
        };
        // Quick's rate: at 3e-3 two seeds of the same data carried 70 and 39 %
        // of the expert's speed changes (speed gain) and drove 75 / 55 / 85 and
        // 55 / 15 / 73 % closed loop; at 1e-3 0.58 and 0.54, 71 / 53 / 88 and
        // 62 / 51 / 81 %: a narrower spread and a better two-seed mean in
        // overtaking and mixed (sft-lora's README).
        // A maneuver under a quarter of the records is repeated up to
        // sqrt(0.25 / f) times (braking at ~1 % about 5x, lane changes ~2.5x).
        let repeat_threshold = 0.25;
        // Input dropout draws a mask per adapter per step; it is there for
        // longer runs and costs the short quick one time it cannot spare.
        let lora_dropout = if preset == Preset::Quick { 0.0 } else { 0.05 };
        // The speed and steering tokens' weight in L_ctrl: the plain mean.
        // Weight 4 on quick (the same data and base) scored worse on every
        // count: speed MAE 0.473 against 0.444 m/s, steering 0.0038 against
        // 0.0027, macro maneuver accuracy 58.6 against 72.1 %.
        let control_weight = 1.0;
        // Soft speed and steering targets 4 bins wide (0.045 m/s of target
        // speed at 0, 0.17 at 0.5 m/s): on quick (prompt v5, the same base
        // and data) the speed MAE fell from 0.513 to 0.418 m/s (holding the
        // speed 0.527), car-following from 0.625 to 0.442.
        let control_sigma_bins = 4.0;
        Self {
            lora: LoraConfig {
                r,
                lora_alpha: 2.0 * r as f64,
                lora_dropout,
                ..LoraConfig::default()
            },
            trainable_tokens: true,
            // lambda 1 on quick (prompt v6, the twelve-epoch detector's data
            // and base, seed 0): macro maneuver 81.6 against 81.0 %, speed MAE
            // 0.448 against 0.392 m/s, closed loop 85 / 80 / 93 % with
            // collisions 0 / 9 / 3 % against 99 / 87 / 90 % and 0 / 2 / 3 %
            // (sft-lora's README).
            lambda: 0.5,
            reason_in_loss: true,
            control_weight,
            control_sigma_bins,
            speed_mean_weight: 0.0,
            epochs,
            batch_size,
            max_records,
            repeat_threshold,
            repeat_speed_bucket_mps: 0.0,
            maneuver_adjust_tau: 0.0,
            optim: OptimConfig {
                lr,
                weight_decay: 0.0,
                warmup_steps: 20,
                min_lr_ratio: 0.05,
                grad_clip_norm: 1.0,
            },
            checkpoint_every: 200,
            val_records: 256,
            seed,
        }
    }

    /// How the answer's tokens are scored under this configuration.
    pub fn answer_loss(&self) -> AnswerLoss {
        AnswerLoss {
            reason: self.reason_in_loss,
            control_weight: self.control_weight as f32,
            control_sigma_bins: self.control_sigma_bins,
        }
    }
}

/// Where the speed token's expected-value loss turns from quadratic to
/// linear [m/s]: a miss of a hard brake pulls no harder than one of 1 m/s
/// per metre per second, so a few such records do not take over a step.
pub const SPEED_MEAN_HUBER_MPS: f32 = 1.0;

fn yes() -> bool {
    true
}

impl Validate for SftConfig {
    fn validate(&self) -> std::result::Result<(), FieldError> {
        for (field, v) in [
            ("batch_size", self.batch_size),
            ("epochs", self.epochs),
            ("checkpoint_every", self.checkpoint_every),
            ("lora.r", self.lora.r),
        ] {
            if v == 0 {
                return Err(FieldError::new(field, "must be at least 1"));
            }
        }
        if !(self.control_weight > 0.0 && self.control_weight.is_finite()) {
            return Err(FieldError::new(
                "control_weight",
                format!("must be positive, got {}", self.control_weight),
            ));
        }
        if !(0.0..=32.0).contains(&self.control_sigma_bins) {
            return Err(FieldError::new(
                "control_sigma_bins",
                format!("must be in [0, 32] bins (0 = one-hot), got {}", self.control_sigma_bins),
            ));
        }
        if !(0.0..=100.0).contains(&self.speed_mean_weight) {
            return Err(FieldError::new(
                "speed_mean_weight",
                format!("must be in [0, 100] (0 = off), got {}", self.speed_mean_weight),
            ));
        }
        if !(0.0..=1.0).contains(&self.repeat_threshold) {
            return Err(FieldError::new(
                "repeat_threshold",
                format!("must be in [0, 1] (0 = off), got {}", self.repeat_threshold),
            ));
        }
        if !(0.0..=10.0).contains(&self.repeat_speed_bucket_mps) {
            return Err(FieldError::new(
                "repeat_speed_bucket_mps",
                format!("must be in [0, 10] m/s (0 = off), got {}", self.repeat_speed_bucket_mps),
            ));
        }
        if !(0.0..=4.0).contains(&self.maneuver_adjust_tau) {
            return Err(FieldError::new(
                "maneuver_adjust_tau",
                format!("must be in [0, 4] (0 = off), got {}", self.maneuver_adjust_tau),
            ));
        }
        if !(0.0..1.0).contains(&self.lora.lora_dropout) {
            return Err(FieldError::new(
                "lora.lora_dropout",
                format!("must be in [0, 1), got {}", self.lora.lora_dropout),
            ));
        }
        self.optim.check().map_err(|e| e.within("optim"))
    }
}

/// Losses of one optimiser step.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct StepStats {
    pub step: usize,
    pub loss: f64,
    pub ctrl: f64,
    pub task: f64,
    pub lr: f64,
    pub tokens_per_s: f64,
}

/// Validation after an epoch: the losses and the speed token's mean
/// read-out against the expert's speed change (teacher-forced, which for
/// the answer's first token is what generation decodes it from; the
/// expert's change clipped to the axis).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ValStats {
    pub step: usize,
    pub loss: f64,
    pub ctrl: f64,
    pub task: f64,
    /// `eval::Group::speed_gain` of the read-out (0 in files written before
    /// it was logged).
    #[serde(default)]
    pub speed_gain: f64,
    /// Mean |read-out - expert| of the speed change [m/s].
    #[serde(default)]
    pub speed_mae_mps: f64,
}

/// What the checkpoint directory holds besides weights and optimiser state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SftState {
    pub config: SftConfig,
    /// Steps finished.
    pub step: usize,
    pub total_steps: usize,
    pub history: Vec<StepStats>,
    pub val: Vec<ValStats>,
    /// Training tokens (inputs, padding excluded) seen so far.
    pub tokens: usize,
    pub seconds: f64,
}

/// Ids `first..first + n` of the control tokens; the tokenizer must hold
/// them as one contiguous block (ours does).
pub fn control_rows(tk: &TextTokenizer) -> Result<(usize, usize)> {
    let ids: Vec<u32> = tk.spec.special_tokens().iter().map(|t| tk.id(t)).collect();
    let first = ids[0] as usize;
    if ids.iter().enumerate().any(|(i, &id)| id as usize != first + i) {
        return Err(Error::Invalid(
            "the tokenizer's control tokens are not one contiguous block of ids".into(),
        ));
    }
    Ok((first, ids.len()))
}

/// The base model with fresh adapters (from `cfg.seed`) and trainable
/// control-token rows; every other parameter frozen.
pub fn with_adapters(base: CausalLm, tk: &TextTokenizer, cfg: &SftConfig, device: &Device) -> Result<CausalLm> {
    let (first, n) = control_rows(tk)?;
    let model = bevpilot_core::train::seeded(device, derive(cfg.seed, &[0x10a]), || {
        let m = base.with_lora(&cfg.lora, device);
        if cfg.trainable_tokens {
            m.with_trainable_tokens(first, n, device)
        } else {
            m
        }
    });
    Ok(set_trainable(model, &is_trainable))
}

/// The records of one epoch, with repeats: every record of a class with a
/// share f of all records appears r = min(max_repeat, max(1, sqrt(threshold
/// / f))) times in expectation: floor(r) times each, plus a subset drawn
/// from `seed` for the fraction, so every epoch has the same size.
/// `threshold` 0 gives every record once.
pub fn epoch_records<K: Ord + Copy>(classes: &[K], threshold: f64, max_repeat: f64, seed: u64) -> Vec<usize> {
    let mut by_class: std::collections::BTreeMap<K, Vec<usize>> = Default::default();
    for (i, &c) in classes.iter().enumerate() {
        by_class.entry(c).or_default().push(i);
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(classes.len());
    for members in by_class.values() {
        let share = members.len() as f64 / classes.len() as f64;
        let r = if threshold > 0.0 {
            (threshold / share).sqrt().max(1.0).min(max_repeat.max(1.0))
        } else {
            1.0
        };
        let count = (r * members.len() as f64).round() as usize;
        let whole = count / members.len();
        for _ in 0..whole {
            out.extend_from_slice(members);
        }
        let mut rest = members.clone();
        rest.shuffle(&mut rng);
        out.extend_from_slice(&rest[..count - whole * members.len()]);
    }
    out
}

/// Each record's repeat-factor class (its maneuver and speed class) and
/// the most a class is repeated per epoch.
fn repeat_classes(train: &[SftRecord], tk: &TextTokenizer, cfg: &SftConfig) -> (Vec<(Maneuver, i8)>, f64) {
    let classes = train
        .iter()
        .map(|r| {
            let dv = r.control.target_speed - tk.spec.speed_reference(&r.scene.ego);
            (r.control.maneuver, speed_class(dv, cfg.repeat_speed_bucket_mps))
        })
        .collect();
    let max_repeat = if cfg.repeat_speed_bucket_mps > 0.0 {
        SPEED_CLASS_MAX_REPEAT
    } else {
        f64::INFINITY
    };
    (classes, max_repeat)
}

/// How many records of each maneuver one epoch of `cfg` holds (every
/// epoch holds the same counts; only which records fill a fractional
/// repeat is drawn): the prior the model is trained under, which the
/// maneuver logit adjustment divides out.
pub fn epoch_maneuvers(train: &[SftRecord], tk: &TextTokenizer, cfg: &SftConfig) -> BTreeMap<Maneuver, f64> {
    let n = if cfg.max_records == 0 {
        train.len()
    } else {
        cfg.max_records.min(train.len())
    };
    let (classes, max_repeat) = repeat_classes(&train[..n], tk, cfg);
    let mut counts = BTreeMap::new();
    for i in epoch_records(&classes, cfg.repeat_threshold, max_repeat, 0) {
        *counts.entry(classes[i].0).or_insert(0.0) += 1.0;
    }
    counts
}

/// The most a (maneuver, speed class) is repeated per epoch (braking, the
/// rarest maneuver, repeats about 5 times by its maneuver alone on quick).
pub const SPEED_CLASS_MAX_REPEAT: f64 = 5.0;

/// The speed class of a speed change `dv` [m/s] in buckets `width` wide:
/// 0 within one width of holding, +-1 within two, +-2 beyond; always 0 when
/// `width` is 0.
pub fn speed_class(dv: f64, width: f64) -> i8 {
    if width <= 0.0 {
        return 0;
    }
    ((dv / width).trunc().clamp(-2.0, 2.0)) as i8
}

/// One epoch's batches of `records` (indices into `lengths`, repeats
/// allowed): shuffled from `seed`, then, within windows of 32 batches,
/// sorted by length so that a batch pads little; the batches themselves in
/// shuffled order. Every entry of `records` appears once.
pub fn batches(records: &[usize], lengths: &[usize], batch_size: usize, seed: u64) -> Vec<Vec<usize>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut order = records.to_vec();
    order.shuffle(&mut rng);
    let mut out: Vec<Vec<usize>> = Vec::with_capacity(order.len().div_ceil(batch_size));
    for window in order.chunks(batch_size * 32) {
        let mut w = window.to_vec();
        w.sort_by_key(|&i| lengths[i]);
        out.extend(w.chunks(batch_size).map(<[usize]>::to_vec));
    }
    out.shuffle(&mut rng);
    out
}

/// Validation statistics at training step `step`: the mean (L, L_ctrl,
/// L_task) over encoded records, in evaluation mode, and with `speed` (the
/// speed bins) the speed token's mean read-out against the expert's change.
pub fn validation_stats(
    model: &CausalLm,
    items: &[Encoded],
    pad: u32,
    lambda: f64,
    speed: Option<&SpeedBins>,
    step: usize,
    device: &Device,
) -> ValStats {
    let model = model.valid();
    let (mut sum, mut n) = ([0.0; 3], 0usize);
    let mut changes = Vec::new();
    for chunk in items.chunks(16) {
        let b = batch(chunk, pad, device);
        let logits = model.forward_at(b.input.clone(), b.rows.clone());
        if let Some(m) = speed {
            changes.extend(speed_readout(&logits, &b, m));
        }
        let (l, c, t) = sft_loss(logits, &b, lambda);
        for (s, x) in sum.iter_mut().zip([l, c, t]) {
            *s += x.into_scalar::<f32>() as f64 * chunk.len() as f64;
        }
        n += chunk.len();
    }
    let n = n.max(1) as f64;
    let fit = changes
        .iter()
        .fold([0.0; 2], |[ae, ee], (a, e)| [ae + a * e, ee + e * e]);
    ValStats {
        step,
        loss: sum[0] / n,
        ctrl: sum[1] / n,
        task: sum[2] / n,
        speed_gain: gain(fit),
        speed_mae_mps: changes.iter().map(|(a, e)| (a - e).abs()).sum::<f64>() / changes.len().max(1) as f64,
    }
}

/// Fine-tunes `base` (loaded on a plain device) on `train`, checkpointing
/// into `out/checkpoint`, on a pool of `opts.threads` workers.
pub fn train(
    base: CausalLm,
    tk: &TextTokenizer,
    train: &[SftRecord],
    val: &[SftRecord],
    cfg: &SftConfig,
    out: &Path,
    opts: &TrainOptions,
) -> Result<(CausalLm, SftState)> {
    bevpilot_core::train::thread_pool(opts.threads)?.install(|| train_in_pool(base, tk, train, val, cfg, out, opts))
}

fn train_in_pool(
    base: CausalLm,
    tk: &TextTokenizer,
    train: &[SftRecord],
    val: &[SftRecord],
    cfg: &SftConfig,
    out: &Path,
    opts: &TrainOptions,
) -> Result<(CausalLm, SftState)> {
    cfg.validate().map_err(|e| e.at("the SFT configuration"))?;
    let ckpt = out.join(CHECKPOINT);
    std::fs::create_dir_all(&ckpt).map_err(io_at(&ckpt))?;
    let device = opts.device.device();
    let ad = device.clone().autodiff();
    let n = if cfg.max_records == 0 {
        train.len()
    } else {
        cfg.max_records.min(train.len())
    };
    if n == 0 {
        return Err(Error::Invalid("no SFT training records".into()));
    }
    let how = cfg.answer_loss();
    let enc = |r: &SftRecord| encode_with(tk, r, &how);
    let speed_bins = SpeedBins::new(tk);
    let mean = (cfg.speed_mean_weight > 0.0).then(|| MeanLoss {
        weight: cfg.speed_mean_weight,
        bins: speed_bins.clone(),
        huber: SPEED_MEAN_HUBER_MPS,
    });
    let items: Vec<Encoded> = train[..n].iter().map(enc).collect::<Result<_>>()?;
    let val_items: Vec<Encoded> = if cfg.val_records == 0 {
        Vec::new()
    } else {
        evenly_spaced(val, cfg.val_records)
            .iter()
            .map(enc)
            .collect::<Result<_>>()?
    };
    let pad = tk.id(PAD);
    let (classes, max_repeat) = repeat_classes(&train[..n], tk, cfg);
    let epoch_seed = |epoch: usize| derive(cfg.seed, &[0x5f7, epoch as u64]);
    let epoch_len = epoch_records(&classes, cfg.repeat_threshold, max_repeat, 0).len();
    let steps_per_epoch = epoch_len.div_ceil(cfg.batch_size);
    let total_steps = steps_per_epoch * cfg.epochs;
    let mut model = with_adapters(base.fork(&ad).train(), tk, cfg, &ad)?;
    let mut optim = AdamWConfig::new()
        .with_weight_decay(cfg.optim.weight_decay as f32)
        .init();
    let mut state = SftState {
        config: cfg.clone(),
        step: 0,
        total_steps,
        history: Vec::new(),
        val: Vec::new(),
        tokens: 0,
        seconds: 0.0,
    };
    if opts.resume && ckpt.join("state.json").exists() {
        let (m, o, s) = load_checkpoint(&ckpt, model, optim, &ad, |s: &SftState| s.step)?;
        if s.config != *cfg {
            return Err(Error::Invalid(format!(
                "{}: the checkpoint was trained with another configuration; remove it or train without --resume",
                ckpt.display()
            )));
        }
        (model, optim, state) = (set_trainable(m, &is_trainable), o, s);
    }
    let bar = bevpilot_core::progress::bar(opts.progress, total_steps as u64, "sft-lora train", "steps");
    bar.set_position(state.step as u64);
    let mut budget = opts.stop_after_steps.unwrap_or(usize::MAX);
    let lengths: Vec<usize> = items.iter().map(|e| e.input.len()).collect();
    let mut epoch_batches = (usize::MAX, Vec::new());
    while state.step < total_steps {
        if budget == 0 {
            bar.finish_and_clear();
            return Ok((model, state));
        }
        budget -= 1;
        let t0 = Instant::now();
        let (epoch, b) = (state.step / steps_per_epoch, state.step % steps_per_epoch);
        if epoch_batches.0 != epoch {
            let records = epoch_records(&classes, cfg.repeat_threshold, max_repeat, epoch_seed(epoch));
            epoch_batches = (epoch, batches(&records, &lengths, cfg.batch_size, epoch_seed(epoch)));
        }
        let chunk = &epoch_batches.1[b];
        let group: Vec<Encoded> = chunk.iter().map(|&i| items[i].clone()).collect();
        let tokens: usize = group.iter().map(|e| e.input.len()).sum();
        // Dropout masks come from the global generator: seed it per step.
        if cfg.lora.lora_dropout > 0.0 {
            ad.seed(derive(cfg.seed, &[0xd40, state.step as u64]));
        }
        let bt = batch(&group, pad, &ad);
        let (loss, ctrl, task) = sft_loss_with(
            model.forward_at(bt.input.clone(), bt.rows.clone()),
            &bt,
            cfg.lambda,
            mean.as_ref(),
        );
        let mut grads = GradientsParams::from_grads(loss.backward(), &model);
        let (m, _norm) = clip_global_norm(model, &mut grads, cfg.optim.grad_clip_norm);
        let lr = cfg.optim.lr_at(state.step, total_steps);
        model = optim.step(lr, m, grads);
        let l = loss.into_scalar::<f32>() as f64;
        if !l.is_finite() {
            return Err(Error::Invalid(format!("loss became {l} at step {}", state.step)));
        }
        let seconds = t0.elapsed().as_secs_f64();
        let s = StepStats {
            step: state.step,
            loss: l,
            ctrl: ctrl.into_scalar::<f32>() as f64,
            task: task.into_scalar::<f32>() as f64,
            lr,
            tokens_per_s: tokens as f64 / seconds,
        };
        state.history.push(s);
        state.step += 1;
        state.tokens += tokens;
        state.seconds += seconds;
        let recent = &state.history[state.history.len().saturating_sub(20)..];
        let mean = |f: fn(&StepStats) -> f64| recent.iter().map(f).sum::<f64>() / recent.len() as f64;
        bar.set_position(state.step as u64);
        let status = format!(
            "epoch {}/{} loss {:.3} (ctrl {:.3}, task {:.3}) {:.0} tokens/s",
            epoch + 1,
            cfg.epochs,
            mean(|s| s.loss),
            mean(|s| s.ctrl),
            mean(|s| s.task),
            mean(|s| s.tokens_per_s)
        );
        let epoch_end = state.step.is_multiple_of(steps_per_epoch);
        if epoch_end && !val_items.is_empty() {
            let v = validation_stats(
                &model,
                &val_items,
                pad,
                cfg.lambda,
                Some(&speed_bins),
                state.step,
                &device,
            );
            state.val.push(v);
            let line = format!(
                "epoch {:>2}: validation loss {:.4} (ctrl {:.4}, task {:.4}), speed gain {:.2}, speed MAE {:.3} m/s",
                epoch + 1,
                v.loss,
                v.ctrl,
                v.task,
                v.speed_gain,
                v.speed_mae_mps
            );
            bevpilot_core::progress::println(&bar, &line);
        }
        if epoch_end || state.step.is_multiple_of(cfg.checkpoint_every) || state.step == total_steps {
            save_checkpoint(&ckpt, &model, &optim, &state, state.step)?;
            let line = format!("sft-lora train: step {}/{total_steps}, {status}", state.step);
            bevpilot_core::progress::log(&bar, opts.progress, &line);
        }
        bar.set_message(status);
    }
    bar.finish_and_clear();
    Ok((model, state))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_control_weight_is_written_only_when_it_is_not_1() {
        // Configurations from before the field keep their fingerprint.
        let cfg = SftConfig::preset(Preset::Quick, 0);
        let v = serde_json::to_value(&cfg).unwrap();
        assert!(v.get("control_weight").is_none(), "{v}");
        let back: SftConfig = serde_json::from_value(v).unwrap();
        assert_eq!(back.control_weight, 1.0);
        let heavy = SftConfig {
            control_weight: 4.0,
            ..cfg
        };
        let v = serde_json::to_value(&heavy).unwrap();
        assert_eq!(v["control_weight"], 4.0);
        assert_eq!(serde_json::from_value::<SftConfig>(v).unwrap(), heavy);
    }

    #[test]
    fn the_speed_mean_weight_is_written_only_when_it_is_on_and_checked() {
        let cfg = SftConfig::preset(Preset::Quick, 0);
        let v = serde_json::to_value(&cfg).unwrap();
        assert!(v.get("speed_mean_weight").is_none(), "{v}");
        let on = SftConfig {
            speed_mean_weight: 1.0,
            ..cfg
        };
        let v = serde_json::to_value(&on).unwrap();
        assert_eq!(v["speed_mean_weight"], 1.0);
        assert_eq!(serde_json::from_value::<SftConfig>(v).unwrap(), on);
        let bad = SftConfig {
            speed_mean_weight: -1.0,
            ..on
        };
        assert_eq!(bad.validate().unwrap_err().field, "speed_mean_weight");
    }

    #[test]
    fn length_batches_hold_every_record_once_and_pad_little() {
        let lengths: Vec<usize> = (0..1000).map(|i| 100 + (i * 7919) % 150).collect();
        let records: Vec<usize> = (0..1000).collect();
        let b = batches(&records, &lengths, 16, 4);
        assert_eq!(b.len(), 1000usize.div_ceil(16));
        let mut all: Vec<usize> = b.iter().flatten().copied().collect();
        all.sort_unstable();
        assert_eq!(all, (0..1000).collect::<Vec<_>>());
        let pad: usize = b
            .iter()
            .map(|c| {
                let max = c.iter().map(|&i| lengths[i]).max().unwrap();
                c.iter().map(|&i| max - lengths[i]).sum::<usize>()
            })
            .sum();
        // Lengths spread over 150 tokens pad by a few tokens per record, not ~75.
        assert!(pad < 1000 * 10, "{pad} padding tokens");
        assert_eq!(b, batches(&records, &lengths, 16, 4));
    }

    #[test]
    fn speed_classes_split_holding_from_changes_on_either_side() {
        let c = |dv| speed_class(dv, 1.0);
        assert_eq!([c(0.0), c(0.99), c(-0.99)], [0, 0, 0]);
        assert_eq!([c(1.0), c(1.9), c(-1.5)], [1, 1, -1]);
        assert_eq!([c(2.0), c(7.0), c(-9.0)], [2, 2, -2]);
        // Off: one class whatever the change, so the maneuver alone decides.
        assert_eq!(speed_class(-9.0, 0.0), 0);
        // Written only when on, so configurations from before stay complete.
        let cfg = SftConfig::preset(Preset::Quick, 0);
        let v = serde_json::to_value(&cfg).unwrap();
        assert!(v.get("repeat_speed_bucket_mps").is_none(), "{v}");
        let on = SftConfig {
            repeat_speed_bucket_mps: 1.0,
            ..cfg
        };
        let v = serde_json::to_value(&on).unwrap();
        assert_eq!(serde_json::from_value::<SftConfig>(v).unwrap(), on);
        assert!(SftConfig {
            repeat_speed_bucket_mps: -1.0,
            ..on
        }
        .validate()
        .is_err());
    }

    #[test]
    fn repeat_factors_lift_rare_classes_to_the_threshold() {
        // 900 of class 0 (90 %), 90 of class 1 (9 %), 10 of class 2 (1 %).
        let classes: Vec<u8> = (0..1000)
            .map(|i| {
                if i < 900 {
                    0
                } else if i < 990 {
                    1
                } else {
                    2
                }
            })
            .collect();
        let count = |recs: &[usize], c: u8| recs.iter().filter(|&&i| classes[i] == c).count();
        let once = epoch_records(&classes, 0.0, f64::INFINITY, 3);
        assert_eq!(once, (0..1000).collect::<Vec<_>>());
        let r = epoch_records(&classes, 0.25, f64::INFINITY, 3);
        assert_eq!(count(&r, 0), 900, "a common class stays as it is");
        // sqrt(0.25 / 0.09) = 1.667: 150 of 90; sqrt(0.25 / 0.01) = 5: 50 of 10.
        assert_eq!(count(&r, 1), 150);
        assert_eq!(count(&r, 2), 50);
        // Every rare record at least once, each at most ceil(r) times.
        for i in 900..1000 {
            let k = r.iter().filter(|&&j| j == i).count();
            assert!((1..=5).contains(&k), "record {i} appears {k} times");
        }
        // Same size every epoch, a different fraction drawn, reproducible.
        let other = epoch_records(&classes, 0.25, f64::INFINITY, 4);
        assert_eq!(other.len(), r.len());
        assert_ne!(other, r);
        assert_eq!(r, epoch_records(&classes, 0.25, f64::INFINITY, 3));
        // A cap holds the rarest class at 3 repeats (30 of 10), the others as they were.
        let capped = epoch_records(&classes, 0.25, 3.0, 3);
        assert_eq!(
            [count(&capped, 0), count(&capped, 1), count(&capped, 2)],
            [900, 150, 30]
        );
    }
}
