//! What each command does: builds the library call from the parsed flags
//! and prints its report. Stage logic lives in the stage crates.

mod bench;
mod bev;
mod dataset;
mod deploy;
mod gptq;
mod pipeline;
mod sft;

use std::path::Path;
use std::time::Instant;

use anyhow::{anyhow, Context, Result};
use bevpilot_core::stage::{ensure, Outcome, Stage};
use bevpilot_core::RunDir;

use crate::cli::{BenchWhat, Cli, Command, RunArgs};

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::DatasetGen(cmd) => dataset::command(cmd),
        Command::Sim(a) => dataset::sim(a),
        Command::TrainBev(cmd) => bev::command(cmd),
        Command::SftLora { action } => sft::command(action),
        Command::QuantizeGptq(cmd) => gptq::command(cmd),
        Command::Deploy { action } => deploy::command(action),
        Command::Pipeline(a) => pipeline::run(&a),
        Command::Bench { what } => match what {
            BenchWhat::Sim { secs, expert_episodes } => dataset::bench_sim(secs, expert_episodes),
            BenchWhat::Bev {
                preset,
                model,
                iters,
                steps,
                no_ndarray,
            } => bev::bench(preset.into(), model.as_deref(), iters, steps, !no_ndarray),
            BenchWhat::Llm { run, prompts } => bench::llm(&run, prompts),
            BenchWhat::Sft { run, steps } => bench::sft(&run, steps),
            BenchWhat::Gptq {
                shapes,
                tokens,
                seq,
                threads,
            } => bench::gptq(&shapes, tokens, seq, threads),
            BenchWhat::Kernels { threads, secs, isa } => bench::kernels(threads, secs, isa.as_deref()),
        },
    }
}

/// `sft-lora data` as the binary runs it: its detections on deploy's engine.
fn on_engine(stage: sft_lora::stage::data::DataStage) -> sft_lora::stage::data::DataStage {
    stage.with_detector(::deploy::detector::engine_for)
}

/// The run directory the flags name.
fn run_dir(a: &RunArgs) -> RunDir {
    RunDir::or_default(a.run.as_deref(), a.preset.into())
}

/// A JSON file of overrides, or none.
fn overrides(path: Option<&Path>) -> Result<serde_json::Value> {
    match path {
        Some(p) => Ok(bevpilot_core::config::read_json(p)?),
        None => Ok(serde_json::Value::Null),
    }
}

/// Runs `stage` unless it is complete (`force`: start over), saying which
/// and why, then prints its report.
fn stage(stage: &dyn Stage, force: bool) -> Result<()> {
    let name = stage.name();
    let dir = stage.dir();
    let t0 = Instant::now();
    let outcome = ensure(stage, force, true, &mut |why| {
        println!("{name}: runs into {} ({why})", dir.display());
    })
    .map_err(|e| anyhow!(e))
    .with_context(|| format!("{name} failed"))?;
    match outcome {
        Outcome::Skipped => println!(
            "{name}: {} is complete, skipped (its inputs and configuration are unchanged)",
            dir.display()
        ),
        Outcome::Ran(_) => println!("{name}: finished in {:.1} s", t0.elapsed().as_secs_f64()),
    }
    let report = stage.report().map_err(|e| anyhow!(e))?;
    for line in report.lines() {
        println!("{name}: {line}");
    }
    Ok(())
}
