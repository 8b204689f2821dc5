//! Detector samples: decoded frames with their labels, the normalised target
//! vectors and the image batches the model reads.
//!
//! Attributes are normalised to the view: with the image's pixel axes (u right,
//! v down), the view's half extents (hx, hy) and the model's scales (sx, sy)
//! (`ModelConfig::norm_scale`: (2hx, 2hy) per axis, (2hx, 2hx) isotropic),
//!   x_n = (x + hx) / sx,  y_n = (hy - y) / sy,  w_n = w / sx,  l_n = l / sy,
//! plus (sin, cos) of the relative heading when the model predicts it.

use std::path::Path;

use burn::tensor::{Device, Tensor, TensorData};
use dataset_gen::camera::{View, Weather};
use dataset_gen::labels::FilterMode;
use dataset_gen::schema::ObjectLabel;
use dataset_gen::sim::scenario::Density;
use dataset_gen::Dataset;
use image::RgbImage;
use rayon::prelude::*;

use crate::error::{Error, Result};
use crate::model::ModelConfig;

/// Pixel normalisation: (p / 255 - MEAN) / STD.
pub const MEAN: f32 = 0.5;
pub const STD: f32 = 0.25;

/// One labelled detector frame.
#[derive(Debug, Clone)]
pub struct Sample {
    pub frame: u64,
    pub episode: u64,
    pub density: Density,
    pub weather: Weather,
    pub image: RgbImage,
    pub objects: Vec<ObjectLabel>,
}

/// A dataset's frames in memory, with the view they were rendered with.
#[derive(Debug, Clone)]
pub struct Frames {
    pub samples: Vec<Sample>,
    pub view: View,
    pub filter_mode: FilterMode,
}

/// The view the dataset's frames were rendered with (its manifest's camera).
pub fn view_of(ds: &Dataset) -> View {
    ds.manifest.config.camera.view()
}

