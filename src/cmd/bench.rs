//! `bevpilot bench llm`, `bench sft` and `bench kernels`.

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

pub fn sft(a: &RunArgs, steps: usize) -> Result<()> {
    use sft_lora::bench::{from_dirs, Head};
    let run = super::run_dir(a);
    let (cfg, timings) = from_dirs(&run.base(), &run.sft_data(), a.preset.into(), steps)
        .context("timing SFT steps (run `bevpilot sft-lora base` and `sft-lora data` first)")?;
    println!(
        "bench sft: {steps} steps per way, batches of {} by length, LoRA r {}",
        cfg.batch_size, cfg.lora.r
    );
    println!("{:<36} {:>10} {:>12}", "output head", "ms/step", "tokens/s");
    for t in &timings {
        let what = match t.head {
            Head::Everywhere => "every position (scored ones picked)",
            Head::Scored => "scored positions only (train)",
        };
        println!("{what:<36} {:>10.1} {:>12.0}", t.ms_per_step(), t.tokens_per_s());
    }
    println!(
        "{:<36} {:>10.2}",
        "speed-up",
        timings[0].seconds / timings[1].seconds.max(1e-12)
    );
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

pub fn gptq(shapes: &[String], tokens: usize, seq: usize, threads: usize) -> Result<()> {
    use quantize_gptq::bench::{parse_shape, projection_7b, shape, LLAMA7B_CALIBRATION_TOKENS};
    let shapes = shapes
        .iter()
        .map(|s| parse_shape(s).map_err(anyhow::Error::msg))
        .collect::<Result<Vec<_>>>()?;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .context("building the thread pool")?;
    println!(
        "bench gptq: 4-bit g128 asymmetric, {tokens} calibration tokens per shape in sequences of {seq}, {} threads",
        pool.current_num_threads()
    );
    println!(
        "{:>16} {:>20} {:>10} {:>12}",
        "rows x cols", "hessian s/1k tokens", "solve s", "peak MB"
    );
    let mut timings = Vec::new();
    for (i, &(r, c)) in shapes.iter().enumerate() {
        let t = pool
            .install(|| shape(r, c, tokens, seq, i as u64))
            .with_context(|| format!("shape {r} x {c}"))?;
        println!(
            "{:>16} {:>20.5} {:>10.3} {:>12.0}",
            format!("{r} x {c}"),
            t.hessian_s_per_1k_tokens,
            t.solve_s,
            t.peak_mb
        );
        timings.push(t);
    }
    if let Some((h, s)) = projection_7b(&timings) {
        println!(
            "7B Llama-shaped projection (32 layers, {LLAMA7B_CALIBRATION_TOKENS} calibration tokens, forward passes not counted): \
             Hessians {:.0} s + solves {:.0} s = {:.1} min",
            h,
            s,
            (h + s) / 60.0
        );
    }
    Ok(())
}
