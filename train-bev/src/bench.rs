//! `bevpilot bench bev`: single-frame detector latency (p50/p99) and training
//! throughput per CPU backend, on a preset's model at its frame size.

use std::time::Instant;

use bevpilot_core::stats::quantile;
use bevpilot_core::train::DeviceKind;
use bevpilot_core::Preset;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Distribution, Tensor};
use dataset_gen::camera::CameraConfig;
use dataset_gen::DatasetConfig;
use image::RgbImage;

use crate::config::TrainConfig;
use crate::detector::Detector;
use crate::loss::detection_loss;

#[derive(Debug, Clone, PartialEq)]
pub struct Row {
    pub what: String,
    pub value: f64,
    pub unit: &'static str,
}

fn camera(preset: Preset) -> CameraConfig {
    DatasetConfig::preset(preset).camera
}

/// p50 and p99 [ms] of `detect` (one frame), `iters` times after a warm-up.
pub fn latency(detect: impl Fn(), iters: usize) -> (f64, f64) {
    for _ in 0..3 {
        detect();
    }
    let ms: Vec<f64> = (0..iters.max(1))
        .map(|_| {
            let t = Instant::now();
            detect();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    (quantile(&ms, 0.5), quantile(&ms, 0.99))
}

/// The frame the latency rows time: one of the model's size.
pub fn frame(det: &Detector) -> RgbImage {
    let m = &det.manifest.model;
    RgbImage::from_pixel(m.image_w as u32, m.image_h as u32, image::Rgb([72, 74, 78]))
}

/// `detector`, or a fresh model of the preset at its frame size.
pub fn detector_or_fresh(preset: Preset, detector: Option<Detector>) -> Detector {
    detector.unwrap_or_else(|| {
        let cfg = TrainConfig::preset(preset, &camera(preset).view(), 0);
        let device = Device::flex();
        Detector::new(
            cfg.model.init(&device),
            cfg.model.clone(),
            cfg.threshold,
            cfg.top_k,
            device,
        )
    })
}

/// Training samples/s of the preset's model on `threads` workers (0 = every
/// core): `steps` steps after one warm-up.
pub fn train_throughput(cfg: &TrainConfig, kind: DeviceKind, steps: usize, threads: usize) -> f64 {
    match rayon::ThreadPoolBuilder::new().num_threads(threads).build() {
        Ok(pool) => pool.install(|| throughput_here(cfg, kind, steps)),
        Err(_) => throughput_here(cfg, kind, steps),
    }
}

fn throughput_here(cfg: &TrainConfig, kind: DeviceKind, steps: usize) -> f64 {
    let device: Device = kind.device().autodiff();
    let mut model = cfg.model.init_seeded(&device, cfg.seed);
    let mut optim = AdamWConfig::new().init();
    let b = cfg.batch_size;
    let targets: Vec<Vec<f32>> = (0..b)
        .map(|i| vec![0.3 + 0.01 * i as f32, 0.4, 0.06, 0.06, 0.6, 0.7, 0.06, 0.06])
        .collect();
    let mut run = |n: usize| {
        let t = Instant::now();
        for _ in 0..n {
            let x = Tensor::<4>::random(
                [b, 3, cfg.model.image_h, cfg.model.image_w],
                Distribution::Normal(0.0, 1.0),
                &device,
            );
            let outs = model.forward(x, &cfg.model);
            let (loss, _) = detection_loss(&outs, &targets, &cfg.loss);
            let grads = GradientsParams::from_grads(loss.backward(), &model);
            model = optim.step(1e-4, model.clone(), grads);
            let _ = loss.into_scalar::<f32>();
        }
        t.elapsed().as_secs_f64()
    };
    run(1);
    (steps * b) as f64 / run(steps)
}

/// The benchmark table: latency with `det` on every core and training
/// throughput on each backend.
pub fn run(preset: Preset, det: &Detector, iters: usize, steps: usize, ndarray: bool) -> Vec<Row> {
    let cfg = TrainConfig::preset(preset, &camera(preset).view(), 0);
    let img = frame(det);
    let (p50, p99) = latency(|| drop(det.detect(&img)), iters);
    let m = &det.manifest.model;
    let size = format!("{}x{}", m.image_w, m.image_h);
    let mut rows = vec![
        Row {
            what: format!("detector latency p50, 1 frame {size} (flex)"),
            value: p50,
            unit: "ms",
        },
        Row {
            what: format!("detector latency p99, 1 frame {size} (flex)"),
            value: p99,
            unit: "ms",
        },
    ];
    let flex = train_throughput(&cfg, DeviceKind::Flex, steps, 1);
    rows.push(Row {
        what: format!("training, batch {} (flex, 1 thread)", cfg.batch_size),
        value: flex,
        unit: "samples/s",
    });
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    if cores > 1 {
        rows.push(Row {
            what: format!("training, batch {} (flex, {cores} threads)", cfg.batch_size),
            value: train_throughput(&cfg, DeviceKind::Flex, steps, 0),
            unit: "samples/s",
        });
    }
    if ndarray {
        let nd = train_throughput(&cfg, DeviceKind::Ndarray, steps.div_ceil(4), 1);
        rows.push(Row {
            what: format!("training, batch {} (ndarray, 1 thread)", cfg.batch_size),
            value: nd,
            unit: "samples/s",
        });
        rows.push(Row {
            what: "training speed, flex / ndarray (1 thread each)".into(),
            value: flex / nd,
            unit: "x",
        });
    }
    rows
}
