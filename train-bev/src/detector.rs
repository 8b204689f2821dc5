//! The inference API the later stages use: `Detector::load(dir)` and
//! `detect(&RgbImage)`, returning ego-frame boxes in metres with scores.
//! Detections are the queries whose existence probability passes the
//! threshold, highest first, at most `top_k` (one-to-one matching makes NMS
//! unnecessary).

use std::collections::HashMap;
use std::path::Path;

use bevpilot_core::config::FieldError;
use burn::module::Module;
use burn::tensor::activation::sigmoid;
use burn::tensor::Device;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::data::{decode_attrs, images_tensor, MEAN, STD};
use crate::error::{Error, IoContext, Result};
use crate::model::{BevDetr, ModelConfig};
use bevpilot_core::train::weights::{load_safetensors, to_safetensors};
use bevpilot_core::train::DeviceKind;

pub const WEIGHTS: &str = "detector.safetensors";
pub const MANIFEST: &str = "detector.json";
pub const FORMAT: &str = "bevpilot-bev-detector";

/// One detected vehicle in the ego frame (x right, y forward).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Detection {
    /// Centre [m].
    pub x: f64,
    pub y: f64,
    /// Width across and length along the vehicle [m].
    pub w: f64,
    pub l: f64,
    /// Existence probability.
    pub score: f64,
    /// Relative heading [deg], when the model predicts it.
    pub yaw: Option<f64>,
}

/// `detector.json`: everything needed to run the weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectorManifest {
    pub format: String,
    pub version: u32,
    pub model: ModelConfig,
    pub threshold: f32,
    pub top_k: usize,
    /// Input normalisation (p / 255 - mean) / std, per channel alike.
    pub pixel_mean: f32,
    pub pixel_std: f32,
    pub weights: String,
}

#[derive(Debug, Clone)]
pub struct Detector {
    pub model: BevDetr,
    pub manifest: DetectorManifest,
    pub device: Device,
}

impl Detector {
    pub fn new(model: BevDetr, cfg: ModelConfig, threshold: f32, top_k: usize, device: Device) -> Self {
        Self {
            model: model.valid().to_device(&device),
            manifest: DetectorManifest {
                format: FORMAT.into(),
                version: 1,
                model: cfg,
                threshold,
                top_k,
                pixel_mean: MEAN,
                pixel_std: STD,
                weights: WEIGHTS.into(),
            },
            device,
        }
    }

    /// Loads `dir/detector.json` and its weights on the flex CPU backend.
    pub fn load(dir: &Path) -> Result<Self> {
        Self::load_on(dir, DeviceKind::Flex)
    }

    pub fn load_on(dir: &Path, kind: DeviceKind) -> Result<Self> {
        let mpath = dir.join(MANIFEST);
        let manifest: DetectorManifest = bevpilot_core::config::load(&mpath)?;
        let origin = mpath.display().to_string();
        if manifest.format != FORMAT {
            let e = FieldError::new("format", format!("expected `{FORMAT}`, found `{}`", manifest.format));
            return Err(e.at(&origin).into());
        }
        manifest.model.validate().map_err(|e| e.within("model").at(&origin))?;
        let device = kind.device();
        let wpath = dir.join(&manifest.weights);
        let bytes = std::fs::read(&wpath).at(&wpath)?;
        let model = load_safetensors(manifest.model.init(&device), &bytes, &wpath)?;
        Ok(Self {
            model: model.valid(),
            manifest,
            device,
        })
    }

    /// Writes `detector.safetensors` (config in its metadata) and `detector.json`.
    pub fn save(&self, dir: &Path) -> Result<()> {
        std::fs::create_dir_all(dir).at(dir)?;
        self.export(&dir.join(WEIGHTS))?;
        bevpilot_core::io::write_json(&dir.join(MANIFEST), &self.manifest)?;
        Ok(())
    }

