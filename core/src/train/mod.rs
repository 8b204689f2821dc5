//! burn training utilities shared by the detector and the language model:
//! the CPU backend choice, the training thread pool, global-norm gradient
//! clipping, seeded initialization, the optimizer schedule and
//! checkpoints; [`weights`] maps modules to PyTorch / HF tensor names.

pub mod checkpoint;
pub mod weights;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::config::{check_unit, FieldError};
use crate::error::{Error, Result};

pub use checkpoint::{load_checkpoint, save_checkpoint, CHECKPOINT};

/// CPU backend for training and inference.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DeviceKind {
    /// burn-flex: im2col + gemm convolutions (fast).
    #[default]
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

/// AdamW with linear warm-up, cosine decay and global gradient-norm clipping.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct OptimConfig {
    /// Peak learning rate.
    pub lr: f64,
    pub weight_decay: f64,
    /// Linear warm-up length [steps].
    pub warmup_steps: usize,
    /// Learning rate at the end of the cosine, as a share of `lr`.
    pub min_lr_ratio: f64,
    /// Largest global L2 norm of all gradients together (0 = no clipping).
    pub grad_clip_norm: f64,
}

impl OptimConfig {
    /// Learning rate of step `step` (0-based) out of `total`.
    pub fn lr_at(&self, step: usize, total: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = total.saturating_sub(self.warmup_steps).max(1);
        let t = ((step - self.warmup_steps) as f64 / span as f64).min(1.0);
        let min = self.lr * self.min_lr_ratio;
        min + 0.5 * (self.lr - min) * (1.0 + (std::f64::consts::PI * t).cos())
    }
}

impl OptimConfig {
    /// Checks the ranges; field names are relative to the optimizer config.
    pub fn check(&self) -> Result<(), FieldError> {
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(FieldError::new(
                "lr",
                format!("must be a positive learning rate, got {}", self.lr),
            ));
        }
        check_unit("min_lr_ratio", self.min_lr_ratio)?;
        if self.weight_decay < 0.0 || self.grad_clip_norm < 0.0 {
            return Err(FieldError::new(
                "weight_decay",
                "weight_decay and grad_clip_norm must not be negative",
            ));
        }
        Ok(())
    }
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

/// A pool of `threads` workers (0 = one per core) for a training run.
pub fn thread_pool(threads: usize) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| Error::Invalid(format!("cannot start {threads} training threads: {e}")))
}

/// Builds a module whose random initial values come from `seed` alone.
/// burn's random generator is global and parameters draw their values lazily,
/// at first use; so seeding, building and touching every parameter happen
/// under one lock, and two threads initialising at once still each get their
/// own seed's weights.
pub fn seeded<M: Module>(device: &Device, seed: u64, build: impl FnOnce() -> M) -> M {
    static INIT: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = INIT.lock().unwrap_or_else(|e| e.into_inner());
    device.seed(seed);
    let model = build();
    struct Touch;
    impl burn::module::ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            let _ = param.val();
        }
    }
    model.visit(&mut Touch);
    model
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
