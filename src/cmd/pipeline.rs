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
        Box::new(sft_lora::stage::data::DataStage::in_run(&run, preset)),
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
            Box::new(fine_tune(&from.base(&run, &prev), &dir, preset)),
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
/// merged model `base`.
fn fine_tune(base: &std::path::Path, dir: &RunDir, preset: Preset) -> sft_lora::stage::TrainStage {
    let opts = sft_lora::stage::train::Options {
        base: Some(base.display().to_string()),
        config: serde_json::json!({ "epochs": 1 }),
        config_from: Some("the DAgger round's fine-tune".into()),
        ..Default::default()
    };
    sft_lora::stage::TrainStage::new(dir.clone(), preset, opts)
}