    /// Writes the weights with PyTorch names and layouts and the manifest as
    /// the `config` metadata entry.
    pub fn export(&self, path: &Path) -> Result<()> {
        let meta = HashMap::from([
            ("format".to_string(), FORMAT.to_string()),
            (
                "config".to_string(),
                serde_json::to_string(&self.manifest).expect("serialisable"),
            ),
        ]);
        let bytes = to_safetensors(&self.model, meta)?;
        bevpilot_core::io::write_atomic(path, &bytes)?;
        Ok(())
    }

    /// Existence probabilities [q] and normalised attributes [q * A] of each image.
    pub fn raw(&self, images: &[&RgbImage]) -> Result<Vec<(Vec<f32>, Vec<f32>)>> {
        for img in images {
            self.manifest.check_image(img)?;
        }
        if images.is_empty() {
            return Ok(Vec::new());
        }
        let cfg = &self.manifest.model;
        let outs = self.model.forward(images_tensor(images, &self.device), cfg);
        let last = outs.last().expect("at least one decoder layer");
        let probs: Vec<f32> = sigmoid(last.logits.clone()).into_data().try_to_vec().expect("f32");
        let attrs: Vec<f32> = last.attrs.clone().into_data().try_to_vec().expect("f32");
        let (q, a) = (cfg.query_count(), cfg.attr_dim());
        Ok((0..images.len())
            .map(|i| {
                (
                    probs[i * q..(i + 1) * q].to_vec(),
                    attrs[i * q * a..(i + 1) * q * a].to_vec(),
                )
            })
            .collect())
    }

    pub fn detect(&self, img: &RgbImage) -> Result<Vec<Detection>> {
        Ok(self.detect_batch(&[img])?.pop().unwrap_or_default())
    }

    pub fn detect_batch(&self, images: &[&RgbImage]) -> Result<Vec<Vec<Detection>>> {
        Ok(self
            .raw(images)?
            .into_iter()
            .map(|(probs, attrs)| self.manifest.detections(&probs, &attrs))
            .collect())
    }
}

/// Vehicle detection on a batch of frames: this crate's burn model, or any
/// implementation of the same detector that gives its detections (deploy's
/// engine runs the trained weights several times faster on a CPU; later
/// stages take the one they are handed).
pub trait Detect {
    /// Detections of each image, one list per image in order.
    fn detect_frames(&self, images: &[&RgbImage]) -> Result<Vec<Vec<Detection>>>;
}

impl Detect for Detector {
    fn detect_frames(&self, images: &[&RgbImage]) -> Result<Vec<Vec<Detection>>> {
        self.detect_batch(images)
    }
}

impl DetectorManifest {
    /// An error unless `img` is the size the model expects.
    pub fn check_image(&self, img: &RgbImage) -> Result<()> {
        let m = &self.model;
        if img.width() as usize != m.image_w || img.height() as usize != m.image_h {
            return Err(Error::Invalid(format!(
                "image is {}x{}, the detector expects {}x{}",
                img.width(),
                img.height(),
                m.image_w,
                m.image_h
            )));
        }
        Ok(())
    }

    /// The detections in one image's outputs (probabilities [q], normalised
    /// attributes [q * A]): the queries at or above the threshold, highest
    /// first, at most `top_k`.
    pub fn detections(&self, probs: &[f32], attrs: &[f32]) -> Vec<Detection> {
        let a = self.model.attr_dim();
        let mut dets: Vec<Detection> = probs
            .iter()
            .enumerate()
            .filter(|(_, &p)| p >= self.threshold)
            .map(|(k, &p)| {
                let (x, y, w, l, yaw) = decode_attrs(&attrs[k * a..(k + 1) * a], &self.model);
                Detection {
                    x,
                    y,
                    w,
                    l,
                    score: p as f64,
                    yaw,
                }
            })
            .collect();
        dets.sort_by(|p, q| q.score.total_cmp(&p.score));
        dets.truncate(self.top_k);
        dets
    }
}
