//! Figures: the train/validation loss curve (study Figure 4) and predicted vs
//! ground-truth boxes on held-out frames (Figure 3).

use std::path::Path;

use bevpilot_core::plot::Chart;
use dataset_gen::camera::View;
use dataset_gen::schema::ObjectLabel;
use dataset_gen::show::{draw_boxes, upscale};
use image::{Rgb, RgbImage};

use crate::detector::Detection;
use crate::error::{Error, Result};
use crate::train::EpochStats;

/// Writes the per-epoch train and validation loss curves to `path` (PNG).
pub fn loss_curve(history: &[EpochStats], path: &Path) -> Result<()> {
    let train: Vec<(f64, f64)> = history.iter().map(|h| ((h.epoch + 1) as f64, h.train.total)).collect();
    let val: Vec<(f64, f64)> = history
        .iter()
        .filter_map(|h| h.val.map(|v| ((h.epoch + 1) as f64, v.total)))
        .collect();
    let chart = Chart {
        title: "Detector loss",
        x_label: "epoch",
        y_label: "loss",
        markers: true,
    };
    Ok(chart.draw(&[("train", train), ("validation", val)], path)?)
}

/// Ground truth (green) and detections (red) side by side for several
/// frames, each upscaled 3x.
pub fn detections_figure(frames: &[(&RgbImage, &[ObjectLabel], &[Detection])], view: &View, path: &Path) -> Result<()> {
    let k = 3;
    let (w, h) = (view.width * k, view.height * k);
    let gap = 8;
    let mut canvas = RgbImage::from_pixel((w + gap) * frames.len().max(1) as u32, h, Rgb([255, 255, 255]));
    for (i, (img, gts, dets)) in frames.iter().enumerate() {
        let mut big = upscale(img, k);
        draw_boxes(&mut big, gts, view, k, Rgb([40, 230, 40]));
        let as_labels: Vec<ObjectLabel> = dets
            .iter()
            .map(|d| ObjectLabel::boxed(0, d.x, d.y, d.w, d.l, d.yaw.unwrap_or(0.0)))
            .collect();
        draw_boxes(&mut big, &as_labels, view, k, Rgb([240, 40, 40]));
        image::imageops::overlay(&mut canvas, &big, (i as u32 * (w + gap)) as i64, 0);
    }
    let mut bytes = Vec::new();
    canvas
        .write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)
        .map_err(|e| Error::Image {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
    bevpilot_core::io::write_atomic(path, &bytes)?;
    Ok(())
}
