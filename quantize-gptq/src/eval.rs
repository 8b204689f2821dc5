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

/// exp(mean NLL) over the answer tokens of the records and over every
/// token of their text, from one forward pass per batch: the full text's
/// tokens are scored as L_ctrl, the answer's (with their L_ctrl weights)
/// as L_task.
pub fn text_perplexity(
    model: &CausalLm,
    tk: &TextTokenizer,
    records: &[SftRecord],
    device: &Device,
) -> Result<TextPerplexity> {
    let model = model.valid();
    let items: Vec<Encoded> = records
        .iter()
        .map(|r| {
            encode(tk, r).map(|mut e| {
                e.task_mask = std::mem::replace(&mut e.ctrl_mask, vec![1.0; e.target.len()]);
                e
            })
        })
        .collect::<Result<_, _>>()?;
    let pad = tk.id(PAD);
    // (NLL, tokens) of the answers and of the full text.
    let (mut answer, mut full) = ((0.0, 0.0), (0.0, 0.0));
    for chunk in items.chunks(16) {
        let b = sft_lora::sft::batch(chunk, pad, device);
        let weight =
            |m: fn(&Encoded) -> &Vec<f32>| -> f64 { chunk.iter().map(|e| m(e).iter().sum::<f32>() as f64).sum() };
        let (n_full, n_answer) = (weight(|e| &e.ctrl_mask), weight(|e| &e.task_mask));
        let (_, all, answers) = sft_lora::sft::sft_loss(model.forward_at(b.input.clone(), b.rows.clone()), &b, 0.0);
        full.0 += all.into_scalar::<f32>() as f64 * n_full;
        full.1 += n_full;
        answer.0 += answers.into_scalar::<f32>() as f64 * n_answer;
        answer.1 += n_answer;
    }
    let ppl = |(nll, n): (f64, f64)| (nll / f64::max(n, 1.0)).exp();
    Ok(TextPerplexity {
        answer: ppl(answer),
        full_text: ppl(full),
    })
}

/// A model's perplexity of the validation answers and of their whole text.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TextPerplexity {
    pub answer: f64,
    pub full_text: f64,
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