/// Reads a PNG frame; the error names the file.
pub fn read_png(path: &Path) -> Result<RgbImage> {
    let img = image::open(path).map_err(|e| Error::Image {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    Ok(img.to_rgb8())
}

/// The detector frames of the dataset at `dir` that may be trained on: those
/// of the episodes it does not hold out (its `val` split, which the language
/// model is validated on too).
pub fn training_frames(dir: &Path) -> Result<Frames> {
    let held = Dataset::open(dir)?.val_episodes()?;
    let mut frames = load_frames(dir)?;
    frames.samples.retain(|s| !held.contains(&s.episode));
    Ok(frames)
}

/// Loads every detector frame of the dataset at `dir` (decoded in parallel).
pub fn load_frames(dir: &Path) -> Result<Frames> {
    let ds = Dataset::open(dir)?;
    let view = view_of(&ds);
    let records = ds.frames()?;
    let samples = records
        .par_iter()
        .map(|r| {
            let path = ds.frame_image(r);
            let image = read_png(&path)?;
            if image.width() != view.width || image.height() != view.height {
                return Err(Error::Image {
                    path,
                    message: format!(
                        "is {}x{}, the manifest's camera says {}x{}",
                        image.width(),
                        image.height(),
                        view.width,
                        view.height
                    ),
                });
            }
            Ok(Sample {
                frame: r.frame,
                episode: r.episode,
                density: r.density,
                weather: r.weather,
                image,
                objects: r.objects.clone(),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    Ok(Frames {
        samples,
        view,
        filter_mode: ds.manifest.config.filter_mode,
    })
}

/// Normalised attribute vectors of a frame's objects, flattened (A per object).
pub fn targets(objects: &[ObjectLabel], cfg: &ModelConfig) -> Vec<f32> {
    let (hx, top) = (cfg.half_x_m, cfg.top_y_m());
    let (sx, sy) = cfg.norm_scale();
    let mut v = Vec::with_capacity(objects.len() * 6);
    for o in objects {
        v.extend([(o.x + hx) / sx, (top - o.y) / sy, o.w / sx, o.l / sy].map(|f| f as f32));
        if cfg.heading {
            let (s, c) = o.yaw.to_radians().sin_cos();
            v.extend([s as f32, c as f32]);
        }
    }
    v
}

/// Metric box (x, y, w, l [m]) and heading [deg] of a normalised attribute vector.
pub fn decode_attrs(a: &[f32], cfg: &ModelConfig) -> (f64, f64, f64, f64, Option<f64>) {
    let (hx, top) = (cfg.half_x_m, cfg.top_y_m());
    let (sx, sy) = cfg.norm_scale();
    let x = a[0] as f64 * sx - hx;
    let y = top - a[1] as f64 * sy;
    let w = (a[2] as f64 * sx).max(0.0);
    let l = (a[3] as f64 * sy).max(0.0);
    let yaw = (a.len() >= 6).then(|| (a[4] as f64).atan2(a[5] as f64).to_degrees());
    (x, y, w, l, yaw)
}

/// A batch of images as the model's input [b, 3, H, W].
pub fn images_tensor(images: &[&RgbImage], device: &Device) -> Tensor<4> {
    let (w, h) = images[0].dimensions();
    let (w, h) = (w as usize, h as usize);
    let mut v = vec![0.0f32; images.len() * 3 * h * w];
    v.par_chunks_mut(3 * h * w)
        .zip(images.par_iter())
        .for_each(|(dst, img)| {
            for (i, p) in img.pixels().enumerate() {
                for c in 0..3 {
                    dst[c * h * w + i] = (p.0[c] as f32 / 255.0 - MEAN) / STD;
                }
            }
        });
    Tensor::from_data(TensorData::new(v, [images.len(), 3, h, w]), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::{temp_dir, tiny};

    fn copy_dataset(name: &str) -> tempfile::TempDir {
        let tmp = temp_dir(name);
        let dst = tmp.path();
        std::fs::create_dir_all(dst.join("frames")).unwrap();
        for entry in ["manifest.json", "labels.jsonl", "episodes.jsonl"] {
            std::fs::copy(tiny().join(entry), dst.join(entry)).unwrap();
        }
        for f in std::fs::read_dir(tiny().join("frames")).unwrap() {
            let f = f.unwrap();
            std::fs::copy(f.path(), dst.join("frames").join(f.file_name())).unwrap();
        }
        tmp
    }

    #[test]
    fn corrupt_png_names_the_file() {
        let tmp = copy_dataset("corrupt-png");
        let dir = tmp.path();
        let bad = dir.join("frames/00000003.png");
        std::fs::write(&bad, b"\x89PNG but not really").unwrap();
        let err = load_frames(dir).unwrap_err().to_string();
        assert!(err.contains("00000003.png") && err.contains("cannot decode"), "{err}");
    }

    #[test]
    fn label_with_a_missing_field_names_file_and_line() {
        let tmp = copy_dataset("missing-field");
        let dir = tmp.path();
        let path = dir.join("labels.jsonl");
        let text = std::fs::read_to_string(&path).unwrap();
        let mut lines: Vec<String> = text.lines().map(String::from).collect();
        let mut v: serde_json::Value = serde_json::from_str(&lines[2]).unwrap();
        v.as_object_mut().unwrap().remove("weather");
        lines[2] = v.to_string();
        std::fs::write(&path, lines.join("\n") + "\n").unwrap();
        let err = load_frames(dir).unwrap_err().to_string();
        assert!(
            err.contains("labels.jsonl") && err.contains("line 3") && err.contains("weather"),
            "{err}"
        );
    }

    #[test]
    fn targets_and_decoding_are_inverse() {
        let view = dataset_gen::camera::CameraConfig::default().view();
        let mut cfg = crate::config::TrainConfig::preset(bevpilot_core::Preset::Quick, &view, 0).model;
        cfg.heading = true;
        let o = ObjectLabel::boxed(1, -3.5, 21.25, 1.9, 4.6, 12.0);
        let t = targets(std::slice::from_ref(&o), &cfg);
        let (x, y, w, l, yaw) = decode_attrs(&t, &cfg);
        assert!((x - o.x).abs() < 1e-5 && (y - o.y).abs() < 1e-4 && (w - o.w).abs() < 1e-5 && (l - o.l).abs() < 1e-4);
        assert!((yaw.unwrap() - 12.0).abs() < 1e-4);
    }
}
