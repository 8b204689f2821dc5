//! The CPU inference engine: the Llama / Qwen2 decoder over Int4 weights
//! from a GPTQ directory, or over the f32 weights of an HF directory (the
//! same engine, so the two compare), with a KV cache, a prefix cache for the
//! fixed system prompt (each decision prefills only the scene), and greedy
//! decoding constrained by the answer grammar.
//!
//! `Engine::load(dir)?.decide(&prompt_ids)` -> (answer token ids, timings).

pub mod bench;
pub mod kernels;

use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;

use burn::tensor::Device;
use rayon::prelude::*;
use sft_lora::control::ControlSpace;
use sft_lora::grammar::Grammar;
use sft_lora::llm::LlmConfig;
use sft_lora::tokenizer::TextTokenizer;

use crate::checkpoint::{PackedLinear, QuantizeConfig, QUANTIZE_CONFIG, WEIGHTS};
use crate::error::{file_err, io_at, Result};
use crate::pack::{unpack_qweight, unpack_qzeros};
use crate::tensors::Reader;
use kernels::{F32Matrix, Int4Matrix, Isa, Weight};

/// One decoder layer's weights.
struct Layer {
    attn_norm: Vec<f32>,
    mlp_norm: Vec<f32>,
    /// q, k, v, o, gate, up, down with their biases.
    linears: Vec<(Weight, Option<Vec<f32>>)>,
}

const NAMES: [(&str, &str); 7] = [
    ("self_attn", "q_proj"),
    ("self_attn", "k_proj"),
    ("self_attn", "v_proj"),
    ("self_attn", "o_proj"),
    ("mlp", "gate_proj"),
    ("mlp", "up_proj"),
    ("mlp", "down_proj"),
];

/// Cached keys and values, per layer [positions, kv_heads * head_dim].
#[derive(Debug, Clone, Default)]
pub struct Kv {
    k: Vec<Vec<f32>>,
    v: Vec<Vec<f32>>,
    pub len: usize,
}

/// Where a decision's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    pub prefill_tokens: usize,
    pub prefill_s: f64,
    pub decode_tokens: usize,
    pub decode_s: f64,
}

impl Timings {
    pub fn total_s(&self) -> f64 {
        self.prefill_s + self.decode_s
    }
}

pub struct Engine {
    pub config: LlmConfig,
    pub isa: Isa,
    pub int4: bool,
    embed: Vec<f32>,
    head: Option<Weight>,
    norm: Vec<f32>,
    layers: Vec<Layer>,
    cos: Vec<f32>,
    sin: Vec<f32>,
    pub tokenizer: TextTokenizer,
    grammar: Grammar,
    /// Token ids of the fixed prompt prefix and their cache.
    prefix: Option<(Vec<u32>, Kv)>,
}

/// f32 tensors by name, with shapes.
type Dense = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

fn take(d: &mut Dense, name: &str, path: &Path) -> Result<Vec<f32>> {
    d.remove(name)
        .map(|(_, v)| v)
        .ok_or_else(|| file_err(path, format!("tensor `{name}` is missing")))
}

