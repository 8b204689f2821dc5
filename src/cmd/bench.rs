//! `bevpilot bench llm` and `bevpilot bench kernels`.

use anyhow::{Context, Result};
use deploy::engine::kernels::Isa;

use crate::cli::RunArgs;

pub fn llm(a: &RunArgs, prompts: usize) -> Result<()> {
    let run = super::run_dir(a);
    let val = sft_lora::stage::read_records(&run.sft_data(), sft_lora::sftdata::VAL)
        .context("reading the validation prompts (run the pipeline first)")?;
    let rows = deploy::bench::llm(&run.sft_merged(), &run.gptq(), &val, prompts)
        .context("benchmarking the decision LM (run `bevpilot quantize-gptq` first)")?;
    println!("{:<60} {:>14}", "benchmark (bench llm)", "value");
    for r in rows {
        println!("{:<60} {:>10.2} {}", r.what, r.value, r.unit);
    }
    Ok(())
}

pub fn kernels(threads: usize, secs: f64, isa: Option<&str>) -> Result<()> {
    let isa = match isa {
        None => Isa::detect(),
        Some(name) => Isa::from_name(name)?,
    };
    println!("{:<72} {:>10}", "benchmark (bench kernels)", "value");
    for r in deploy::bench::kernels(isa, threads, secs)? {
        println!("{:<72} {:>10.1} {}", r.what, r.value, r.unit);
    }
    Ok(())
}
