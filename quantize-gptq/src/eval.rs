//! `quantize-gptq eval`: FP32 vs GPTQ vs RTN on the validation split.
//! Perplexity of the SFT answers (the tokens the fine-tuned model is
//! trained on, prompt masked) and of the whole SFT text (every token);
//! agreement of greedy constrained decoding with the FP32 model's answers
//! (maneuver token, and the maneuver, speed and steering tokens together);
//! weight bytes of the quantized linears and bits per weight.

use std::collections::BTreeMap;

use burn::module::Module;
use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use sft_lora::chat::{encode, Encoded};
use sft_lora::control::{CONTROL_TOKENS, MANEUVER_AT};
use sft_lora::eval::decide_all;
use sft_lora::llm::CausalLm;
use sft_lora::sftdata::SftRecord;
use sft_lora::tokenizer::{TextTokenizer, PAD};

use crate::checkpoint::PackedLinear;
use crate::error::Result;

/// exp(mean NLL) over the answer tokens of the records, or over every
/// token of their text (`full_text`).
pub fn text_perplexity(
    model: &CausalLm,
    tk: &TextTokenizer,
    records: &[SftRecord],
    device: &Device,
    full_text: bool,
) -> Result<f64> {
    let model = model.valid();
    let items: Vec<Encoded> = records
        .iter()
        .map(|r| {
            encode(tk, r).map(|mut e| {
                if full_text {
                    e.ctrl_mask = vec![1.0; e.target.len()];
                }
                e
            })
        })
        .collect::<Result<_, _>>()?;
    let pad = tk.id(PAD);
    let (mut nll, mut tokens) = (0.0, 0.0);
    for chunk in items.chunks(16) {
        let b = sft_lora::sft::batch(chunk, pad, device);
        let n: f64 = chunk.iter().map(|e| e.ctrl_mask.iter().sum::<f32>() as f64).sum();
        let (_, ctrl, _) = sft_lora::sft::sft_loss(model.forward_at(b.input.clone(), b.rows.clone()), &b, 0.0);
        nll += ctrl.into_scalar::<f32>() as f64 * n;
        tokens += n;
    }
    Ok((nll / tokens.max(1.0)).exp())
}

/// Greedy constrained answers (token ids) of every record, in record
/// order, decoded a few at a time (`sft_lora::eval::decide_all`).
pub fn answers(
    model: &CausalLm,
    tk: &TextTokenizer,
    records: &[SftRecord],
    device: &Device,
    on: &(dyn Fn() + Sync),
) -> Result<Vec<Vec<u32>>> {
    let decided = decide_all(model, tk, records, device, &|_, _| on())?;
    Ok(decided.into_iter().map(|(answer, _, _)| answer).collect())
}

/// How often a model's answers agree with the reference answers.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Agreement {
    /// Same maneuver token.
    pub maneuver: f64,
    /// Same maneuver, speed and steering tokens (share of the three).
    pub control_tokens: f64,
    /// The whole answer identical.
    pub exact: f64,
}

pub fn agreement(reference: &[Vec<u32>], other: &[Vec<u32>]) -> Agreement {
    let n = reference.len().max(1) as f64;
    let (mut m, mut c, mut e) = (0.0, 0.0, 0.0);
    for (a, b) in reference.iter().zip(other) {
        m += (a.get(MANEUVER_AT) == b.get(MANEUVER_AT)) as u8 as f64;
        c += (0..CONTROL_TOKENS).filter(|&i| a.get(i) == b.get(i)).count() as f64 / CONTROL_TOKENS as f64;
        e += (a == b) as u8 as f64;
    }
    Agreement {
        maneuver: m / n,
        control_tokens: c / n,
        exact: e / n,
    }
}

/// Weight storage of the quantized linears.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct WeightBytes {
    pub fp32: usize,
    pub int4: usize,
}

pub fn weight_bytes(linears: &BTreeMap<String, PackedLinear>) -> (WeightBytes, f64) {
    let params: usize = linears.values().map(|p| p.out * p.inp).sum();
    let packed: usize = linears.values().map(PackedLinear::bytes).sum();
    (
        WeightBytes {
            fp32: 4 * params,
            int4: packed,
        },
        8.0 * packed as f64 / params.max(1) as f64,
    )
}
