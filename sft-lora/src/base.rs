//! The built-in base model: a small Llama-architecture causal LM pretrained
//! on the scene and answer text of the driving logs, so the pipeline needs no
//! network. Pretraining packs the encoded texts end to end (each closed by
//! `<|eos|>`) into fixed-length sequences and minimises the next-token NLL
//! with AdamW, linear warm-up + cosine decay and global-norm clipping.

use bevpilot_core::train::clip_global_norm;
use bevpilot_core::train::OptimConfig;
use burn::module::Module;
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::Device;
use serde::{Deserialize, Serialize};

use crate::chat::Encoded;
use crate::error::{Error, Result};
use crate::llm::{CausalLm, LlmConfig};
use crate::sft::{batch, sft_loss};
use crate::tokenizer::{TextTokenizer, EOS, PAD};

/// Pretraining length and batch shape.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PretrainConfig {
    pub seq_len: usize,
    pub batch_size: usize,
    pub steps: usize,
    pub optim: OptimConfig,
}

/// An HF-style Llama config for the built-in model. The MLP is 3x the
/// hidden size, so every projection's input width is a multiple of the
/// hidden size and GPTQ's groups (128 on quick) divide it.
pub fn llama_config(vocab_size: usize, hidden: usize, layers: usize, heads: usize, kv_heads: usize) -> LlmConfig {
    let v = serde_json::json!({
        "architectures": ["LlamaForCausalLM"],
        "model_type": "llama",
        "vocab_size": vocab_size,
        "hidden_size": hidden,
        "intermediate_size": 3 * hidden,
        "num_hidden_layers": layers,
        "num_attention_heads": heads,
        "num_key_value_heads": kv_heads,
        "head_dim": hidden / heads,
        "rms_norm_eps": 1e-5,
        "rope_theta": 10000.0,
        "max_position_embeddings": 1024,
        "tie_word_embeddings": true,
        "hidden_act": "silu",
        "torch_dtype": "float32",
    });
    serde_json::from_value(v).expect("a complete Llama config")
}

/// Packs encoded texts into sequences of `seq_len + 1` tokens (inputs and
/// shifted targets), every position scored.
pub fn pack(tk: &TextTokenizer, texts: &[String], seq_len: usize) -> Result<Vec<Encoded>> {
    let eos = tk.id(EOS);
    let mut stream = Vec::new();
    for t in texts {
        stream.extend(tk.encode(t)?);
        stream.push(eos);
    }
    if stream.len() < seq_len + 1 {
        return Err(Error::Invalid(format!(
            "pretraining text holds {} tokens, fewer than one sequence of {}",
            stream.len(),
            seq_len + 1
        )));
    }
    Ok(stream
        .windows(seq_len + 1)
        .step_by(seq_len)
        .map(|w| Encoded {
            input: w[..seq_len].to_vec(),
            target: w[1..].to_vec(),
            ctrl_mask: vec![1.0; seq_len],
            task_mask: vec![0.0; seq_len],
            soft: Vec::new(),
            speed: None,
        })
        .collect())
}

/// Pretrains `model` (on an autodiff device) on the packed sequences;
/// returns the model and the loss of every step. `on_step(step, loss)` is
/// called after each step (progress display).
pub fn pretrain(
    mut model: CausalLm,
    tk: &TextTokenizer,
    seqs: &[Encoded],
    cfg: &PretrainConfig,
    device: &Device,
    on_step: &mut dyn FnMut(usize, f64),
) -> (CausalLm, Vec<f64>) {
    let mut optim = AdamWConfig::new()
        .with_weight_decay(cfg.optim.weight_decay as f32)
        .init();
    let pad = tk.id(PAD);
    let mut losses = Vec::with_capacity(cfg.steps);
    for step in 0..cfg.steps {
        let start = (step * cfg.batch_size) % seqs.len().max(1);
        let items: Vec<Encoded> = (0..cfg.batch_size)
            .map(|i| seqs[(start + i) % seqs.len()].clone())
            .collect();
        let b = batch(&items, pad, device);
        let logits = model.forward_at(b.input.clone(), b.rows.clone());
        let (loss, _, _) = sft_loss(logits, &b, 0.0);
        let mut grads = GradientsParams::from_grads(loss.backward(), &model);
        let (m, _) = clip_global_norm(model, &mut grads, cfg.optim.grad_clip_norm);
        model = optim.step(cfg.optim.lr_at(step, cfg.steps), m, grads);
        let l = loss.into_scalar::<f32>() as f64;
        losses.push(l);
        on_step(step, l);
    }
    (model, losses)
}