impl Engine {
    /// Loads a GPTQ directory (Int4) or a plain HF model directory (f32).
    pub fn load(dir: &Path) -> Result<Self> {
        let tokenizer = TextTokenizer::load(&dir.join("tokenizer.json"), &ControlSpace::default())?;
        let config = LlmConfig::load(&dir.join("config.json"))?;
        let path = dir.join(WEIGHTS);
        let int4 = dir.join(QUANTIZE_CONFIG).exists();
        let (mut dense, mut linears) = if int4 {
            Self::read_int4(dir, &config)?
        } else {
            let (_, model) = sft_lora::llm::load_dir(dir, &Device::flex())?;
            let d: Dense = train_bev::weights::export_tensors(&model)
                .into_iter()
                .map(|(n, e)| (n, (e.shape, e.values)))
                .collect();
            (d, BTreeMap::new())
        };
        let mut layers = Vec::with_capacity(config.num_hidden_layers);
        for l in 0..config.num_hidden_layers {
            let mut lin = Vec::with_capacity(7);
            for (block, name) in NAMES {
                let p = format!("model.layers.{l}.{block}.{name}");
                let bias = dense.remove(&format!("{p}.bias")).map(|(_, v)| v);
                let w = match linears.remove(&p) {
                    Some(w) => w,
                    None => {
                        let (s, v) = dense
                            .remove(&format!("{p}.weight"))
                            .ok_or_else(|| file_err(&path, format!("tensor `{p}.weight` is missing")))?;
                        Weight::F32(F32Matrix::new(s[0], s[1], &v))
                    }
                };
                lin.push((w, bias));
            }
            layers.push(Layer {
                attn_norm: take(&mut dense, &format!("model.layers.{l}.input_layernorm.weight"), &path)?,
                mlp_norm: take(
                    &mut dense,
                    &format!("model.layers.{l}.post_attention_layernorm.weight"),
                    &path,
                )?,
                linears: lin,
            });
        }
        let embed = take(&mut dense, "model.embed_tokens.weight", &path)?;
        let norm = take(&mut dense, "model.norm.weight", &path)?;
        let head = dense
            .remove("lm_head.weight")
            .map(|(s, v)| Weight::F32(F32Matrix::new(s[0], s[1], &v)));
        let hd = config.head_dim();
        let (cos, sin) = rope(config.max_position_embeddings, hd, config.rope_base());
        let grammar = Grammar::new(&tokenizer, &ControlSpace::default())?;
        let mut e = Self {
            config,
            isa: Isa::detect(),
            int4,
            embed,
            head,
            norm,
            layers,
            cos,
            sin,
            tokenizer,
            grammar,
            prefix: None,
        };
        let mut prefix = sft_lora::sft::prompt_ids(&e.tokenizer, sft_lora::prompt::SYSTEM, "")?;
        prefix.pop(); // <|assistant|>: the scene comes first
        e.set_prefix(prefix);
        Ok(e)
    }

    fn read_int4(dir: &Path, config: &LlmConfig) -> Result<(Dense, BTreeMap<String, Weight>)> {
        let qpath = dir.join(QUANTIZE_CONFIG);
        let qc: QuantizeConfig =
            serde_json::from_slice(&std::fs::read(&qpath).map_err(io_at(&qpath))?).map_err(|e| file_err(&qpath, e))?;
        let path = dir.join(WEIGHTS);
        let bytes = std::fs::read(&path).map_err(io_at(&path))?;
        let r = Reader::new(&bytes, &path)?;
        let mut linears = BTreeMap::new();
        let mut dense = Dense::new();
        for prefix in crate::checkpoint::linear_prefixes(config) {
            let p = PackedLinear::read(&r, &prefix, qc.bits, qc.v1())?;
            if qc.bits != 4 || p.inp % 32 != 0 || (p.inp / p.groups) % 32 != 0 {
                return Err(file_err(
                    &path,
                    format!("`{prefix}`: the engine runs 4-bit weights with groups of a multiple of 32 columns"),
                ));
            }
            let codes = unpack_qweight(&p.qweight, p.out, p.inp, 4)?;
            let zeros = unpack_qzeros(&p.qzeros, p.out, p.groups, 4, p.v1)?;
            let scale: Vec<f32> = (0..p.out * p.groups)
                .map(|i| p.scales[(i % p.groups) * p.out + i / p.groups].to_f32())
                .collect();
            let zero: Vec<f32> = zeros.iter().map(|&z| z as f32).collect();
            let g_idx: Vec<u32> = p.g_idx.iter().map(|&g| g as u32).collect();
            linears.insert(
                prefix.clone(),
                Weight::Int4(Int4Matrix::new(p.out, p.inp, &codes, &scale, &zero, &g_idx)),
            );
            if let Some(b) = p.bias {
                dense.insert(format!("{prefix}.bias"), (vec![b.len()], b));
            }
        }
        for name in r.st.names() {
            if !linears.contains_key(crate::checkpoint::module_of(name)) && !name.ends_with(".bias") {
                dense.insert(name.to_string(), r.f32_any_rank(name)?);
            }
        }
        Ok((dense, linears))
    }

