//! The CPU inference engine: the Llama / Qwen2 decoder over Int4 weights
//! from a GPTQ directory, or over the f32 weights of an HF directory (the
//! same engine, so the two compare), with a KV cache, a prefix cache for the
//! fixed system prompt (each decision prefills only the scene), and greedy
//! decoding constrained by the answer grammar. Int4 products take the
//! inputs as f32 (exact, `Engine::load`) or as int8 (W4A8,
//! `Engine::load_with(dir, Activations::Int8)`).
//!
//! `Engine::load(dir)?.decide(&prompt_ids)` -> (answer token ids, timings).
//! Nothing here uses burn: weights come from safetensors and the GPTQ layout
//! ([`bevpilot_core::gptq_format`]), the tokenizer, grammar and chat format
//! from sft-lora's burn-free modules.

pub mod attention;
pub mod kernels;
mod load;

use std::time::Instant;

use dataset_gen::sim::expert::Maneuver;
use sft_lora::grammar::Grammar;
use sft_lora::llm::LlmConfig;
use sft_lora::tokenizer::TextTokenizer;

pub use attention::Kv;
use kernels::{Activations, F32Matrix, Isa, Weight};

/// A linear layer: weight and optional bias.
type Linear = (Weight, Option<Vec<f32>>);

/// q, k and v: one product over their stacked weights when their inputs
/// are laid out alike (always for f32; for Int4 when they share the
/// act-order permutation and groups), else three.
enum Qkv {
    Fused(Linear),
    Split(Box<[Linear; 3]>),
}

/// gate and up, fused as q / k / v are.
enum GateUp {
    Fused(Linear),
    Split([Linear; 2]),
}

/// One decoder layer's weights.
struct Layer {
    attn_norm: Vec<f32>,
    mlp_norm: Vec<f32>,
    qkv: Qkv,
    o: Linear,
    gate_up: GateUp,
    down: Linear,
}

impl Layer {
    fn linears(&self) -> Vec<&Linear> {
        let mut v: Vec<&Linear> = match &self.qkv {
            Qkv::Fused(l) => vec![l],
            Qkv::Split(ls) => ls.iter().collect(),
        };
        v.push(&self.o);
        match &self.gate_up {
            GateUp::Fused(l) => v.push(l),
            GateUp::Split(ls) => v.extend(ls),
        }
        v.push(&self.down);
        v
    }
}

/// Where a decision's time went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    /// Prompt tokens fed (those after the cached prefix) and the seconds it took.
    pub prefill_tokens: usize,
    pub prefill_s: f64,
    /// Answer tokens fed one at a time, and their seconds (the tail the
    /// grammar forces is not fed: `Grammar::decode`).
    pub decode_tokens: usize,
    pub decode_s: f64,
}

impl Timings {
    pub fn total_s(&self) -> f64 {
        self.prefill_s + self.decode_s
    }
}

/// The decoder of one model directory, ready to decide: its weights in the
/// kernels' layouts, the rotary tables, the tokenizer and answer grammar,
/// the cached system prompt and its own thread pool.
pub struct Engine {
    /// The model's `config.json`.
    pub config: LlmConfig,
    /// The instruction set the kernels run (the best this CPU has).
    pub isa: Isa,
    /// Whether the decoder's linears are Int4 (a GPTQ directory) or f32.
    pub int4: bool,
    /// What the Int4 products multiply the codes with (f32 weights ignore it).
    pub act: Activations,
    embed: Vec<f32>,
    /// [vocab, hidden], k-major.
    head: F32Matrix,
    norm: Vec<f32>,
    layers: Vec<Layer>,
    cos: Vec<f32>,
    sin: Vec<f32>,
    /// The model's tokenizer, holding the chat and control tokens.
    pub tokenizer: TextTokenizer,
    grammar: Grammar,
    /// Token ids of the fixed prompt prefix and their cache.
    prefix: Option<(Vec<u32>, Kv)>,
    /// The engine's own threads: a decision runs on one of them and hands
    /// parts of its products to the others, so no work waits for the
    /// calling thread to wake up between products.
    pool: rayon::ThreadPool,
}

impl Engine {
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

    /// How the answer's speed token is read from the model's distribution.
    pub fn set_speed_decoding(&mut self, d: sft_lora::grammar::SpeedDecoding) {
        self.grammar.set_speed_decoding(d);
    }

    /// The factor on the speed change read out (`Grammar::set_speed_gain`).
    pub fn set_speed_gain(&mut self, gain: f64) {
        self.grammar.set_speed_gain(gain);
    }

