//! Loading: a GPTQ directory (Int4, repacked into the kernels' layout) or a
//! plain HF directory (f32, read from its safetensors) into the engine, q /
//! k / v and gate / up fused where their layouts allow.

use std::collections::BTreeMap;
use std::path::Path;

use bevpilot_core::error::{file_err, IoContext};
use bevpilot_core::gptq_format::{
    linear_prefixes, module_of, unpack_qweight, unpack_qzeros, PackedLinear, QuantizeConfig, QUANTIZE_CONFIG, WEIGHTS,
};
use bevpilot_core::tensors::Reader;
use sft_lora::grammar::Grammar;
use sft_lora::llm::LlmConfig;
use sft_lora::tokenizer::TextTokenizer;

use super::kernels::{Activations, F32Matrix, Int4Matrix, Isa, Weight};
use super::{Engine, GateUp, Layer, Linear, Qkv};
use crate::error::{Error, Result};

const NAMES: [(&str, &str); 7] = [
    ("self_attn", "q_proj"),
    ("self_attn", "k_proj"),
    ("self_attn", "v_proj"),
    ("self_attn", "o_proj"),
    ("mlp", "gate_proj"),
    ("mlp", "up_proj"),
    ("mlp", "down_proj"),
];

/// A linear's weight as read, before the engine's layout.
enum Raw {
    F32 {
        n: usize,
        k: usize,
        w: Vec<f32>,
    },
    Int4 {
        n: usize,
        k: usize,
        codes: Vec<u32>,
        scale: Vec<f32>,
        zero: Vec<f32>,
        g_idx: Vec<u32>,
    },
}

impl Raw {
    fn n(&self) -> usize {
        match self {
            Raw::F32 { n, .. } | Raw::Int4 { n, .. } => *n,
        }
    }

    fn into_weight(self) -> Weight {
        match self {
            Raw::F32 { n, k, w } => Weight::F32(F32Matrix::new(n, k, &w)),
            Raw::Int4 {
                n,
                k,
                codes,
                scale,
                zero,
                g_idx,
            } => Weight::Int4(Int4Matrix::new(n, k, &codes, &scale, &zero, &g_idx)),
        }
    }
}

/// One linear as read: its weight and optional bias.
type Part = (Raw, Option<Vec<f32>>);

/// Whether linears that read the same input can be stacked into one
/// product: all f32, or all Int4 with the same act-order and groups.
fn fusable(parts: &[Part]) -> bool {
    parts.windows(2).all(|p| match (&p[0].0, &p[1].0) {
        (Raw::F32 { k: a, .. }, Raw::F32 { k: b, .. }) => a == b,
        (
            Raw::Int4 {
                k: a,
                g_idx: ga,
                scale: sa,
                n: na,
                ..
            },
            Raw::Int4 {
                k: b,
                g_idx: gb,
                scale: sb,
                n: nb,
                ..
            },
        ) => a == b && ga == gb && sa.len() / na == sb.len() / nb,
        _ => false,
    })
}

/// The linears (checked [`fusable`]) stacked into one: their outputs side by side.
fn fused(parts: Vec<Part>) -> Linear {
    let bias = parts.iter().any(|(_, b)| b.is_some()).then(|| {
        parts
            .iter()
            .flat_map(|(r, b)| b.clone().unwrap_or_else(|| vec![0.0; r.n()]))
            .collect::<Vec<f32>>()
    });
    let n: usize = parts.iter().map(|(r, _)| r.n()).sum();
    let mut it = parts.into_iter().map(|(r, _)| r);
    let first = it.next().expect("two parts or more");
    let fused = it.fold(first, |acc, r| match (acc, r) {
        (Raw::F32 { k, mut w, .. }, Raw::F32 { w: w2, .. }) => {
            w.extend(w2);
            Raw::F32 { n, k, w }
        }
        (
            Raw::Int4 {
                k,
                mut codes,
                mut scale,
                mut zero,
                g_idx,
                ..
            },
            Raw::Int4 {
                codes: c2,
                scale: s2,
                zero: z2,
                ..
            },
        ) => {
            codes.extend(c2);
            scale.extend(s2);
            zero.extend(z2);
            Raw::Int4 {
                n,
                k,
                codes,
                scale,
                zero,
                g_idx,
            }
        }
        (a, _) => a, // not reached: `fusable` checked that the kinds agree
    });
    (fused.into_weight(), bias)
}

