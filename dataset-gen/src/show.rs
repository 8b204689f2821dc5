//! Pictures for people: a frame with its label boxes, and an expert episode as an
//! animated GIF.

use std::path::Path;

use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, Rgb, RgbImage};

use crate::camera::{self, View, Weather};
use crate::config::DatasetConfig;
use crate::dataset::{Dataset, LABELS, LOG_LABELS};
use crate::error::{Error, Result};
use crate::io::write_atomic;
use crate::labels::ego_box_corners;
use crate::record::encode_png;
use crate::schema::ObjectLabel;
use crate::seeds;
use crate::sim::{Density, Episode, EpisodeSpec, ScenarioKind};

/// Nearest-neighbour upscale by an integer factor.
pub fn upscale(img: &RgbImage, k: u32) -> RgbImage {
    RgbImage::from_fn(img.width() * k, img.height() * k, |x, y| *img.get_pixel(x / k, y / k))
}

fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), c: Rgb<u8>) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        let (x, y) = (a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1));
        if x >= 0.0 && y >= 0.0 && (x as u32) < img.width() && (y as u32) < img.height() {
            img.put_pixel(x as u32, y as u32, c);
        }
    }
}

/// Draws oriented label boxes (with a line from the centre to the front) onto an
/// image upscaled by `k`.
pub fn draw_boxes(img: &mut RgbImage, objects: &[ObjectLabel], view: &View, k: u32, color: Rgb<u8>) {
    let px = |(x, y): (f64, f64)| {
        let (u, v) = view.to_pixel(x, y);
        (u * k as f64, v * k as f64)
    };
    for o in objects {
        let c = ego_box_corners(o.x, o.y, o.yaw, o.w, o.l).map(px);
        for i in 0..4 {
            line(img, c[i], c[(i + 1) % 4], color);
        }
        let front = (0.5 * (c[0].0 + c[1].0), 0.5 * (c[0].1 + c[1].1));
        line(img, px((o.x, o.y)), front, color);
    }
}

/// `dataset-gen show`: frame `frame` of `dir` with its boxes, 4x upscaled.
pub fn show_frame(dir: &Path, frame: u64, logs: bool, out: &Path) -> Result<()> {
    let ds = Dataset::open(dir)?;
    let (records, labels) = if logs {
        (ds.logs()?, LOG_LABELS)
    } else {
        (ds.frames()?, LABELS)
    };
    let rec = records
        .iter()
        .find(|r| r.frame == frame)
        .ok_or_else(|| Error::Invalid(format!("{}: no frame {frame}", dir.join(labels).display())))?;
    let path = if logs { ds.log_image(rec) } else { ds.frame_image(rec) };
    let img = image::open(&path)
        .map_err(|source| Error::Image {
            path: path.clone(),
            source,
        })?
        .to_rgb8();
    let k = 4;
    let mut big = upscale(&img, k);
    draw_boxes(
        &mut big,
        &rec.objects,
        &ds.manifest.config.camera.view(),
        k,
        Rgb([0, 255, 80]),
    );
    Ok(write_atomic(out, &encode_png(&big))?)
}

/// `bevpilot sim`: one expert episode rendered as an animated GIF (one frame per
/// decision, label boxes drawn), upscaled by `scale`.
pub fn episode_gif(
    cfg: &DatasetConfig,
    kind: ScenarioKind,
    density: Density,
    weather: Weather,
    out: &Path,
    scale: u32,
) -> Result<usize> {
    let spec = EpisodeSpec {
        index: 0,
        seed: seeds::derive(cfg.seed, &[0]),
        kind,
        density,
    };
    let view = cfg.camera.view();
    let mut ep = Episode::new(&cfg.sim, spec, view, cfg.filter_mode);
    let mut frames = Vec::new();
    for step in 0..cfg.sim.decisions() {
        let (state, control) = ep.expert_decision();
        let img = camera::render(
            &ep.world,
            &cfg.camera,
            weather,
            seeds::derive(cfg.seed, &[0, step as u64]),
        );
        let mut big = upscale(&img, scale);
        draw_boxes(&mut big, &state.objects, &view, scale, Rgb([0, 255, 80]));
        frames.push(big);
        if !ep.advance(control.command()) {
            break;
        }
    }
    let n = frames.len();
    write_gif(frames, cfg.sim.decision_hz, out)?;
    Ok(n)
}

/// Writes `frames` as an endlessly looping GIF at `hz` frames per second.
pub fn write_gif(frames: Vec<RgbImage>, hz: u32, out: &Path) -> Result<()> {
    let delay = Delay::from_numer_denom_ms(1000, hz.max(1));
    let frames: Vec<Frame> = frames
        .into_iter()
        .map(|f| Frame::from_parts(image::DynamicImage::ImageRgb8(f).to_rgba8(), 0, 0, delay))
        .collect();
    let mut bytes = Vec::new();
    {
        let mut enc = GifEncoder::new_with_speed(&mut bytes, 10);
        enc.set_repeat(Repeat::Infinite).map_err(|source| Error::Image {
            path: out.into(),
            source,
        })?;
        enc.encode_frames(frames).map_err(|source| Error::Image {
            path: out.into(),
            source,
        })?;
    }
    write_atomic(out, &bytes)?;
    Ok(())
}
