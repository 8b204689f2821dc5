//! `bevpilot quantize-gptq ...`: the whole stage, one layer, or the evaluation.

use anyhow::{Context, Result};
use quantize_gptq::gptq::GptqConfig;
use quantize_gptq::stage::{default_gptq, GptqStage, Options};

use crate::cli::{GptqAction, GptqCmd, QuantArgs};

fn config(q: &QuantArgs, default_group: i64) -> GptqConfig {
    GptqConfig {
        bits: q.bits,
        group_size: q.group_size.unwrap_or(default_group),
        sym: q.sym,
        desc_act: q.act_order,
        static_groups: q.static_groups,
        damp_percent: q.damp,
        ..GptqConfig::default()
    }
}

pub fn command(cmd: GptqCmd) -> Result<()> {
    match cmd.action {
        Some(GptqAction::Layer {
            input,
            out,
            quant,
            rtn,
            seq_len,
        }) => {
            let r = quantize_gptq::layer::run(&input, &out, &config(&quant, 128), rtn, seq_len)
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
            let preset = cmd.run.preset.into();
            let default = default_gptq(preset);
            let opts = Options {
                seed: cmd.seed,
                model: cmd.model,
                data: cmd.data,
                out: cmd.out,
                config: bevpilot_core::config::overrides_of(&default, &config(&cmd.quant, default.group_size)),
                samples: cmd.samples,
                validation: cmd.validation,
            };
            super::stage(&GptqStage::new(super::run_dir(&cmd.run), preset, opts), cmd.fresh)
        }
    }
}