fn linear((raw, bias): Part) -> Linear {
    (raw.into_weight(), bias)
}

/// f32 tensors by name, with shapes.
type Dense = BTreeMap<String, (Vec<usize>, Vec<f32>)>;

fn take(d: &mut Dense, name: &str, path: &Path) -> Result<Vec<f32>> {
    d.remove(name)
        .map(|(_, v)| v)
        .ok_or_else(|| file_err(path, format!("tensor `{name}` is missing")).into())
}

impl Engine {
    /// Loads a GPTQ directory (Int4, exact f32 activations) or a plain HF
    /// model directory (f32).
    pub fn load(dir: &Path) -> Result<Self> {
        Self::load_with(dir, Activations::F32)
    }

    /// Loads as `load` does, with the Int4 products' inputs as `act` says.
    pub fn load_with(dir: &Path, act: Activations) -> Result<Self> {
        Self::load_opts(dir, act, 0)
    }

    /// Loads as `load_with` does, on a pool of `threads` (0: one per core).
    pub fn load_opts(dir: &Path, act: Activations, threads: usize) -> Result<Self> {
        let tokenizer = TextTokenizer::from_dir(dir)?;
        let config = LlmConfig::load(&dir.join("config.json"))?;
        let path = dir.join(WEIGHTS);
        let int4 = dir.join(QUANTIZE_CONFIG).exists();
        let (mut dense, mut linears) = if int4 {
            Self::read_int4(dir, &config)?
        } else {
            (read_f32(dir)?, BTreeMap::new())
        };
        let mut layers = Vec::with_capacity(config.num_hidden_layers);
        for l in 0..config.num_hidden_layers {
            let mut lin = Vec::with_capacity(7);
            for (block, name) in NAMES {
                let p = format!("model.layers.{l}.{block}.{name}");
                let bias = dense.remove(&format!("{p}.bias")).map(|(_, v)| v);
                let raw = match linears.remove(&p) {
                    Some(w) => w,
                    None => {
                        let (s, w) = dense
                            .remove(&format!("{p}.weight"))
                            .ok_or_else(|| file_err(&path, format!("tensor `{p}.weight` is missing")))?;
                        Raw::F32 { n: s[0], k: s[1], w }
                    }
                };
                lin.push((raw, bias));
            }
            let [q, k, v, o, gate, up, down]: [Part; 7] = lin.try_into().ok().expect("seven linears per layer");
            let qkv = match [q, k, v] {
                parts if fusable(&parts) => Qkv::Fused(fused(parts.into())),
                parts => Qkv::Split(Box::new(parts.map(linear))),
            };
            let gate_up = match [gate, up] {
                parts if fusable(&parts) => GateUp::Fused(fused(parts.into())),
                parts => GateUp::Split(parts.map(linear)),
            };
            let (o, down) = (linear(o), linear(down));
            layers.push(Layer {
                attn_norm: take(&mut dense, &format!("model.layers.{l}.input_layernorm.weight"), &path)?,
                mlp_norm: take(
                    &mut dense,
                    &format!("model.layers.{l}.post_attention_layernorm.weight"),
                    &path,
                )?,
                qkv,
                o,
                gate_up,
                down,
            });
        }
        let embed = take(&mut dense, "model.embed_tokens.weight", &path)?;
        let norm = take(&mut dense, "model.norm.weight", &path)?;
        // The output head k-major for the broadcast kernel: lm_head, or a
        // transposed copy of the tied embedding.
        let head = match dense.remove("lm_head.weight") {
            Some((s, v)) => F32Matrix::new(s[0], s[1], &v),
            None => F32Matrix::new(embed.len() / config.hidden_size, config.hidden_size, &embed),
        };
        let hd = config.head_dim();
        let (cos, sin) = rope(config.max_position_embeddings, hd, config.rope_base());
        let grammar = Grammar::new(&tokenizer)?;
        let mut e = Self {
            config,
            isa: Isa::detect(),
            int4,
            act,
            embed,
            head,
            norm,
            layers,
            cos,
            sin,
            tokenizer,
            grammar,
            prefix: None,
            pool: rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .thread_name(|i| format!("engine-{i}"))
                .build()
                .map_err(|e| Error::Invalid(format!("cannot start the engine's threads: {e}")))?,
        };
        let mut prefix = sft_lora::chat::prompt_ids(&e.tokenizer, sft_lora::prompt::SYSTEM, "")?;
        prefix.pop(); // <|assistant|>: the scene comes first
        e.set_prefix(prefix);
        Ok(e)
    }

