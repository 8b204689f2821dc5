//! The training configuration: model + loss + augmentation + optimiser, saved
//! as `config.json` beside every output, and the presets.

use std::path::Path;

use dataset_gen::camera::View;
use dataset_gen::Preset;
use serde::{Deserialize, Serialize};

use crate::augment::AugmentConfig;
use crate::backbone::BackboneConfig;
use crate::error::{Error, Result};
use crate::loss::LossConfig;
use crate::matcher::MatchCost;
use crate::model::{AttrNorm, ModelConfig, QueryKind};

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

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    pub model: ModelConfig,
    pub loss: LossConfig,
    pub augment: AugmentConfig,
    pub optim: OptimConfig,
    pub batch_size: usize,
    pub epochs: usize,
    /// Share of episodes held out of training for the validation loss.
    pub val_fraction: f64,
    pub seed: u64,
    /// Existence probability a detection needs.
    pub threshold: f32,
    /// Most detections per frame (highest scores first; no NMS).
    pub top_k: usize,
}

impl TrainConfig {
    /// The preset's configuration for frames rendered with `view`.
    pub fn preset(preset: Preset, view: &View, seed: u64) -> Self {
        let (backbone, d_model, enc, dec, epochs, batch) = match preset {
            Preset::Tiny => (bb(18, 0.125, 3, 8), 32, 1, 2, 6, 8),
            Preset::Quick => (bb(18, 0.25, 3, 16), 64, 1, 2, 12, 16),
            Preset::Paper => (
                BackboneConfig {
                    stem_kernel: 7,
                    ..bb(34, 1.0, 4, 16)
                },
                256,
                6,
                6,
                50,
                16,
            ),
        };
        let heads = if d_model >= 128 { 8 } else { 4 };
        Self {
            model: ModelConfig {
                backbone,
                d_model,
                heads,
                enc_layers: enc,
                dec_layers: dec,
                d_ff: 2 * d_model,
                queries: QueryKind::Anchor,
                num_queries: 16,
                heading: false,
                attr_norm: AttrNorm::Isotropic,
                image_w: view.width as usize,
                image_h: view.height as usize,
                half_x_m: view.half_x,
                half_y_m: view.half_y,
            },
            loss: LossConfig {
                lambda_obj: 0.3,
                pos_weight: 5.0,
                attr_weights: vec![1.0, 1.0, 0.8, 0.8],
                aux_loss: true,
                matching: MatchCost {
                    cost_obj: 1.0,
                    cost_l1: 5.0,
                },
            },
            augment: AugmentConfig {
                flip_prob: 0.5,
                crop_prob: 0.5,
                crop_px: 6,
                rotate_prob: 0.2,
                rotate_deg: 3.0,
                jitter_prob: 0.8,
                jitter: 0.15,
            },
            optim: OptimConfig {
                lr: 1e-3,
                weight_decay: 1e-4,
                warmup_steps: if preset == Preset::Tiny { 5 } else { 100 },
                min_lr_ratio: 0.02,
                grad_clip_norm: 1.0,
            },
            batch_size: batch,
            epochs,
            val_fraction: 0.05,
            seed,
            threshold: 0.5,
            top_k: 32,
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        self.model.validate()?;
        self.loss.validate(self.model.attr_dim())?;
        if self.batch_size == 0 || self.epochs == 0 {
            return Err("batch_size and epochs must be at least 1".into());
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            return Err(format!("val_fraction must be in [0, 1), got {}", self.val_fraction));
        }
        Ok(())
    }

    /// Reads a full configuration from JSON; errors name the file and field.
    pub fn load(path: &Path) -> Result<Self> {
        Self::checked(dataset_gen::config::read_json(path)?, path)
    }

    /// This configuration with the JSON overrides in `path` merged in (a
    /// whole `config.json` replaces everything); unknown keys are errors.
    pub fn with_overrides(self, path: &Path) -> Result<Self> {
        let mut value = serde_json::to_value(&self).expect("config serialises");
        dataset_gen::config::merge(&mut value, dataset_gen::config::read_json(path)?);
        Self::checked(value, path)
    }

    fn checked(value: serde_json::Value, path: &Path) -> Result<Self> {
        let cfg: Self = dataset_gen::config::from_value(value, &path.display().to_string())?;
        cfg.validate().map_err(|message| Error::Config {
            path: path.to_path_buf(),
            field: "(config)".into(),
            message,
        })?;
        Ok(cfg)
    }
}

fn bb(depth: usize, width: f64, stages: usize, out_stride: usize) -> BackboneConfig {
    BackboneConfig {
        depth,
        width,
        stages,
        out_stride,
        stem_kernel: 3,
    }
}
