//! Detection metrics on held-out frames (study section 4.2).
//! - A detection and a ground-truth box match when their axis-aligned box IoU
//!   in the ego frame is at least 0.5; pairs are chosen by Hungarian matching
//!   on IoU, so each box counts once.
//! - recall = matched / ground-truth boxes, precision = matched / detections;
//! - position error: mean centre distance of matched pairs [m];
//! - size error: mean of |w - w_gt| and |l - l_gt| over matched pairs [m].

use std::collections::BTreeMap;

use dataset_gen::schema::ObjectLabel;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::data::Frames;
use crate::detector::{Detection, Detector};
use crate::error::Result;
use crate::matcher::assign;

pub const IOU_THRESHOLD: f64 = 0.5;

/// Axis-aligned IoU of two (x, y, w, l) boxes.
pub fn iou(a: (f64, f64, f64, f64), b: (f64, f64, f64, f64)) -> f64 {
    let ix = ((a.0 + a.2 / 2.0).min(b.0 + b.2 / 2.0) - (a.0 - a.2 / 2.0).max(b.0 - b.2 / 2.0)).max(0.0);
    let iy = ((a.1 + a.3 / 2.0).min(b.1 + b.3 / 2.0) - (a.1 - a.3 / 2.0).max(b.1 - b.3 / 2.0)).max(0.0);
    let inter = ix * iy;
    let union = a.2 * a.3 + b.2 * b.3 - inter;
    if union <= 0.0 {
        0.0
    } else {
        inter / union
    }
}

/// Running sums for one group of frames.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Tally {
    pub frames: usize,
    pub objects: usize,
    pub detections: usize,
    pub matched: usize,
    pub position_err_sum: f64,
    pub size_err_sum: f64,
}

impl Tally {
    /// Adds one frame: detections against its ground truth.
    pub fn add(&mut self, dets: &[Detection], gts: &[ObjectLabel]) {
        self.add_ignoring(dets, gts, |_| false);
    }

    /// Like [`Tally::add`], but ground-truth boxes for which `ignore` holds
    /// count neither as objects nor, when detected, as detections (KITTI's
    /// "don't care" boxes).
    pub fn add_ignoring(&mut self, dets: &[Detection], gts: &[ObjectLabel], ignore: impl Fn(&ObjectLabel) -> bool) {
        self.frames += 1;
        self.objects += gts.iter().filter(|g| !ignore(g)).count();
        self.detections += dets.len();
        let mut cost = Vec::with_capacity(gts.len() * dets.len());
        for g in gts {
            for d in dets {
                cost.push(-iou((g.x, g.y, g.w, g.l), (d.x, d.y, d.w, d.l)) as f32);
            }
        }
        for (gi, di) in assign(&cost, gts.len(), dets.len()) {
            let (g, d) = (&gts[gi], &dets[di]);
            if iou((g.x, g.y, g.w, g.l), (d.x, d.y, d.w, d.l)) >= IOU_THRESHOLD {
                if ignore(g) {
                    self.detections -= 1;
                    continue;
                }
                self.matched += 1;
                self.position_err_sum += (g.x - d.x).hypot(g.y - d.y);
                self.size_err_sum += 0.5 * ((g.w - d.w).abs() + (g.l - d.l).abs());
            }
        }
    }