    fn read_int4(dir: &Path, config: &LlmConfig) -> Result<(Dense, BTreeMap<String, Raw>)> {
        let qc = QuantizeConfig::load(dir)?;
        let path = dir.join(WEIGHTS);
        let bytes = std::fs::read(&path).at(&path)?;
        let r = Reader::new(&bytes, &path)?;
        let mut linears = BTreeMap::new();
        let mut dense = Dense::new();
        for prefix in linear_prefixes(config.num_hidden_layers) {
            let p = PackedLinear::read(&r, &prefix, qc.bits, qc.v1())?;
            if qc.bits != 4 || p.inp % 32 != 0 || (p.inp / p.groups) % 32 != 0 {
                return Err(file_err(
                    &path,
                    format!("`{prefix}`: the engine runs 4-bit weights with groups of a multiple of 32 columns"),
                )
                .into());
            }
            let codes = unpack_qweight(&p.qweight, p.out, p.inp, 4)?;
            let zeros = unpack_qzeros(&p.qzeros, p.out, p.groups, 4, p.v1)?;
            let scale: Vec<f32> = (0..p.out * p.groups)
                .map(|i| p.scales[(i % p.groups) * p.out + i / p.groups].to_f32())
                .collect();
            let raw = Raw::Int4 {
                n: p.out,
                k: p.inp,
                codes,
                scale,
                zero: zeros.iter().map(|&z| z as f32).collect(),
                g_idx: p.g_idx.iter().map(|&g| g as u32).collect(),
            };
            linears.insert(prefix.clone(), raw);
            if let Some(b) = p.bias {
                dense.insert(format!("{prefix}.bias"), (vec![b.len()], b));
            }
        }
        for name in r.st.names() {
            if !linears.contains_key(module_of(name)) && !name.ends_with(".bias") {
                dense.insert(name.to_string(), r.f32_any_rank(name)?);
            }
        }
        Ok((dense, linears))
    }
}

/// Every tensor of an HF model directory's safetensors (one file or the
/// shards its index names), by HF name, in f32; non-finite values refused.
fn read_f32(dir: &Path) -> Result<Dense> {
    let mut dense = Dense::new();
    for path in sft_lora::llm::files::weight_files(dir)? {
        let bytes = std::fs::read(&path).at(&path)?;
        let r = Reader::new(&bytes, &path)?;
        for name in r.names() {
            dense.insert(name.to_string(), r.f32_any_rank(name)?);
        }
    }
    Ok(dense)
}

/// cos and sin [positions, head_dim / 2], computed as sft-lora's decoder does.
fn rope(positions: usize, hd: usize, base: f64) -> (Vec<f32>, Vec<f32>) {
    let half = hd / 2;
    let inv = sft_lora::llm::config::inv_freq(hd, base);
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
