//! Line charts (PNG) for loss curves and reports. Text needs a TrueType
//! font: `BEVPILOT_FONT`, else the first found in the usual system places;
//! without one the chart is drawn unlabelled.

use std::path::Path;
use std::sync::OnceLock;

use plotters::prelude::*;

use crate::error::{Error, IoContext, Result};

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
    crate::error::file_err(path, format!("cannot draw the plot: {e}"))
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