    /// Caches the keys and values of `ids`; a prompt that starts with them
    /// only prefills the rest.
    pub fn set_prefix(&mut self, ids: Vec<u32>) {
        let mut kv = self.new_cache();
        if !ids.is_empty() {
            self.forward(&ids, &mut kv);
        }
        self.prefix = Some((ids, kv));
    }

    pub fn clear_prefix(&mut self) {
        self.prefix = None;
    }

    pub fn new_cache(&self) -> Kv {
        Kv {
            k: vec![Vec::new(); self.layers.len()],
            v: vec![Vec::new(); self.layers.len()],
            len: 0,
        }
    }

    /// Bytes of the decoder linears' weights as held in memory.
    pub fn linear_bytes(&self) -> usize {
        self.layers
            .iter()
            .flat_map(|l| l.linears.iter())
            .map(|(w, _)| w.bytes())
            .sum()
    }

    /// Logits [vocab] after feeding `tokens` at the cache's next positions.
    pub fn forward(&self, tokens: &[u32], kv: &mut Kv) -> Vec<f32> {
        let c = &self.config;
        let (d, t, p0) = (c.hidden_size, tokens.len(), kv.len);
        let (h, nkv, hd) = (c.num_attention_heads, c.kv_heads(), c.head_dim());
        let eps = c.rms_norm_eps as f32;
        let mut x: Vec<f32> = tokens
            .iter()
            .flat_map(|&id| self.embed[id as usize * d..(id as usize + 1) * d].iter().copied())
            .collect();
        for (l, layer) in self.layers.iter().enumerate() {
            let a = rms_norm(&x, &layer.attn_norm, eps);
            let mut q = self.linear(&layer.linears[0], &a, t);
            let mut k = self.linear(&layer.linears[1], &a, t);
            let v = self.linear(&layer.linears[2], &a, t);
            self.rope(&mut q, t, h, p0);
            self.rope(&mut k, t, nkv, p0);
            kv.k[l].extend_from_slice(&k);
            kv.v[l].extend_from_slice(&v);
            let o_in = attention(self.isa, &q, &kv.k[l], &kv.v[l], t, p0, h, nkv, hd);
            let o = self.linear(&layer.linears[3], &o_in, t);
            x.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
            let m = rms_norm(&x, &layer.mlp_norm, eps);
            let g = self.linear(&layer.linears[4], &m, t);
            let u = self.linear(&layer.linears[5], &m, t);
            let act: Vec<f32> = g.iter().zip(&u).map(|(&g, &u)| g / (1.0 + (-g).exp()) * u).collect();
            let down = self.linear(&layer.linears[6], &act, t);
            x.iter_mut().zip(&down).for_each(|(a, b)| *a += b);
        }
        kv.len += t;
        let last = rms_norm(&x[(t - 1) * d..], &self.norm, eps);
        match &self.head {
            Some(w) => {
                let mut y = vec![0.0; w.n()];
                w.matmul(self.isa, &last, 1, &mut y);
                y
            }
            None => {
                let v = self.embed.len() / d;
                let mut y = vec![0.0; v];
                kernels::matmul_f32(self.isa, &self.embed, v, d, &last, 1, &mut y);
                y
            }
        }
    }

    fn linear(&self, (w, bias): &(Weight, Option<Vec<f32>>), x: &[f32], m: usize) -> Vec<f32> {
        let mut y = vec![0.0; m * w.n()];
        w.matmul(self.isa, x, m, &mut y);
        if let Some(b) = bias {
            for row in y.chunks_mut(w.n()) {
                row.iter_mut().zip(b).for_each(|(a, b)| *a += b);
            }
        }
        y
    }