    pub fn new_cache(&self) -> Kv {
        Kv::new(self.layers.len(), self.config.kv_heads(), self.config.head_dim())
    }

    /// Bytes of the decoder linears' weights as held in memory.
    pub fn linear_bytes(&self) -> usize {
        self.layers
            .iter()
            .flat_map(|l| l.linears())
            .map(|(w, _)| w.bytes())
            .sum()
    }

    /// Logits [vocab] after feeding `tokens` at the cache's next positions.
    pub fn forward(&self, tokens: &[u32], kv: &mut Kv) -> Vec<f32> {
        self.pool.install(|| self.forward_here(tokens, kv))
    }

    /// `forward` on the calling thread (inside the engine's pool).
    fn forward_here(&self, tokens: &[u32], kv: &mut Kv) -> Vec<f32> {
        let c = &self.config;
        let (d, t, p0) = (c.hidden_size, tokens.len(), kv.len);
        let h = c.num_attention_heads;
        kv.reserve(p0 + t);
        // Row ranges, one per thread when there are enough rows: every
        // step but attention works on its thread's own rows, so the
        // activations stay in that core's cache from layer to layer.
        let parts = if t >= PARALLEL_ROWS {
            self.pool.current_num_threads().min(t / kernels::TILE_ROWS).max(1)
        } else {
            1
        };
        let bounds: Vec<usize> = (0..=parts)
            .map(|p| {
                if p == parts {
                    t
                } else {
                    t * p / parts / kernels::TILE_ROWS * kernels::TILE_ROWS
                }
            })
            .collect();
        let mut xs: Vec<Vec<f32>> = self.each_part(&bounds, |_, r| {
            tokens[r]
                .iter()
                .flat_map(|&id| self.embed[id as usize * d..(id as usize + 1) * d].iter().copied())
                .collect()
        });
        for (l, layer) in self.layers.iter().enumerate() {
            let qkv = self.each_part(&bounds, |p, r| {
                self.attention_inputs(layer, &xs[p], r.len(), p0 + r.start)
            });
            let (q, k, v) = (
                concat(qkv.iter().map(|p| &p.0)),
                concat(qkv.iter().map(|p| &p.1)),
                concat(qkv.iter().map(|p| &p.2)),
            );
            kv.write(l, &k, &v, t);
            let o_in = attention::attention(self.isa, &q, kv, l, t, p0, h);
            let width = o_in.len() / t;
            xs = self.each_part(&bounds, |p, r| {
                let mut x = xs[p].clone();
                self.attention_output_and_mlp(layer, &mut x, &o_in[r.start * width..r.end * width], r.len());
                x
            });
        }
        kv.len += t;
        let x = xs.last().expect("one part at least");
        let last = rms_norm(self.isa, &x[x.len() - d..], &self.norm, c.rms_norm_eps as f32);
        let mut y = vec![0.0; self.head.n];
        kernels::matmul_kmajor(self.isa, &self.head.wt, self.head.n, d, &last, 1, &mut y);
        y
    }

    /// f(part, rows) for every part of `bounds`, each on its own thread of
    /// the pool (the same thread for the same part every time) with its
    /// products on that thread; results in part order.
    fn each_part<R: Send>(&self, bounds: &[usize], f: impl Fn(usize, std::ops::Range<usize>) -> R + Sync) -> Vec<R> {
        let parts = bounds.len() - 1;
        if parts == 1 {
            return vec![f(0, bounds[0]..bounds[1])];
        }
        self.pool
            .broadcast(|ctx| {
                let p = ctx.index();
                (p < parts).then(|| kernels::on_this_thread(|| f(p, bounds[p]..bounds[p + 1])))
            })
            .into_iter()
            .flatten()
            .collect()
    }

    /// q, k, v [t, ..] of rows x [t, hidden] at positions pos0.., RoPE applied.
    fn attention_inputs(&self, layer: &Layer, x: &[f32], t: usize, pos0: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let c = &self.config;
        let (h, nkv, hd) = (c.num_attention_heads, c.kv_heads(), c.head_dim());
        let a = rms_norm(self.isa, x, &layer.attn_norm, c.rms_norm_eps as f32);
        let (mut q, mut k, v) = match &layer.qkv {
            Qkv::Fused(qkv) => split3(&self.linear(qkv, &a, t), t, h * hd, nkv * hd),
            Qkv::Split(parts) => {
                let [qw, kw, vw] = parts.as_ref();
                (self.linear(qw, &a, t), self.linear(kw, &a, t), self.linear(vw, &a, t))
            }
        };
        self.rope(&mut q, t, h, pos0);
        self.rope(&mut k, t, nkv, pos0);
        (q, k, v)
    }

