//! `bevpilot pipeline`: every stage in order, each with the options it was
//! last run with in this run directory (or the preset's), skipped when it
//! is complete for its inputs; then the DAgger rounds, each a run directory
//! `RUN/dagger/R` of its own (records, fine-tune, GPTQ, bundle, evaluation).

use anyhow::Result;
use bevpilot_core::stage::Stage;
use bevpilot_core::{Preset, RunDir};

use crate::cli::PipelineArgs;

pub fn run(a: &PipelineArgs) -> Result<()> {
    let run = super::run_dir(&a.run);
    let preset = a.run.preset.into();
    println!("pipeline: preset {preset}, run directory {run}");
    let mut stages: Vec<Box<dyn Stage>> = vec![
        Box::new(dataset_gen::stage::DatasetStage::in_run(&run, preset)?),
        Box::new(train_bev::stage::BevStage::in_run(&run, preset)),
        Box::new(super::on_engine(sft_lora::stage::data::DataStage::in_run(&run, preset))),
        Box::new(sft_lora::stage::base::BaseStage::in_run(&run, preset)),
        Box::new(sft_lora::stage::TrainStage::in_run(&run, preset)),
    ];
    stages.extend(deployed(&run, preset));
    for s in &stages {
        super::stage(s.as_ref(), false)?;
    }
    let plan = deploy::stage::preset_dagger(preset);
    let rounds = a.dagger_rounds.unwrap_or(plan.rounds);
    let from = a.dagger_from.map_or(plan.from, Into::into);
    let mut prev = run.clone();
    let sft: sft_lora::stage::train::Options = bevpilot_core::stage::remembered(&run.sft());
    for r in 1..=rounds {
        let dir = deploy::dagger::round_dir(&run, r)?;
        let round: Vec<Box<dyn Stage>> = vec![
            Box::new(deploy::stage::DaggerStage::new(
                run.clone(),
                prev.clone(),
                dir.clone(),
                r,
                preset,
            )),
            Box::new(fine_tune(&from.base(&run, &prev), &dir, preset, &sft)),
        ];
        for s in round.iter().chain(&deployed(&dir, preset)) {
            super::stage(s.as_ref(), false)?;
        }
        stages.extend(round);
        stages.extend(deployed(&dir, preset));
        prev = dir;
    }
    println!("pipeline: outputs");
    for s in &stages {
        println!("  {:<16} {}  ({})", s.name(), s.dir().display(), s.outputs().join(", "));
    }
    Ok(())
}

/// Quantisation, the bundle and the evaluation of the SFT model in `run`.
fn deployed(run: &RunDir, preset: Preset) -> Vec<Box<dyn Stage>> {
    vec![
        Box::new(quantize_gptq::stage::GptqStage::in_run(run, preset)),
        Box::new(deploy::stage::PackageStage::in_run(run)),
        Box::new(deploy::stage::EvalStage::in_run(run, preset)),
    ]
}

/// A DAgger round's fine-tune: one epoch over its records, from the
/// merged model `base`, with the run's own SFT overrides (`sft`, its loss
/// terms for one) so the rounds train as the SFT did.
fn fine_tune(
    base: &std::path::Path,
    dir: &RunDir,
    preset: Preset,
    sft: &sft_lora::stage::train::Options,
) -> sft_lora::stage::TrainStage {
    let opts = sft_lora::stage::train::Options {
        base: Some(base.display().to_string()),
        config: one_epoch(&sft.config),
        config_from: Some("the DAgger round's fine-tune (the run's SFT overrides, one epoch)".into()),
        ..Default::default()
    };
    sft_lora::stage::TrainStage::new(dir.clone(), preset, opts)
}

/// SFT overrides with `epochs` set to 1.
fn one_epoch(overrides: &serde_json::Value) -> serde_json::Value {
    let mut c = match overrides {
        serde_json::Value::Object(m) => m.clone(),
        _ => serde_json::Map::new(),
    };
    c.insert("epochs".into(), 1.into());
    serde_json::Value::Object(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_dagger_fine_tune_keeps_the_run_s_sft_overrides_for_one_epoch() {
        assert_eq!(one_epoch(&serde_json::Value::Null), serde_json::json!({ "epochs": 1 }));
        assert_eq!(
            one_epoch(&serde_json::json!({ "speed_mean_weight": 1.0, "epochs": 3 })),
            serde_json::json!({ "speed_mean_weight": 1.0, "epochs": 1 })
        );
    }
}