    /// HF rotate-half RoPE on x [t, heads * head_dim] at positions p0..p0+t.
    fn rope(&self, x: &mut [f32], t: usize, heads: usize, p0: usize) {
        let hd = self.config.head_dim();
        let half = hd / 2;
        for i in 0..t {
            let (cos, sin) = (&self.cos[(p0 + i) * half..], &self.sin[(p0 + i) * half..]);
            for hh in 0..heads {
                let v = &mut x[(i * heads + hh) * hd..(i * heads + hh + 1) * hd];
                for j in 0..half {
                    let (a, b) = (v[j], v[j + half]);
                    v[j] = a * cos[j] - b * sin[j];
                    v[j + half] = b * cos[j] + a * sin[j];
                }
            }
        }
    }

    /// Greedy constrained decoding of the answer to `prompt` (as
    /// `sft::prompt_ids` builds it); the prefix cache serves its start.
    pub fn decide(&self, prompt: &[u32]) -> (Vec<u32>, Timings) {
        let t0 = Instant::now();
        let (mut kv, start) = match &self.prefix {
            Some((ids, kv)) if prompt.len() > ids.len() && prompt.starts_with(ids) => (kv.clone(), ids.len()),
            _ => (self.new_cache(), 0),
        };
        let logits = self.forward(&prompt[start..], &mut kv);
        let mut timings = Timings {
            prefill_tokens: prompt.len() - start,
            prefill_s: t0.elapsed().as_secs_f64(),
            ..Timings::default()
        };
        let t1 = Instant::now();
        let answer = self.grammar.decode(logits, |token| {
            timings.decode_tokens += 1;
            self.forward(&[token], &mut kv)
        });
        timings.decode_s = t1.elapsed().as_secs_f64();
        (answer, timings)
    }
}

/// cos and sin [positions, head_dim / 2], computed as the burn decoder does.
fn rope(positions: usize, hd: usize, base: f64) -> (Vec<f32>, Vec<f32>) {
    let half = hd / 2;
    let inv = sft_lora::llm::model::inv_freq(hd, base);
    let mut cos = Vec::with_capacity(positions * half);
    let mut sin = Vec::with_capacity(positions * half);
    for p in 0..positions {
        for f in &inv {
            let a = p as f32 * f;
            cos.push(a.cos());
            sin.push(a.sin());
        }
    }
    (cos, sin)
}

/// x / sqrt(mean(x^2) + eps) * w, per row.
fn rms_norm(x: &[f32], w: &[f32], eps: f32) -> Vec<f32> {
    let d = w.len();
    x.chunks(d)
        .flat_map(|row| {
            let ms = row.iter().map(|v| v * v).sum::<f32>() / d as f32;
            let r = (ms + eps).sqrt();
            row.iter().zip(w).map(move |(v, g)| v / r * g)
        })
        .collect()
}

