//! `bevpilot quantize-gptq ...`: the whole stage, one layer, or the evaluation.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use quantize_gptq::gptq::GptqConfig;

use crate::{run_dir, StageArgs};

#[derive(Args)]
#[command(args_conflicts_with_subcommands = true)]
pub struct GptqCmd {
    #[command(subcommand)]
    action: Option<GptqAction>,
    #[command(flatten)]
    stage: StageArgs,
    /// FP32 model directory (default RUN/sft/merged).
    #[arg(long)]
    model: Option<PathBuf>,
    /// SFT data directory (default RUN/sft/data).
    #[arg(long)]
    data: Option<PathBuf>,
    /// Output directory (default RUN/gptq).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Calibration records from the training split (default 128; tiny 16).
    #[arg(long)]
    samples: Option<usize>,
    #[command(flatten)]
    quant: QuantArgs,
    /// Start over, discarding finished layers.
    #[arg(long)]
    fresh: bool,
}

/// The quantizer's settings.
#[derive(Args, Clone)]
pub struct QuantArgs {
    /// Bits per weight: 2, 3, 4 or 8.
    #[arg(long, default_value_t = 4)]
    bits: u32,
    /// Columns per group, -1 for one group per row (default 128; tiny 32).
    #[arg(long, allow_hyphen_values = true)]
    group_size: Option<i64>,
    /// Symmetric quantization (default asymmetric, as the study).
    #[arg(long)]
    sym: bool,
    /// Act-order (desc_act): columns by descending Hessian diagonal.
    #[arg(long)]
    act_order: bool,
    /// Groups' parameters from the original weights, before any update.
    #[arg(long)]
    static_groups: bool,
    /// Damping as a fraction of the mean Hessian diagonal.
    #[arg(long, default_value_t = 0.01)]
    damp: f64,
}

impl QuantArgs {
    fn config(&self, default_group: i64) -> GptqConfig {
        GptqConfig {
            bits: self.bits,
            group_size: self.group_size.unwrap_or(default_group),
            sym: self.sym,
            desc_act: self.act_order,
            static_groups: self.static_groups,
            damp_percent: self.damp,
            ..GptqConfig::default()
        }
    }
}

#[derive(Subcommand)]
enum GptqAction {
    /// One linear layer: W [out, in] and X [tokens, in] or H [in, in] -> dequantized, codes, scale, zero, g_idx, output_sq_error.
    Layer {
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        quant: QuantArgs,
        /// Round-to-nearest instead of GPTQ.
        #[arg(long)]
        rtn: bool,
        /// Tokens per calibration sequence in X (0: X is one sequence).
        #[arg(long, default_value_t = 0)]
        seq_len: usize,
    },
    /// Perplexity and decoding agreement of a GPTQ directory against its FP32 model (and RTN).
    Eval {
        /// GPTQ model directory.
        #[arg(long)]
        model: PathBuf,
        /// The FP32 model it was quantized from.
        #[arg(long)]
        fp32: PathBuf,
        /// SFT data directory holding val.jsonl.
        #[arg(long)]
        data: PathBuf,
    },
}

pub fn run(cmd: GptqCmd) -> Result<()> {
    match cmd.action {
        Some(GptqAction::Layer {
            input,
            out,
            quant,
            rtn,
            seq_len,
        }) => {
            let r = quantize_gptq::layer::run(&input, &out, &quant.config(128), rtn, seq_len)
                .with_context(|| format!("quantizing the layer in {}", input.display()))?;
            println!(
                "quantize-gptq layer: [{} x {}], {} groups, output squared error {:.4} ({} ; RTN {:.4}) -> {}",
                r.rows,
                r.cols,
                r.groups,
                r.output_sq_error,
                r.damp_used
                    .map(|d| format!("damping {d}"))
                    .unwrap_or_else(|| "RTN".into()),
                r.rtn_sq_error,
                out.display()
            );
            Ok(())
        }
        Some(GptqAction::Eval { model, fp32, data }) => {
            let (p, a) = quantize_gptq::stage::eval_command(&model, &fp32, &data, true)
                .with_context(|| format!("evaluating {}", model.display()))?;
            println!(
                "answer perplexity: FP32 {:.4}, GPTQ {:.4} ({:+.2} %), RTN {:.4} ({:+.2} %)",
                p.fp32,
                p.gptq,
                100.0 * (p.gptq / p.fp32 - 1.0),
                p.rtn,
                100.0 * (p.rtn / p.fp32 - 1.0)
            );
            println!(
                "agreement with FP32: GPTQ maneuver {:.1} %, control tokens {:.1} %; RTN maneuver {:.1} %, control tokens {:.1} %",
                100.0 * a.gptq.maneuver,
                100.0 * a.gptq.control_tokens,
                100.0 * a.rtn.maneuver,
                100.0 * a.rtn.control_tokens
            );
            Ok(())
        }
        None => {
            let s = &cmd.stage;
            let default = quantize_gptq::stage::default_gptq(s.preset);
            stage(&quantize_gptq::stage::StageOptions {
                preset: s.preset,
                run: run_dir(s.run.as_deref(), s.preset),
                seed: s.seed,
                model: cmd.model,
                data: cmd.data,
                out: cmd.out,
                gptq: cmd.quant.config(default.group_size),
                samples: cmd.samples,
                fresh: cmd.fresh,
                progress: true,
            })
        }
    }
}

/// The stage with its report.
pub fn stage(opts: &quantize_gptq::stage::StageOptions) -> Result<()> {
    println!(
        "quantize-gptq: {} -> {}",
        opts.model
            .clone()
            .unwrap_or_else(|| opts.run.join("sft").join("merged"))
            .display(),
        opts.out.clone().unwrap_or_else(|| opts.run.join("gptq")).display()
    );
    let out = quantize_gptq::stage::run_stage(opts).with_context(|| {
        format!(
            "quantizing (train the model first with `bevpilot sft-lora train --run {}`)",
            opts.run.display()
        )
    })?;
    if !out.ran {
        println!("quantize-gptq: {} is complete, skipped", out.dir.display());
    }
    print!("{}", quantize_gptq::stage::table(&out.metrics));
    Ok(())
}