/// Perplexity of `model` on packed sequences (exp of the mean NLL).
pub fn perplexity(model: &CausalLm, tk: &TextTokenizer, seqs: &[Encoded], device: &Device) -> f64 {
    let model = model.valid();
    let pad = tk.id(PAD);
    let (mut sum, mut n) = (0.0, 0usize);
    for chunk in seqs.chunks(8) {
        let b = batch(chunk, pad, device);
        let (loss, _, _) = sft_loss(model.forward_at(b.input.clone(), b.rows.clone()), &b, 0.0);
        sum += loss.into_scalar::<f32>() as f64 * chunk.len() as f64;
        n += chunk.len();
    }
    (sum / n.max(1) as f64).exp()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::control::ControlSpec;

    #[test]
    fn pretraining_a_tiny_model_learns_the_scene_text() {
        let space = ControlSpec::default();
        let texts: Vec<String> = (0..60)
            .map(|i| format!("scene v1\ntask: follow\nego: speed {}.0 accel +0.0\n<|spd_{:03}|><|m_follow|><|str_064|> following the lead vehicle<|end|>", 15 + i % 5, 48 + 3 * (i % 5)))
            .collect();
        let tk = TextTokenizer::train(texts.iter(), 400, &space).unwrap();
        let seqs = pack(&tk, &texts, 32).unwrap();
        let device = Device::flex().autodiff();
        let cfg = llama_config(tk.vocab_size(), 32, 2, 4, 2);
        let model = CausalLm::new(&cfg, &device);
        let plain = Device::flex();
        let before = perplexity(&model, &tk, &seqs, &plain);
        let pc = PretrainConfig {
            seq_len: 32,
            batch_size: 8,
            steps: 150,
            optim: OptimConfig {
                lr: 3e-3,
                weight_decay: 0.0,
                warmup_steps: 5,
                min_lr_ratio: 0.1,
                grad_clip_norm: 1.0,
            },
        };
        let (model, losses) = pretrain(model, &tk, &seqs, &pc, &device, &mut |_, _| {});
        let after = perplexity(&model, &tk, &seqs, &plain);
        // The digits vary at random, so the loss has a floor well above zero.
        let end = losses[losses.len() - 10..].iter().sum::<f64>() / 10.0;
        assert!(end < losses[0] / 2.5, "loss {} -> {end}", losses[0]);
        assert!(after < before / 10.0, "perplexity {before} -> {after}");
    }
}

/// Base-model sizes per preset: (vocab, hidden, layers, heads, kv heads, seq_len, steps).
pub fn preset_shape(preset: bevpilot_core::Preset) -> (usize, usize, usize, usize, usize, usize, usize) {
    match preset {
        bevpilot_core::Preset::Tiny => (400, 32, 2, 4, 2, 64, 20),
        // 600 steps (1.2 M tokens): the loss levels off at about 0.5 from
        // step 240 on; 900 cost 120 s more of the pipeline, 1200 220 s.
        bevpilot_core::Preset::Quick => (1024, 128, 4, 4, 2, 128, 600),
        bevpilot_core::Preset::Paper => (4096, 256, 8, 8, 4, 256, 20000),
    }
}

/// What `sft-lora base` reports in `metrics.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BaseMetrics {
    pub parameters: usize,
    pub vocab_size: usize,
    pub tokens_seen: usize,
    pub train_sequences: usize,
    pub final_loss: f64,
    /// Perplexity on the validation records' text.
    pub perplexity: f64,
    pub seconds: f64,
    pub tokens_per_s: f64,
}

/// Text of one SFT record for pretraining: the system prompt, the scene
/// prompt and its answer (so the tokenizer learns all three).
pub fn record_text(rec: &crate::sftdata::SftRecord) -> String {
    format!(
        "{}\n{}{}",
        rec.messages[0].content, rec.messages[1].content, rec.messages[2].content
    )
}

/// `sft-lora base`: trains the tokenizer and the base model on the SFT
/// records' text and writes an HF model directory (`config.json`,
/// `model.safetensors`, `tokenizer.json`, `generation_config.json`) plus
/// `metrics.json` and `pretrain.json` into `out`.
pub fn build_base(
    train: &[crate::sftdata::SftRecord],
    val: &[crate::sftdata::SftRecord],
    preset: bevpilot_core::Preset,
    seed: u64,
    spec: &crate::control::ControlSpec,
    out: &std::path::Path,
    on_step: &mut dyn FnMut(usize, usize, f64),
) -> Result<BaseMetrics> {
    let start = std::time::Instant::now();
    let space = *spec;
    let (vocab, hidden, layers, heads, kv, seq_len, steps) = preset_shape(preset);
    let texts: Vec<String> = train.iter().map(record_text).collect();
    let val_texts: Vec<String> = val.iter().map(record_text).collect();
    let tk = TextTokenizer::train(texts.iter(), vocab, &space)?;
    let mut cfg = llama_config(tk.vocab_size(), hidden, layers, heads, kv);
    cfg.bos_token_id = Some(tk.id(crate::tokenizer::BOS).into());
    cfg.eos_token_id = Some(tk.id(EOS).into());
    let seqs = pack(&tk, &texts, seq_len)?;
    let val_seqs = pack(&tk, &val_texts, seq_len)?;
    let pc = PretrainConfig {
        seq_len,
        batch_size: 16,
        steps,
        optim: OptimConfig {
            lr: 2e-3,
            weight_decay: 0.01,
            warmup_steps: steps / 20 + 1,
            min_lr_ratio: 0.05,
            grad_clip_norm: 1.0,
        },
    };
    let device = Device::flex();
    let train_device = device.clone().autodiff();
    let model = bevpilot_core::train::seeded(&train_device, seed, || CausalLm::new(&cfg, &train_device));
    let (model, losses) = pretrain(model, &tk, &seqs, &pc, &train_device, &mut |s, l| on_step(s, steps, l));
    let model = model.valid();
    let perplexity = perplexity(&model, &tk, &val_seqs, &device);
    crate::llm::save_dir(&model, &cfg, out)?;
    tk.save_dir(out)?;
    bevpilot_core::io::write_atomic(&out.join("pretrain.json"), &bevpilot_core::io::json_pretty(&pc))?;
    let seconds = start.elapsed().as_secs_f64();
    let tokens_seen = steps * pc.batch_size * seq_len;
    let metrics = BaseMetrics {
        parameters: model.num_params(),
        vocab_size: tk.vocab_size(),
        tokens_seen,
        train_sequences: seqs.len(),
        final_loss: losses.iter().rev().take(20).sum::<f64>() / losses.len().clamp(1, 20) as f64,
        perplexity,
        seconds,
        tokens_per_s: tokens_seen as f64 / seconds,
    };
    bevpilot_core::io::write_atomic(&out.join("metrics.json"), &bevpilot_core::io::json_pretty(&metrics))?;
    Ok(metrics)
}
