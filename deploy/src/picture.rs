//! `deploy run`: one closed-loop episode as a GIF. Each frame is the camera
//! image the agent saw, upscaled, with the true vehicles (green) and the
//! detections (red), beside a panel with the task, the ego's state, the
//! decision (maneuver, command, reason) and its latency, in the project's
//! own bitmap font. [`drive_recorded`] collects them while an episode is
//! driven (`deploy run`, and the evaluation's failure GIFs).

use std::path::Path;

use bevpilot_core::config::variant_name;
use dataset_gen::camera::View;
use dataset_gen::schema::{FrameRecord, ObjectLabel};
use dataset_gen::show::{draw_boxes, upscale, write_gif};
use image::{Rgb, RgbImage};

use dataset_gen::camera::{CameraConfig, Weather};
use dataset_gen::sim::Episode;

use crate::agent::{Agent, Decision};
use crate::closed_loop::{self, EpisodeLog, LoopConfig};
use crate::error::Result;
use crate::font::{advance, draw_text, line_height, wrap};

const PANEL_CHARS: usize = 30;
const TEXT_SCALE: u32 = 2;

/// Boxes of the detections, as labels to draw.
fn boxes(d: &Decision) -> Vec<ObjectLabel> {
    d.detections
        .iter()
        .map(|b| ObjectLabel::boxed(0, b.x, b.y, b.w, b.l, b.yaw.unwrap_or(0.0)))
        .collect()
}

/// One frame: the annotated camera image and the text panel.
pub fn frame(img: &RgbImage, rec: &FrameRecord, d: &Decision, view: &View, scale: u32) -> RgbImage {
    let mut cam = upscale(img, scale);
    draw_boxes(&mut cam, &rec.objects, view, scale, Rgb([40, 230, 40]));
    draw_boxes(&mut cam, &boxes(d), view, scale, Rgb([240, 40, 40]));
    let panel_w = advance(TEXT_SCALE) * PANEL_CHARS as u32 + 8;
    let mut out = RgbImage::from_pixel(cam.width() + panel_w, cam.height(), Rgb([24, 24, 28]));
    image::imageops::overlay(&mut out, &cam, 0, 0);
    let e = &rec.ego;
    let mut lines = vec![
        format!("t {:.1} s", rec.t),
        format!("task: {}", rec.task.text()),
        format!("speed {:.1} set {:.1} m/s", e.speed, e.set_speed),
        format!("lane {} offset {:+.2} m", e.lane, e.lateral_offset),
        String::new(),
        format!("{}", variant_name(&d.maneuver)),
        format!("target {:.1} m/s", d.command.target_speed),
        format!("steer {:+.4}", d.command.steer),
    ];
    lines.extend(wrap(d.reason.text(), PANEL_CHARS));
    lines.push(String::new());
    lines.push(format!("detect {:.1} ms", d.times.detect_ms));
    lines.push(format!("LM {:.1} ms", d.times.lm_ms));
    if d.intervened {
        lines.push("SAFETY BRAKE".into());
    }
    for (i, l) in lines.iter().enumerate() {
        draw_text(
            &mut out,
            cam.width() + 6,
            6 + i as u32 * line_height(TEXT_SCALE),
            l,
            TEXT_SCALE,
            Rgb([230, 230, 230]),
        );
    }
    out
}

/// Drives `ep` like [`closed_loop::drive`] and keeps every `stride`-th
/// decision's annotated frame (none for methods without a camera).
pub fn drive_recorded(
    ep: &mut Episode,
    agent: &mut Agent,
    cam: &CameraConfig,
    weather: Weather,
    render_seed: u64,
    cfg: &LoopConfig,
    stride: usize,
) -> Result<(EpisodeLog, Vec<RgbImage>)> {
    let view = cam.view();
    let mut frames = Vec::new();
    let mut k = 0usize;
    let mut on = |img: &RgbImage, rec: &FrameRecord, d: &Decision| {
        if k.is_multiple_of(stride.max(1)) {
            frames.push(frame(img, rec, d, &view, 2));
        }
        k += 1;
    };
    let log = closed_loop::drive(ep, agent, cam, weather, render_seed, cfg, Some(&mut on))?;
    Ok((log, frames))
}

/// Writes the frames as a GIF at `hz`.
pub fn write(frames: Vec<RgbImage>, hz: u32, out: &Path) -> Result<()> {
    Ok(write_gif(frames, hz, out)?)
}