    /// x += o_proj(attention output); x += down(silu(gate) * up) of the
    /// normed x, on rows x [t, hidden].
    fn attention_output_and_mlp(&self, layer: &Layer, x: &mut [f32], o_in: &[f32], t: usize) {
        let o = self.linear(&layer.o, o_in, t);
        x.iter_mut().zip(&o).for_each(|(a, b)| *a += b);
        let m = rms_norm(self.isa, x, &layer.mlp_norm, self.config.rms_norm_eps as f32);
        let inter = layer.down.0.k();
        let mut act = vec![0.0f32; t * inter];
        match &layer.gate_up {
            GateUp::Fused(gu) => {
                let gu = self.linear(gu, &m, t);
                for (row, out) in gu.chunks(2 * inter).zip(act.chunks_mut(inter)) {
                    kernels::silu_mul(self.isa, &row[..inter], &row[inter..], out);
                }
            }
            GateUp::Split([gw, uw]) => {
                kernels::silu_mul(self.isa, &self.linear(gw, &m, t), &self.linear(uw, &m, t), &mut act)
            }
        }
        let down = self.linear(&layer.down, &act, t);
        x.iter_mut().zip(&down).for_each(|(a, b)| *a += b);
    }

    fn linear(&self, (w, bias): &Linear, x: &[f32], m: usize) -> Vec<f32> {
        let mut y = vec![0.0; m * w.n()];
        w.matmul(self.isa, self.act, x, m, &mut y);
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
    /// `sft_lora::chat::prompt_ids` builds it); the prefix cache serves its start.
    pub fn decide(&self, prompt: &[u32]) -> (Vec<u32>, Timings) {
        self.decide_excluding(&[], prompt)
    }

    /// `decide` with the `excluded` maneuvers ruled out.
    pub fn decide_excluding(&self, excluded: &[Maneuver], prompt: &[u32]) -> (Vec<u32>, Timings) {
        let start = self.grammar.start(excluded);
        self.pool.install(|| self.decide_here(start, prompt))
    }

    fn decide_here(&self, state: sft_lora::grammar::State, prompt: &[u32]) -> (Vec<u32>, Timings) {
        let t0 = Instant::now();
        let (mut kv, start) = match &self.prefix {
            Some((ids, kv)) if prompt.len() > ids.len() && prompt.starts_with(ids) => (
                kv.fork(prompt.len() - ids.len() + sft_lora::grammar::MAX_ANSWER),
                ids.len(),
            ),
            _ => (self.new_cache(), 0),
        };
        let logits = self.forward_here(&prompt[start..], &mut kv);
        let mut timings = Timings {
            prefill_tokens: prompt.len() - start,
            prefill_s: t0.elapsed().as_secs_f64(),
            ..Timings::default()
        };
        let t1 = Instant::now();
        let answer = self.grammar.decode_from(state, logits, |token| {
            timings.decode_tokens += 1;
            self.forward_here(&[token], &mut kv)
        });
        timings.decode_s = t1.elapsed().as_secs_f64();
        (answer, timings)
    }
}

/// x / sqrt(mean(x^2) + eps) * w, per row.
fn rms_norm(isa: Isa, x: &[f32], w: &[f32], eps: f32) -> Vec<f32> {
    let d = w.len();
    let mut out = vec![0.0f32; x.len()];
    for (row, o) in x.chunks(d).zip(out.chunks_mut(d)) {
        let ms = kernels::dot(isa, row, row) / d as f32;
        let r = (ms + eps).sqrt();
        o.iter_mut().zip(row).zip(w).for_each(|((o, v), g)| *o = v / r * g);
    }
    out
}

/// Prompts of at least this many tokens run split over the threads.
const PARALLEL_ROWS: usize = 16;

/// The parts one after another.
fn concat<'a>(parts: impl Iterator<Item = &'a Vec<f32>>) -> Vec<f32> {
    parts.flat_map(|p| p.iter().copied()).collect()
}

/// A fused q / k / v output [t, nq + 2 nk] split into its three parts.
fn split3(y: &[f32], t: usize, nq: usize, nk: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let w = nq + 2 * nk;
    let (mut q, mut k, mut v) = (
        Vec::with_capacity(t * nq),
        Vec::with_capacity(t * nk),
        Vec::with_capacity(t * nk),
    );
    for row in y.chunks(w) {
        q.extend_from_slice(&row[..nq]);
        k.extend_from_slice(&row[nq..nq + nk]);
        v.extend_from_slice(&row[nq + nk..]);
    }
    (q, k, v)
}
