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
use dataset_gen::schema::EgoState;
use dataset_gen::sim::{EgoCommand, Episode, Maneuver, Reason, Task};
use serde::Serialize;
use sft_lora::prompt::InputMode;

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
    // The task and the reason are sentences: wrapped to the panel.
    let mut lines = vec![format!("t {:.1} s", rec.t)];
    lines.extend(wrap(&format!("task: {}", rec.task.text()), PANEL_CHARS));
    lines.extend([
        format!("speed {:.1} set {:.1} m/s", e.speed, e.set_speed),
        format!("lane {} offset {:+.2} m", e.lane, e.lateral_offset),
        String::new(),
        variant_name(&d.maneuver),
        format!("target {:.1} m/s", d.command.target_speed),
        format!("steer {:+.4}", d.command.steer),
    ]);
    lines.extend(wrap(d.reason.text(), PANEL_CHARS));
    lines.push(String::new());
    lines.push(format!("detect {:.1} ms", d.times.detect_ms));
    lines.push(format!("LM {:.1} ms", d.times.lm_ms));
    if d.intervention.held_lane {
        lines.push("SAFETY LANE HOLD".into());
    }
    if d.intervention.braked {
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

/// A command as the trace writes it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TraceCommand {
    pub maneuver: Maneuver,
    pub target_speed: f64,
    pub steer: f64,
    pub reason: Reason,
}

impl TraceCommand {
    fn new(maneuver: Maneuver, command: EgoCommand, reason: Reason) -> Self {
        Self {
            maneuver,
            target_speed: command.target_speed,
            steer: command.steer,
            reason,
        }
    }
}

/// One decision of a driven episode beside the expert's label for the same
/// state (computed on the simulator's truth; the agent never reads it), so a
/// failure shows where the two part.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TraceRow {
    pub t: f64,
    pub task: Task,
    pub ego: EgoState,
    pub agent: TraceCommand,
    pub expert: TraceCommand,
    /// The scene the agent perceived, as its prompt (empty for the privileged expert).
    pub prompt: String,
    /// The LM's answer text.
    pub answer: String,
    pub latency_ms: f64,
}

impl TraceRow {
    fn new(rec: &FrameRecord, d: &Decision, input: InputMode) -> Self {
        let c = &rec.control;
        Self {
            t: rec.t,
            task: rec.task,
            ego: rec.ego.clone(),
            agent: TraceCommand::new(d.maneuver, d.command, d.reason),
            expert: TraceCommand::new(c.maneuver, c.command(), c.reason),
            prompt: d.scene.as_ref().map_or_else(String::new, |s| s.prompt(input)),
            answer: d.answer.clone(),
            latency_ms: d.times.total_ms,
        }
    }
}

/// What [`drive_recorded`] keeps.
pub struct Recorded {
    pub log: EpisodeLog,
    /// Every `stride`-th decision's annotated frame.
    pub frames: Vec<RgbImage>,
    /// Every decision.
    pub trace: Vec<TraceRow>,
}

/// Drives `ep` like [`closed_loop::drive`] and keeps every decision's trace
/// row and every `stride`-th decision's annotated frame (none for methods
/// without a camera).
pub fn drive_recorded(
    ep: &mut Episode,
    agent: &mut Agent,
    cam: &CameraConfig,
    weather: Weather,
    render_seed: u64,
    cfg: &LoopConfig,
    stride: usize,
) -> Result<Recorded> {
    let view = cam.view();
    let mut frames = Vec::new();
    let mut trace = Vec::new();
    let input = agent.input();
    let mut on = |img: Option<&RgbImage>, rec: &FrameRecord, d: &Decision| {
        if let Some(img) = img.filter(|_| trace.len().is_multiple_of(stride.max(1))) {
            frames.push(frame(img, rec, d, &view, 2));
        }
        trace.push(TraceRow::new(rec, d, input));
    };
    let log = closed_loop::drive(ep, agent, cam, weather, render_seed, cfg, Some(&mut on))?;
    Ok(Recorded { log, frames, trace })
}

/// Writes the trace as JSON lines, atomically.
pub fn write_trace(trace: &[TraceRow], out: &Path) -> Result<()> {
    Ok(bevpilot_core::io::write_atomic(out, &bevpilot_core::io::jsonl(trace))?)
}

/// Writes the frames as a GIF at `hz`.
pub fn write(frames: Vec<RgbImage>, hz: u32, out: &Path) -> Result<()> {
    Ok(write_gif(frames, hz, out)?)
}
