//! `bevpilot dataset-gen ...`, `bevpilot sim` and `bevpilot bench sim`.

use std::path::Path;

use anyhow::{bail, Context, Result};
use bevpilot_core::config::overrides_of;
use dataset_gen::camera::Weather;
use dataset_gen::sim::{Density, ScenarioKind};
use dataset_gen::stage::DatasetStage;
use dataset_gen::DatasetConfig;

use crate::cli::values::all_or;
use crate::cli::{DatasetAction, DatasetGenCmd, GenArgs, SimArgs};

pub fn command(cmd: DatasetGenCmd) -> Result<()> {
    match cmd.action {
        None => generate(&cmd.gen),
        Some(DatasetAction::Merge { shards, out }) => {
            let m = dataset_gen::merge(&shards, &out).with_context(|| format!("merging into {}", out.display()))?;
            println!(
                "merged {} shards: {} episodes, {} frames -> {}",
                shards.len(),
                m.counts.episodes,
                m.counts.frames,
                out.display()
            );
            Ok(())
        }
        Some(DatasetAction::Regenerate { dir, out }) => {
            let m =
                dataset_gen::regenerate(&dir, &out, true).with_context(|| format!("regenerating {}", dir.display()))?;
            println!(
                "regenerated {} files identical to {} -> {}",
                m.files.len(),
                dir.display(),
                out.display()
            );
            Ok(())
        }
        Some(DatasetAction::Verify { dir }) => verify(&dir),
        Some(DatasetAction::Show { dir, frame, logs, out }) => {
            dataset_gen::show::show_frame(&dir, frame, logs, &out)
                .with_context(|| format!("showing frame {frame} of {}", dir.display()))?;
            println!("wrote {}", out.display());
            Ok(())
        }
    }
}

/// The preset's dataset configuration with the config file and flags applied.
fn config(a: &GenArgs) -> Result<DatasetConfig> {
    let preset = a.run.preset.into();
    let mut cfg = DatasetConfig::preset(preset);
    if let Some(path) = &a.config {
        cfg = cfg.with_overrides(path)?;
    }
    if let Some(f) = a.frames {
        cfg.frames = f;
    }
    if !a.scenario.is_empty() {
        cfg.scenarios = all_or(&a.scenario, &ScenarioKind::ALL);
    }
    if !a.weather.is_empty() {
        cfg.weathers = all_or(&a.weather, &Weather::ALL);
    }
    if !a.density.is_empty() {
        cfg.densities = all_or(&a.density, &Density::ALL);
    }
    if let Some(s) = a.seed {
        cfg.seed = s;
    }
    if let Some(m) = a.filter_mode {
        cfg.filter_mode = m.into();
    }
    if a.no_logs {
        cfg.logs = false;
    }
    cfg.check("command line")?;
    Ok(cfg)
}

fn generate(a: &GenArgs) -> Result<()> {
    let preset = a.run.preset.into();
    let cfg = config(a)?;
    let out = a.out.clone().unwrap_or_else(|| super::run_dir(&a.run).data());
    let patch = overrides_of(&DatasetConfig::preset(preset), &cfg);
    let stage = DatasetStage::new(out.clone(), preset, patch, a.shard)?;
    println!(
        "dataset-gen: {} episodes -> {}",
        dataset_gen::dataset::shard_episodes(&cfg, a.shard).len(),
        out.display()
    );
    super::stage(&stage, false)?;
    verify(&out)
}

fn verify(dir: &Path) -> Result<()> {
    let report = dataset_gen::verify::verify(dir).with_context(|| format!("verifying {}", dir.display()))?;
    for p in report.problems.iter().take(50) {
        eprintln!("{}: {p}", dir.display());
    }
    if !report.ok() {
        bail!(
            "{}: {} problems found ({} files, {} records checked)",
            dir.display(),
            report.problems.len(),
            report.files_checked,
            report.records_checked
        );
    }
    println!(
        "verify: {} ok ({} files, {} records)",
        dir.display(),
        report.files_checked,
        report.records_checked
    );
    Ok(())
}

pub fn sim(a: SimArgs) -> Result<()> {
    let mut cfg = DatasetConfig::preset(a.preset.into());
    cfg.seed = a.seed;
    let n = dataset_gen::show::episode_gif(
        &cfg,
        a.scenario.into(),
        a.density.into(),
        a.weather.into(),
        &a.out,
        a.scale.clamp(1, 8),
    )
    .with_context(|| format!("rendering {}", a.out.display()))?;
    println!("wrote {} ({n} frames at {} Hz)", a.out.display(), cfg.sim.decision_hz);
    Ok(())
}

pub fn bench_sim(secs: f64, expert_episodes: usize) -> Result<()> {
    println!("{:<60} {:>14}", "benchmark (bench sim)", "rate");
    for row in dataset_gen::bench::run(secs) {
        println!("{:<60} {:>10.0} {}", row.what, row.rate, row.unit);
    }
    if expert_episodes > 0 {
        for (kind, collisions, off_road) in dataset_gen::bench::expert_quality(expert_episodes) {
            let name = bevpilot_core::config::variant_name(&kind);
            println!(
                "{:<60} {:>9.1} % ({collisions} collisions, {off_road} off-road / {expert_episodes})",
                format!("expert failure rate, {name}"),
                100.0 * (collisions + off_road) as f64 / expert_episodes as f64
            );
        }
    }
    Ok(())
}