    pub fn metrics(&self) -> Metrics {
        let ratio = |a: usize, b: usize| if b == 0 { 0.0 } else { a as f64 / b as f64 };
        let m = self.matched.max(1) as f64;
        Metrics {
            frames: self.frames,
            objects: self.objects,
            detections: self.detections,
            matched: self.matched,
            recall: ratio(self.matched, self.objects),
            precision: ratio(self.matched, self.detections),
            position_error_m: self.position_err_sum / m,
            size_error_m: self.size_err_sum / m,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    pub frames: usize,
    pub objects: usize,
    pub detections: usize,
    pub matched: usize,
    pub recall: f64,
    pub precision: f64,
    pub position_error_m: f64,
    pub size_error_m: f64,
}

/// `metrics.json` of `train-bev eval`: the top-level numbers are on the
/// clear-weather frames (the study's condition); every frame, each density
/// and each weather follow.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub scope: String,
    pub recall: f64,
    pub precision: f64,
    pub position_error_m: f64,
    pub size_error_m: f64,
    pub iou_threshold: f64,
    pub score_threshold: f32,
    pub clear: Metrics,
    /// Clear weather, counting only vehicles wholly inside the view (partly
    /// visible ones at the edges are "don't care").
    pub clear_fully_visible: Metrics,
    pub all: Metrics,
    pub by_density: BTreeMap<String, Metrics>,
    pub by_weather: BTreeMap<String, Metrics>,
    /// Detector latency over this evaluation, batched [ms per frame].
    pub ms_per_frame: f64,
}

use bevpilot_core::config::variant_name as key;

/// Runs the detector over every frame and tallies the metrics.
pub fn evaluate(det: &Detector, frames: &Frames, batch: usize) -> Result<EvalReport> {
    let mut all = Tally::default();
    let mut clear_full = Tally::default();
    let mut by_density: BTreeMap<String, Tally> = BTreeMap::new();
    let mut by_weather: BTreeMap<String, Tally> = BTreeMap::new();
    let t0 = std::time::Instant::now();
    for chunk in frames.samples.chunks(batch.max(1)) {
        let imgs: Vec<&RgbImage> = chunk.iter().map(|s| &s.image).collect();
        let dets = det.detect_batch(&imgs)?;
        for (s, d) in chunk.iter().zip(&dets) {
            all.add(d, &s.objects);
            if s.weather == dataset_gen::camera::Weather::Clear {
                clear_full.add_ignoring(d, &s.objects, |g| g.visibility < 1.0);
            }
            by_density.entry(key(&s.density)).or_default().add(d, &s.objects);
            by_weather.entry(key(&s.weather)).or_default().add(d, &s.objects);
        }
    }
    let ms_per_frame = t0.elapsed().as_secs_f64() * 1e3 / frames.samples.len().max(1) as f64;
    let clear = by_weather.get("clear").copied().unwrap_or_default().metrics();
    Ok(EvalReport {
        scope: "held-out clear-weather frames".into(),
        recall: clear.recall,
        precision: clear.precision,
        position_error_m: clear.position_error_m,
        size_error_m: clear.size_error_m,
        iou_threshold: IOU_THRESHOLD,
        score_threshold: det.manifest.threshold,
        clear,
        clear_fully_visible: clear_full.metrics(),
        all: all.metrics(),
        by_density: by_density.into_iter().map(|(k, t)| (k, t.metrics())).collect(),
        by_weather: by_weather.into_iter().map(|(k, t)| (k, t.metrics())).collect(),
        ms_per_frame,
    })
}

/// The report as a text table.
pub fn table(r: &EvalReport) -> String {
    let mut s = format!(
        "{:<16} {:>7} {:>8} {:>9} {:>8} {:>10} {:>12} {:>10}\n",
        "group", "frames", "objects", "detected", "recall", "precision", "pos err [m]", "size [m]"
    );
    let mut row = |name: &str, m: &Metrics| {
        s.push_str(&format!(
            "{:<16} {:>7} {:>8} {:>9} {:>7.1}% {:>9.1}% {:>12.3} {:>10.3}\n",
            name,
            m.frames,
            m.objects,
            m.detections,
            100.0 * m.recall,
            100.0 * m.precision,
            m.position_error_m,
            m.size_error_m
        ));
    };
    row("all", &r.all);
    row("clear, in view", &r.clear_fully_visible);
    for (k, m) in &r.by_density {
        row(&format!("density {k}"), m);
    }
    for (k, m) in &r.by_weather {
        row(&format!("weather {k}"), m);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    fn label(x: f64, y: f64, w: f64, l: f64) -> ObjectLabel {
        ObjectLabel::boxed(1, x, y, w, l, 0.0)
    }

    fn det(x: f64, y: f64, w: f64, l: f64) -> Detection {
        Detection {
            x,
            y,
            w,
            l,
            score: 0.9,
            yaw: None,
        }
    }

    #[test]
    fn iou_of_known_boxes() {
        assert!((iou((0.0, 0.0, 2.0, 4.0), (0.0, 0.0, 2.0, 4.0)) - 1.0).abs() < 1e-12);
        // Shifted by half the length: overlap 2 x 2 = 4 of union 8 + 8 - 4.
        assert!((iou((0.0, 0.0, 2.0, 4.0), (0.0, 2.0, 2.0, 4.0)) - 4.0 / 12.0).abs() < 1e-12);
        assert_eq!(iou((0.0, 0.0, 2.0, 4.0), (5.0, 0.0, 2.0, 4.0)), 0.0);
    }

    #[test]
    fn tally_counts_matches_errors_and_misses() {
        let mut t = Tally::default();
        let gts = [label(0.0, 10.0, 2.0, 4.6), label(3.5, -5.0, 1.8, 4.4)];
        // One good detection (0.3 m off, sizes 0.1 / 0.2 off), one far false positive.
        let dets = [det(0.0, 10.3, 1.9, 4.8), det(-3.5, 30.0, 2.0, 4.6)];
        t.add(&dets, &gts);
        let m = t.metrics();
        assert_eq!((m.objects, m.detections, m.matched), (2, 2, 1));
        assert!((m.recall - 0.5).abs() < 1e-12 && (m.precision - 0.5).abs() < 1e-12);
        assert!((m.position_error_m - 0.3).abs() < 1e-9);
        assert!((m.size_error_m - 0.15).abs() < 1e-9);
    }
}
