//! Figures: the train/validation loss curve (study Figure 4) and predicted vs
//! ground-truth boxes on held-out frames (Figure 3). Text needs a TrueType
//! font; the first one found in the usual system places is used, and without
//! one the curve is drawn unlabelled.

use std::path::Path;
use std::sync::OnceLock;

use dataset_gen::camera::View;
use dataset_gen::schema::ObjectLabel;
use dataset_gen::show::{draw_boxes, upscale};
use image::{Rgb, RgbImage};
use plotters::prelude::*;

use crate::detector::Detection;
use crate::error::{Error, IoContext, Result};
use crate::train::EpochStats;

const FONT_PATHS: &[&str] = &[
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/usr/share/fonts/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/truetype/liberation/LiberationSans-Regular.ttf",
    "/System/Library/Fonts/Supplemental/Arial.ttf",
    "C:\\Windows\\Fonts\\arial.ttf",
];

/// Registers a system font once; false when none is found.
fn font_ready() -> bool {
    static READY: OnceLock<bool> = OnceLock::new();
    *READY.get_or_init(|| {
        let candidates = std::env::var("BEVPILOT_FONT")
            .into_iter()
            .chain(FONT_PATHS.iter().map(|s| s.to_string()));
        for p in candidates {
            if let Ok(bytes) = std::fs::read(&p) {
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font("sans-serif", FontStyle::Normal, bytes).is_ok() {
                    return true;
                }
            }
        }
        false
    })
}

fn plot_err(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::Invalid(format!("{}: cannot draw the plot: {e}", path.display()))
}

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
    chart.draw(&[("train", train), ("validation", val)], path)
}

/// A line chart of a few named series (PNG), drawn to a temporary file
/// and renamed into place.
pub struct Chart<'a> {
    pub title: &'a str,
    pub x_label: &'a str,
    pub y_label: &'a str,
    /// A dot on every point (for short series such as per-epoch values).
    pub markers: bool,
}

const COLORS: [RGBColor; 4] = [BLUE, RED, RGBColor(0, 150, 0), RGBColor(200, 120, 0)];

impl Chart<'_> {
    pub fn draw(&self, series: &[(&str, Vec<(f64, f64)>)], path: &Path) -> Result<()> {
        let tmp = path.with_extension("tmp.png");
        {
            let root = BitMapBackend::new(&tmp, (720, 420)).into_drawing_area();
            root.fill(&WHITE).map_err(|e| plot_err(path, e))?;
            let pts = || series.iter().flat_map(|(_, p)| p.iter());
            let ymax = pts().map(|p| p.1).fold(1e-6, f64::max) * 1.05;
            let xmin = pts().map(|p| p.0).fold(f64::INFINITY, f64::min);
            let xmax = pts().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max);
            let (xmin, xmax) = if xmin.is_finite() {
                (xmin, xmax.max(xmin + 1.0))
            } else {
                (0.0, 1.0)
            };
            let pad = if self.markers { 0.5 } else { 0.0 };
            let text = font_ready();
            let mut chart = ChartBuilder::on(&root);
            chart.margin(16);
            if text {
                chart
                    .caption(self.title, ("sans-serif", 22))
                    .x_label_area_size(36)
                    .y_label_area_size(56);
            }
            let mut chart = chart
                .build_cartesian_2d(xmin - pad..xmax + pad, 0.0..ymax)
                .map_err(|e| plot_err(path, e))?;
            if text {
                chart
                    .configure_mesh()
                    .x_desc(self.x_label)
                    .y_desc(self.y_label)
                    .draw()
                    .map_err(|e| plot_err(path, e))?;
            }
            for ((name, pts), color) in series.iter().zip(COLORS.iter().cycle()) {
                if pts.is_empty() {
                    continue;
                }
                let color = *color;
                let s = chart
                    .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                    .map_err(|e| plot_err(path, e))?;
                if text {
                    s.label(*name)
                        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(2)));
                }
                // Short series (e.g. one value per epoch) get a dot per point.
                if self.markers || pts.len() < 30 {
                    chart
                        .draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled())))
                        .map_err(|e| plot_err(path, e))?;
                }
            }
            if text {
                chart
                    .configure_series_labels()
                    .border_style(BLACK)
                    .background_style(WHITE.mix(0.8))
                    .draw()
                    .map_err(|e| plot_err(path, e))?;
            }
            root.present().map_err(|e| plot_err(path, e))?;
        }
        std::fs::rename(&tmp, path).at(path)
    }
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
            .map(|d| ObjectLabel {
                id: 0,
                x: d.x,
                y: d.y,
                w: d.w,
                l: d.l,
                yaw: d.yaw.unwrap_or(0.0),
                speed: 0.0,
                vx: 0.0,
                vy: 0.0,
                visibility: 1.0,
                color: [0, 0, 0],
            })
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
    dataset_gen::io::write_atomic(path, &bytes)?;
    Ok(())
}
