//! The training configuration: model + loss + augmentation + optimiser, saved
//! as `config.json` beside every output, and the presets.

use std::path::Path;

use bevpilot_core::config::{FieldError, Validate};
use bevpilot_core::train::OptimConfig;
use bevpilot_core::Preset;
use dataset_gen::camera::View;
use serde::{Deserialize, Serialize};

use crate::augment::AugmentConfig;
use crate::backbone::BackboneConfig;
use crate::error::Result;
use crate::loss::LossConfig;
use crate::matcher::MatchCost;
use crate::model::{AttrNorm, ModelConfig, QueryKind};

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
            // Nine epochs: on the quick data they gave held-out recall 98.6 %,
            // position error 0.144 m and size error 0.139 m against 98.5 %,
            // 0.128 m and 0.130 m for twelve, in 737 s against 914 s.
            Preset::Quick => (bb(18, 0.25, 3, 16), 64, 1, 2, 9, 16),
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
                center_y_m: view.center_y,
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
            // The tiny model barely trains in its seconds; a lower bar keeps
            // its detections (and so the tracker and agent prompts) non-empty.
            threshold: if preset == Preset::Tiny { 0.3 } else { 0.5 },
            top_k: if preset == Preset::Tiny { 8 } else { 32 },
        }
    }

    /// Reads a full configuration from JSON; errors name the file and field.
    pub fn load(path: &Path) -> Result<Self> {
        let cfg: Self = bevpilot_core::config::load(path)?;
        cfg.validate().map_err(|e| e.at(&path.display().to_string()))?;
        Ok(cfg)
    }

    /// This configuration with the JSON overrides in `path` merged in (a
    /// whole `config.json` replaces everything); unknown keys are errors.
    pub fn with_overrides(self, path: &Path) -> Result<Self> {
        Ok(bevpilot_core::config::with_overrides(self, Some(path))?)
    }
}

impl Validate for TrainConfig {
    fn validate(&self) -> std::result::Result<(), FieldError> {
        self.model.validate().map_err(|e| e.within("model"))?;
        self.loss
            .validate(self.model.attr_dim())
            .map_err(|e| e.within("loss"))?;
        self.optim.check().map_err(|e| e.within("optim"))?;
        if self.batch_size == 0 {
            return Err(FieldError::new("batch_size", "must be at least 1"));
        }
        if self.epochs == 0 {
            return Err(FieldError::new("epochs", "must be at least 1"));
        }
        if !(0.0..1.0).contains(&self.val_fraction) {
            return Err(FieldError::new(
                "val_fraction",
                format!("must be in [0, 1), got {}", self.val_fraction),
            ));
        }
        Ok(())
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
