//! `sft-lora eval`: greedy constrained decoding on the validation split,
//! scored against the expert. Maneuver accuracy, control-token accuracy
//! (maneuver, speed and steering tokens exactly right), target-speed and
//! steering MAE of the decoded bin centres against the expert's continuous
//! values, reason accuracy, perplexity of the answer tokens, and the latency
//! of one decision (prefill of the prompt + the answer token by token with
//! the KV cache).

use std::collections::BTreeMap;
use std::time::Instant;

use bevpilot_core::config::variant_name;
use bevpilot_core::stats::quantile;
use burn::tensor::{Device, Int, Tensor, TensorData};
use serde::{Deserialize, Serialize};

use crate::chat::{encode, prompt_ids};
use crate::control::ControlSpace;
use crate::error::Result;
use crate::grammar::Grammar;
use crate::llm::{CausalLm, KvCache};
use crate::sftdata::SftRecord;
use crate::tokenizer::{TextTokenizer, PAD};
use crate::train::mean_loss;

/// Last-position logits [V] of `tokens` continuing `cache`.
fn next_logits(model: &CausalLm, tokens: &[u32], cache: &mut KvCache, device: &Device) -> Vec<f32> {
    let ids: Vec<i64> = tokens.iter().map(|&t| t as i64).collect();
    let input = Tensor::<2, Int>::from_data(TensorData::new(ids, [1, tokens.len()]), device);
    let logits = model.forward(input, Some(cache)); // [1, t, V]
    let [_, t, v] = logits.dims();
    logits
        .narrow(1, t - 1, 1)
        .reshape([v])
        .into_data()
        .try_to_vec::<f32>()
        .expect("f32 logits")
}

/// Greedy decoding of the answer to `prompt` under the grammar: every token
/// is the most likely one the grammar allows. Returns the answer's tokens
/// (without the end token's successors) and the seconds it took.
pub fn decide(model: &CausalLm, grammar: &Grammar, prompt: &[u32], device: &Device) -> (Vec<u32>, f64) {
    let t0 = Instant::now();
    let mut cache = KvCache::new();
    let logits = next_logits(model, prompt, &mut cache, device);
    let answer = grammar.decode(logits, |token| next_logits(model, &[token], &mut cache, device));
    (answer, t0.elapsed().as_secs_f64())
}

/// Correct / total for one expert maneuver.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct Count {
    pub correct: usize,
    pub total: usize,
}

/// What `sft-lora eval` reports (`metrics.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SftMetrics {
    pub records: usize,
    pub maneuver_accuracy: f64,
    /// Share of the three control tokens (maneuver, speed, steering) decoded exactly.
    pub control_token_accuracy: f64,
    /// [m/s]
    pub speed_mae_mps: f64,
    pub steer_mae: f64,
    pub reason_accuracy: f64,
    /// exp of the mean NLL of the answer tokens (teacher forcing).
    pub perplexity: f64,
    /// Answers that failed to parse (0: the grammar holds).
    pub unparsed: usize,
    pub mean_prompt_tokens: f64,
    pub mean_answer_tokens: f64,
    pub latency_p50_ms: f64,
    pub latency_p99_ms: f64,
    /// Maneuver accuracy per expert maneuver.
    pub by_maneuver: BTreeMap<String, Count>,
}

/// Decodes every record and scores it; `on_record(done, total)` reports progress.
pub fn evaluate(
    model: &CausalLm,
    tk: &TextTokenizer,
    records: &[SftRecord],
    device: &Device,
    on_record: &mut dyn FnMut(usize, usize),
) -> Result<SftMetrics> {
    let space = ControlSpace::default();
    let grammar = Grammar::new(tk, &space)?;
    let (mut man, mut tok, mut reason, mut unparsed) = (0usize, 0usize, 0usize, 0usize);
    let (mut speed_err, mut steer_err) = (0.0, 0.0);
    let (mut prompt_tokens, mut answer_tokens) = (0usize, 0usize);
    let mut latencies = Vec::with_capacity(records.len());
    let mut by_maneuver: BTreeMap<String, Count> = BTreeMap::new();
    for (i, rec) in records.iter().enumerate() {
        let prompt = prompt_ids(tk, &rec.messages[0].content, &rec.messages[1].content)?;
        let (answer, secs) = decide(model, &grammar, &prompt, device);
        latencies.push(secs * 1e3);
        prompt_tokens += prompt.len();
        answer_tokens += answer.len();
        let c = &rec.control;
        let count = by_maneuver.entry(variant_name(&c.maneuver)).or_default();
        count.total += 1;
        match space.parse(&tk.decode(&answer)?) {
            Ok(a) => {
                let ok_m = a.maneuver == c.maneuver;
                man += ok_m as usize;
                count.correct += ok_m as usize;
                tok += ok_m as usize
                    + (a.speed_bin == space.speed_bin(c.target_speed)) as usize
                    + (a.steer_bin == space.steer_bin(c.steer)) as usize;
                reason += (a.reason == c.reason) as usize;
                speed_err += (space.speed_value(a.speed_bin) - c.target_speed).abs();
                steer_err += (space.steer_value(a.steer_bin) - c.steer).abs();
            }
            Err(_) => {
                unparsed += 1;
                speed_err += c.target_speed.abs();
                steer_err += c.steer.abs();
            }
        }
        on_record(i + 1, records.len());
    }
    let encoded: Vec<_> = records.iter().map(|r| encode(tk, r)).collect::<Result<_>>()?;
    let (_, ctrl, _) = mean_loss(model, &encoded, tk.id(PAD), 0.0, device);
    let n = records.len().max(1) as f64;
    Ok(SftMetrics {
        records: records.len(),
        maneuver_accuracy: man as f64 / n,
        control_token_accuracy: tok as f64 / (3.0 * n),
        speed_mae_mps: speed_err / n,
        steer_mae: steer_err / n,
        reason_accuracy: reason as f64 / n,
        perplexity: ctrl.exp(),
        unparsed,
        mean_prompt_tokens: prompt_tokens as f64 / n,
        mean_answer_tokens: answer_tokens as f64 / n,
        latency_p50_ms: quantile(&latencies, 0.5),
        latency_p99_ms: quantile(&latencies, 0.99),
        by_maneuver,
    })
}

/// The metrics as a short table.
pub fn table(m: &SftMetrics) -> String {
    let mut s = String::new();
    let mut row = |k: &str, v: String| s.push_str(&format!("{k:<28} {v}\n"));
    row("records", m.records.to_string());
    row("maneuver accuracy", format!("{:.1} %", 100.0 * m.maneuver_accuracy));
    row(
        "control-token accuracy",
        format!("{:.1} %", 100.0 * m.control_token_accuracy),
    );
    row("target-speed MAE", format!("{:.3} m/s", m.speed_mae_mps));
    row("steering MAE", format!("{:.4}", m.steer_mae));
    row("reason accuracy", format!("{:.1} %", 100.0 * m.reason_accuracy));
    row("answer perplexity", format!("{:.3}", m.perplexity));
    row("unparsed answers", m.unparsed.to_string());
    row("mean prompt tokens", format!("{:.1}", m.mean_prompt_tokens));
    row(
        "decision latency p50 / p99",
        format!("{:.2} / {:.2} ms", m.latency_p50_ms, m.latency_p99_ms),
    );
    for (name, c) in &m.by_maneuver {
        row(
            &format!("  maneuver {name}"),
            format!(
                "{}/{} ({:.1} %)",
                c.correct,
                c.total,
                100.0 * c.correct as f64 / c.total.max(1) as f64
            ),
        );
    }
    s
}
