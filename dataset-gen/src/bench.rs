//! `bench sim`: simulator, renderer and encoder throughput.

use std::time::Instant;

use crate::camera::{self, CameraConfig, Weather};
use crate::config::DatasetConfig;
use crate::record::encode_png;
use crate::sim::episode::expert_outcomes;
use crate::sim::{Density, EgoCommand, Episode, EpisodeSpec, ScenarioConfig, ScenarioKind};
use bevpilot_core::Preset;

/// One row of the benchmark table.
pub struct Row {
    pub what: String,
    pub rate: f64,
    pub unit: &'static str,
}

fn timed(min_secs: f64, mut f: impl FnMut() -> usize) -> f64 {
    let start = Instant::now();
    let mut n = 0;
    while start.elapsed().as_secs_f64() < min_secs {
        n += f();
    }
    n as f64 / start.elapsed().as_secs_f64()
}

/// An episode with exactly `vehicles` vehicles besides the ego.
fn episode_with(vehicles: usize) -> Episode {
    let cfg = ScenarioConfig::default();
    let mut ep = Episode::new(
        &cfg,
        EpisodeSpec {
            index: 0,
            seed: 1,
            kind: ScenarioKind::CarFollowing,
            density: Density::High,
        },
        crate::camera::CameraConfig::default().view(),
        crate::labels::FilterMode::Center,
    );
    ep.world.agents.truncate(vehicles + 1);
    ep
}

/// Runs the benchmarks for about `secs` seconds each.
pub fn run(secs: f64) -> Vec<Row> {
    let mut rows = Vec::new();
    let mut ep = episode_with(20);
    let n_vehicles = ep.world.agents.len() - 1;
    let cmd = EgoCommand {
        target_speed: 20.0,
        steer: 0.0,
    };
    let steps = timed(secs, || {
        for _ in 0..100 {
            ep.world.step(cmd);
        }
        100
    });
    rows.push(Row {
        what: format!("sim physics steps, {n_vehicles} vehicles, no rendering"),
        rate: steps,
        unit: "steps/s",
    });
    let quick = DatasetConfig::preset(Preset::Quick).camera;
    let small = CameraConfig {
        width_px: 128,
        height_px: 128,
        ..quick.clone()
    };
    let ep = episode_with(20);
    for (name, cam) in [("128x128", &small), ("quick", &quick)] {
        let label = format!(
            "rendered frames {}x{} ({name}, {}x supersampling)",
            cam.width_px, cam.height_px, cam.supersample
        );
        let fps = timed(secs, || {
            std::hint::black_box(camera::render_clear(&ep.world, cam));
            1
        });
        rows.push(Row {
            what: label,
            rate: fps,
            unit: "frames/s",
        });
    }
    let img = camera::render(&ep.world, &quick, Weather::Rain, 1);
    let fps = timed(secs, || {
        std::hint::black_box(camera::render(&ep.world, &quick, Weather::Rain, 1));
        1
    });
    rows.push(Row {
        what: "rendered frames, quick size, rain".into(),
        rate: fps,
        unit: "frames/s",
    });
    let png = timed(secs, || {
        std::hint::black_box(encode_png(&img));
        1
    });
    rows.push(Row {
        what: format!("PNG-encoded frames {}x{}", img.width(), img.height()),
        rate: png,
        unit: "frames/s",
    });
    rows
}

/// Expert collision and off-road rates per scenario over `n` episodes each
/// (the quick preset's scenarios, seeing the quick camera's view).
pub fn expert_quality(n: usize) -> Vec<(ScenarioKind, usize, usize)> {
    let quick = crate::DatasetConfig::preset(bevpilot_core::Preset::Quick);
    let view = quick.camera.view();
    ScenarioKind::ALL
        .iter()
        .map(|&k| {
            let out = expert_outcomes(&quick.sim, view, k, n, 1);
            let collisions = out.iter().filter(|(_, o)| o.collision.is_some()).count();
            let off = out.iter().filter(|(_, o)| o.off_road).count();
            (k, collisions, off)
        })
        .collect()
}
