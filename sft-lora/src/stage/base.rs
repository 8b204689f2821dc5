//! `bevpilot sft-lora base`: the built-in byte-level BPE tokenizer and a
//! small Llama pretrained on RUN/sft/data's text -> RUN/base (an HF model
//! directory), so the pipeline needs no network.

use std::path::PathBuf;

use bevpilot_core::stage::{BoxError, Input, Stage};
use bevpilot_core::{Preset, RunDir};
use serde::{Deserialize, Serialize};

use super::read_records;
use crate::base::{build_base, preset_shape, BaseMetrics};
use crate::sftdata::{TRAIN, VAL};

pub const METRICS: &str = "metrics.json";

/// What a user may set; kept in the stage's record for `pipeline`.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Options {
    /// Seed of the initial weights (default 0).
    pub seed: Option<u64>,
    /// SFT data directory (default RUN/sft/data).
    pub data: Option<PathBuf>,
    /// Output directory (default RUN/base).
    pub out: Option<PathBuf>,
}

pub struct BaseStage {
    pub run: RunDir,
    pub preset: Preset,
    pub opts: Options,
}

impl BaseStage {
    pub fn new(run: RunDir, preset: Preset, opts: Options) -> Self {
        Self { run, preset, opts }
    }

    /// The stage as `pipeline` runs it: with the options recorded in RUN/base.
    pub fn in_run(run: &RunDir, preset: Preset) -> Self {
        Self::new(run.clone(), preset, bevpilot_core::stage::remembered(&run.base()))
    }

    fn data(&self) -> PathBuf {
        self.opts.data.clone().unwrap_or_else(|| self.run.sft_data())
    }
}

impl Stage for BaseStage {
    fn name(&self) -> &'static str {
        "sft-lora base"
    }

    fn dir(&self) -> PathBuf {
        self.opts.out.clone().unwrap_or_else(|| self.run.base())
    }

    fn inputs(&self) -> Result<Vec<Input>, BoxError> {
        Ok(super::record_inputs(&self.data()))
    }

    fn config(&self) -> Result<serde_json::Value, BoxError> {
        let (vocab, hidden, layers, heads, kv_heads, seq_len, steps) = preset_shape(self.preset);
        Ok(serde_json::json!({
            "vocab": vocab, "hidden": hidden, "layers": layers, "heads": heads,
            "kv_heads": kv_heads, "seq_len": seq_len, "steps": steps,
            "tokenizer_version": crate::tokenizer::TOKENIZER_VERSION,
            "seed": self.opts.seed.unwrap_or(0),
        }))
    }

    fn options(&self) -> serde_json::Value {
        serde_json::to_value(&self.opts).expect("options serialize")
    }

    fn outputs(&self) -> Vec<String> {
        [
            "config.json",
            "model.safetensors",
            "tokenizer.json",
            crate::control::CONTROL,
            METRICS,
        ]
        .map(String::from)
        .to_vec()
    }

    fn run(&self, progress: bool) -> Result<(), BoxError> {
        let (mut train, val) = (read_records(&self.data(), TRAIN)?, read_records(&self.data(), VAL)?);
        // Pretrained on the logged drives' text: the closing
        // counterfactuals are fine-tuning data, and a base of the same
        // drives is the same base with them or without.
        train.retain(|r| !r.counterfactual);
        let spec = crate::control::ControlSpec::load(&self.data())?;
        let bar = bevpilot_core::progress::bar(progress, 0, "sft-lora base", "steps");
        build_base(
            &train,
            &val,
            self.preset,
            self.opts.seed.unwrap_or(0),
            &spec,
            &self.dir(),
            &mut |s, n, l| {
                bar.set_message(format!("loss {l:.3}"));
                let line = || format!("sft-lora base: step {}/{n}, loss {l:.3}", s + 1);
                bevpilot_core::progress::advance(&bar, progress, s as u64 + 1, n as u64, line);
            },
        )?;
        bar.finish_and_clear();
        Ok(())
    }

    fn report(&self) -> Result<String, BoxError> {
        let m: BaseMetrics = bevpilot_core::config::load(&self.dir().join(METRICS))?;
        Ok(format!(
            "{} parameters, vocab {}, {} tokens seen, final loss {:.3}, validation perplexity {:.2}, {:.1} s ({:.0} tokens/s)",
            m.parameters, m.vocab_size, m.tokens_seen, m.final_loss, m.perplexity, m.seconds, m.tokens_per_s
        ))
    }
}
