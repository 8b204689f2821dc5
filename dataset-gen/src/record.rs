//! Recording one episode: the expert drives, and at each decision the sim state
//! is captured as a synchronized (image, labels) pair.

use std::io::Cursor;

use image::RgbImage;

use crate::camera::{self, Weather};
use crate::config::DatasetConfig;
use crate::labels::label_objects;
use crate::math::{round4, wrap_deg};
use crate::schema::{image_name, EgoState, EpisodeRecord, FrameRecord, RoadInfo};
use crate::seeds;
use crate::sim::{Episode, EpisodeSpec, ExpertControl};

/// Scenario, density and weather of episode `index` (cycled in that order), and
/// its seed.
pub fn episode_spec(cfg: &DatasetConfig, index: u64) -> (EpisodeSpec, Weather) {
    let (ns, nd, nw) = (
        cfg.scenarios.len() as u64,
        cfg.densities.len() as u64,
        cfg.weathers.len() as u64,
    );
    let spec = EpisodeSpec {
        index,
        seed: seeds::derive(cfg.seed, &[index]),
        kind: cfg.scenarios[(index % ns) as usize],
        density: cfg.densities[((index / ns) % nd) as usize],
    };
    (spec, cfg.weathers[((index / (ns * nd)) % nw) as usize])
}

/// A recorded frame: its record and PNG bytes.
pub struct Captured {
    pub record: FrameRecord,
    pub png: Vec<u8>,
}

/// Everything one episode contributes to a dataset.
pub struct EpisodeCapture {
    pub frames: Vec<Captured>,
    pub logs: Vec<Captured>,
    pub summary: EpisodeRecord,
}

/// Encodes an image as PNG (deterministic bytes).
pub fn encode_png(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
        .expect("PNG encoding to memory");
    out
}

/// The record of the episode's current state with the decided control.
pub fn frame_record(
    ep: &Episode,
    cfg: &DatasetConfig,
    weather: Weather,
    frame: u64,
    step: u32,
    control: ExpertControl,
) -> FrameRecord {
    let world = &ep.world;
    let ego = world.ego();
    let lane = ego.lane(&world.road);
    let (road_psi, kappa) = world.road.heading_curvature(ego.frenet.s);
    let mut control = control;
    control.target_speed = round4(control.target_speed);
    control.steer = round4(control.steer);
    control.throttle = round4(control.throttle);
    control.brake = round4(control.brake);
    FrameRecord {
        frame,
        episode: ep.spec.index,
        step,
        t: round4(world.t),
        scenario: ep.spec.kind,
        task: ep.task(),
        density: ep.spec.density,
        weather,
        image: image_name(frame),
        ego: EgoState {
            speed: round4(ego.state.v),
            accel: round4(ego.state.a),
            lateral_offset: round4(ego.frenet.d - world.road.lane_center(lane)),
            lane,
            heading: round4(wrap_deg((ego.state.psi - road_psi).to_degrees())),
            x: round4(ego.state.x),
            y: round4(ego.state.y),
            psi: round4(wrap_deg(ego.state.psi.to_degrees())),
            s: round4(ego.frenet.s),
            d: round4(ego.frenet.d),
        },
        road: RoadInfo {
            lanes: world.road.lanes,
            lane_width: world.road.lane_width,
            curvature: kappa,
        },
        objects: label_objects(world, &cfg.camera.view(), cfg.filter_mode),
        control,
    }
}

/// Runs episode `index` under the expert and captures its frames and log steps.
pub fn record_episode(cfg: &DatasetConfig, index: u64) -> EpisodeCapture {
    let (spec, weather) = episode_spec(cfg, index);
    let mut ep = Episode::new(&cfg.sim, spec);
    let decisions = cfg.sim.decisions();
    let fpe = cfg.frames_per_episode();
    let frame_quota = cfg.frames.saturating_sub(index as usize * fpe).min(fpe);
    let mut frames = Vec::new();
    let mut logs = Vec::new();
    for step in 0..decisions {
        let control = ep.expert_decision();
        let is_frame = step % cfg.frame_stride == 0 && frames.len() < frame_quota;
        if is_frame || cfg.logs {
            let img = camera::render(
                &ep.world,
                &cfg.camera,
                weather,
                seeds::derive(cfg.seed, &[index, step as u64]),
            );
            let png = encode_png(&img);
            // One record of this state; detector frame and log step differ only in
            // their index (and so their image name).
            let state = frame_record(&ep, cfg, weather, 0, step as u32, control);
            let numbered = |frame: u64| FrameRecord {
                frame,
                image: image_name(frame),
                ..state.clone()
            };
            if is_frame {
                let record = numbered(index * fpe as u64 + frames.len() as u64);
                frames.push(Captured {
                    record,
                    png: png.clone(),
                });
            }
            if cfg.logs {
                let record = numbered(index * decisions as u64 + step as u64);
                logs.push(Captured { record, png });
            }
        }
        if !ep.advance(control.command()) {
            break;
        }
    }
    let summary = EpisodeRecord {
        episode: index,
        seed: spec.seed,
        scenario: spec.kind,
        density: spec.density,
        weather,
        decisions: ep.outcome.decisions,
        collision: ep.outcome.collision,
        off_road: ep.outcome.off_road,
        frames: frames.len(),
        log_steps: logs.len(),
    };
    EpisodeCapture { frames, logs, summary }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::render_clear;
    use crate::sim::{Density, ScenarioKind};
    use bevpilot_core::Preset;

    /// Every labelled object's projected centre pixel shows that object's colour.
    #[test]
    fn labels_and_image_are_synchronous() {
        let cfg = DatasetConfig::preset(Preset::Quick);
        let view = cfg.camera.view();
        let mut checked = 0;
        for (seed, kind) in [
            (1, ScenarioKind::CarFollowing),
            (2, ScenarioKind::Overtaking),
            (3, ScenarioKind::Mixed),
        ] {
            let spec = EpisodeSpec {
                index: 0,
                seed,
                kind,
                density: Density::High,
            };
            let mut ep = Episode::new(&cfg.sim, spec);
            for step in 0..120 {
                let control = ep.expert_decision();
                if step % 7 == 0 {
                    let img = render_clear(&ep.world, &cfg.camera);
                    let rec = frame_record(&ep, &cfg, Weather::Clear, 0, step, control);
                    for o in &rec.objects {
                        let (u, v) = view.to_pixel(o.x, o.y);
                        let px = img.get_pixel(u as u32, v as u32).0;
                        assert_eq!(px, o.color, "step {step} object {} at ({}, {})", o.id, o.x, o.y);
                        assert_ne!(px, crate::camera::ASPHALT);
                        checked += 1;
                    }
                }
                if !ep.advance(control.command()) {
                    break;
                }
            }
        }
        assert!(checked > 50, "only {checked} objects checked");
    }
}