/// Causal grouped-query attention of t new queries [t, h * hd] over the
/// cached keys / values [T, kv * hd] (T = p0 + t); returns [t, h * hd].
/// Per head: S = Q K^T / sqrt(hd) with the matrix kernel, the causal mask
/// and a softmax per row, then O = P V with the kernel again.
#[allow(clippy::too_many_arguments)]
pub fn attention(
    isa: Isa,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    t: usize,
    p0: usize,
    h: usize,
    nkv: usize,
    hd: usize,
) -> Vec<f32> {
    let rep = h / nkv;
    let total = p0 + t;
    if t * total * hd * h < 1 << 18 {
        return attention_direct(q, k, v, t, p0, h, nkv, hd);
    }
    let scale = 1.0 / (hd as f32).sqrt();
    // Positions padded to a multiple of 32 so the broadcast kernel has no tail.
    let tp = total.div_ceil(32) * 32;
    // Each key/value head's keys transposed [hd, T'] and values [T', hd], zero padded.
    let heads_kt: Vec<Vec<f32>> = (0..nkv)
        .map(|g| {
            let mut kt = vec![0.0f32; hd * tp];
            for j in 0..total {
                for c in 0..hd {
                    kt[c * tp + j] = k[(j * nkv + g) * hd + c] * scale;
                }
            }
            kt
        })
        .collect();
    let heads_v: Vec<Vec<f32>> = (0..nkv)
        .map(|g| {
            let mut vh = vec![0.0f32; tp * hd];
            for j in 0..total {
                vh[j * hd..(j + 1) * hd].copy_from_slice(&v[(j * nkv + g) * hd..(j * nkv + g + 1) * hd]);
            }
            vh
        })
        .collect();
    let head = |hh: usize| {
        let g = hh / rep;
        let qh: Vec<f32> = (0..t)
            .flat_map(|i| q[(i * h + hh) * hd..(i * h + hh + 1) * hd].iter().copied())
            .collect();
        let mut s = vec![0.0f32; t * tp];
        kernels::matmul_kmajor(isa, &heads_kt[g], tp, hd, &qh, t, &mut s); // [t, T'], scaled
        for (i, row) in s.chunks_mut(tp).enumerate() {
            let seen = p0 + i + 1;
            let max = row[..seen].iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
            row[..seen].iter_mut().for_each(|x| *x -= max);
            let sum = kernels::exp_in_place(isa, &mut row[..seen]);
            let inv = 1.0 / sum;
            row[..seen].iter_mut().for_each(|x| *x *= inv);
            row[seen..].iter_mut().for_each(|x| *x = 0.0);
        }
        let mut o = vec![0.0f32; t * hd];
        kernels::matmul_kmajor(isa, &heads_v[g], hd, tp, &s, t, &mut o); // [t, hd]
        o
    };
    let per_head: Vec<Vec<f32>> = (0..h).into_par_iter().map(head).collect();
    interleave(&per_head, t, h, hd)
}

/// Per-head outputs [t, hd] into [t, h * hd].
fn interleave(per_head: &[Vec<f32>], t: usize, h: usize, hd: usize) -> Vec<f32> {
    let mut out = vec![0.0f32; t * h * hd];
    for (hh, o) in per_head.iter().enumerate() {
        for i in 0..t {
            out[(i * h + hh) * hd..(i * h + hh + 1) * hd].copy_from_slice(&o[i * hd..(i + 1) * hd]);
        }
    }
    out
}

/// The same attention with plain loops over the cache, no copies: cheaper
/// for a token or a few (decoding).
#[allow(clippy::too_many_arguments)]
fn attention_direct(q: &[f32], k: &[f32], v: &[f32], t: usize, p0: usize, h: usize, nkv: usize, hd: usize) -> Vec<f32> {
    let rep = h / nkv;
    let scale = 1.0 / (hd as f32).sqrt();
    let mut scores = Vec::with_capacity(p0 + t);
    let per_head: Vec<Vec<f32>> = (0..h)
        .map(|hh| {
            let g = hh / rep;
            let mut out = vec![0.0f32; t * hd];
            for i in 0..t {
                let qi = &q[(i * h + hh) * hd..(i * h + hh + 1) * hd];
                scores.clear();
                scores.extend(
                    (0..=p0 + i).map(|j| kernels::dot(qi, &k[(j * nkv + g) * hd..(j * nkv + g + 1) * hd]) * scale),
                );
                let max = scores.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                let mut sum = 0.0;
                for s in scores.iter_mut() {
                    *s = (*s - max).exp();
                    sum += *s;
                }
                let o = &mut out[i * hd..(i + 1) * hd];
                for (j, &p) in scores.iter().enumerate() {
                    let w = p / sum;
                    o.iter_mut()
                        .zip(&v[(j * nkv + g) * hd..(j * nkv + g + 1) * hd])
                        .for_each(|(a, b)| *a += w * b);
                }
            }
            out
        })
        .collect();
    interleave(&per_head, t, h, hd)
}
