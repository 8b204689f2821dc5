//! `bevpilot pipeline`: every stage in order, each with the options it was
//! last run with in this run directory (or the preset's), skipped when it
//! is complete for its inputs.

use anyhow::Result;
use bevpilot_core::stage::Stage;

use crate::cli::RunArgs;

pub fn run(a: &RunArgs) -> Result<()> {
    let run = super::run_dir(a);
    let preset = a.preset.into();
    println!("pipeline: preset {preset}, run directory {run}");
    let stages: Vec<Box<dyn Stage>> = vec![
        Box::new(dataset_gen::stage::DatasetStage::in_run(&run, preset)?),
        Box::new(train_bev::stage::BevStage::in_run(&run, preset)),
        Box::new(sft_lora::stage::data::DataStage::in_run(&run, preset)),
        Box::new(sft_lora::stage::base::BaseStage::in_run(&run, preset)),
        Box::new(sft_lora::stage::TrainStage::in_run(&run, preset)),
        Box::new(quantize_gptq::stage::GptqStage::in_run(&run, preset)),
        Box::new(deploy::stage::PackageStage::in_run(&run)),
        Box::new(deploy::stage::EvalStage::in_run(&run, preset)),
    ];
    for s in &stages {
        super::stage(s.as_ref(), false)?;
    }
    println!("pipeline: outputs");
    for s in &stages {
        println!("  {:<16} {}  ({})", s.name(), s.dir().display(), s.outputs().join(", "));
    }
    Ok(())
}
