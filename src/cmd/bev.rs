//! `bevpilot train-bev ...` and `bevpilot bench bev`.

use std::path::Path;

use anyhow::{bail, Context, Result};
use bevpilot_core::train::CHECKPOINT;
use bevpilot_core::Preset;
use train_bev::stage::{BevOptions, BevStage};

use crate::cli::{TrainBevAction, TrainBevCmd};

pub fn command(cmd: TrainBevCmd) -> Result<()> {
    match cmd.action {
        None => {
            let a = &cmd.train;
            let run = super::run_dir(&a.run);
            if a.resume && !run.bev().join(CHECKPOINT).join("state.json").exists() {
                bail!("--resume: no checkpoint in {}", run.bev().display());
            }
            let opts = BevOptions {
                seed: a.seed,
                config: super::overrides(a.config.as_deref())?,
                config_from: a.config.as_ref().map(|p| p.display().to_string()),
                device: a.device.into(),
                threads: a.threads,
            };
            super::stage(&BevStage::new(run, a.run.preset.into(), opts), a.fresh)
        }
        Some(TrainBevAction::Eval {
            data,
            model,
            out,
            device,
        }) => {
            let out = out.unwrap_or_else(|| model.clone());
            let m = train_bev::stage::eval_command(&data, &model, &out, device.into())
                .with_context(|| format!("evaluating {} on {}", model.display(), data.display()))?;
            print!("{}", train_bev::metrics::table(&m.eval));
            println!("metrics: {}", out.join(train_bev::stage::METRICS).display());
            Ok(())
        }
        Some(TrainBevAction::Export { model, out }) => {
            let n = train_bev::stage::export_command(&model, &out)
                .with_context(|| format!("exporting {}", model.display()))?;
            println!("wrote {} ({n} tensors)", out.display());
            Ok(())
        }
    }
}

pub fn bench(preset: Preset, model: Option<&Path>, iters: usize, steps: usize, ndarray: bool) -> Result<()> {
    let det = match model {
        Some(dir) => {
            Some(train_bev::Detector::load(dir).with_context(|| format!("loading the detector in {}", dir.display()))?)
        }
        None => None,
    };
    let det = train_bev::bench::detector_or_fresh(preset, det);
    println!("{:<72} {:>14}", "benchmark (bench bev)", "value");
    for row in deploy::bench::detector(&det, iters).context("timing the detector engine")? {
        println!("{:<72} {:>10.2} {}", row.what, row.value, row.unit);
    }
    for row in train_bev::bench::run(preset, &det, iters, steps, ndarray) {
        println!("{:<72} {:>10.2} {}", row.what, row.value, row.unit);
    }
    Ok(())
}
