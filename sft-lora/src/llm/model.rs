//! Llama / Qwen2 decoder-only transformer (the architecture of HF
//! `LlamaForCausalLM` and `Qwen2ForCausalLM`). Field names are the Hugging
//! Face tensor names, so `model.layers.0.self_attn.q_proj.weight` loads into
//! `model.layers[0].self_attn.q_proj.weight`.
//!
//! Per layer:  h = x + Attn(RMSNorm(x));  out = h + MLP(RMSNorm(h))
//! Attention: grouped-query (each of the n_kv key/value heads serves
//! n_heads / n_kv query heads), RoPE in HF's rotate-half layout, causal mask.
//! MLP: SwiGLU, down(silu(gate(x)) * up(x)).

use burn::module::{Module, Param};
use burn::nn::Initializer;

use crate::lora::{LoraConfig, LoraLinear, TokenAdapter};
use burn::tensor::activation::{silu, softmax};
use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

use super::config::LlmConfig;

/// RMSNorm: x / sqrt(mean(x^2) + eps) * weight.
#[derive(Module, Debug)]
pub struct RmsNorm {
    pub weight: Param<Tensor<1>>,
    pub eps: f64,
}

impl RmsNorm {
    pub fn new(d: usize, eps: f64, device: &Device) -> Self {
        Self {
            weight: Initializer::Ones.init([d], device),
            eps,
        }
    }

    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let rms = x.clone().powi_scalar(2).mean_dim(D - 1).add_scalar(self.eps).sqrt(); // [.., 1]
        x / rms * self.weight.val().unsqueeze::<D>()
    }
}

/// The token embedding table [V, d], with optional trainable rows.
#[derive(Module, Debug)]
pub struct TokenEmbedding {
    pub weight: Param<Tensor<2>>,
    pub token_adapter: Option<TokenAdapter>,
}

impl TokenEmbedding {
    fn new(vocab: usize, d: usize, device: &Device) -> Self {
        Self {
            weight: Initializer::Normal { mean: 0.0, std: 0.02 }.init([vocab, d], device),
            token_adapter: None,
        }
    }

    /// The effective table [V, d].
    pub fn table(&self) -> Tensor<2> {
        match &self.token_adapter {
            Some(a) => a.apply(self.weight.val()),
            None => self.weight.val(),
        }
    }

    /// tokens [b, t] -> [b, t, d]
    pub fn forward(&self, tokens: Tensor<2, Int>) -> Tensor<3> {
        burn::tensor::module::embedding(self.table(), tokens)
    }
}

/// An untied output projection; `weight` is stored [d, V] like burn's
/// `Linear` (exported [V, d]), with optional trainable rows.
#[derive(Module, Debug)]
pub struct LmHead {
    pub weight: Param<Tensor<2>>,
    pub token_adapter: Option<TokenAdapter>,
}

impl LmHead {
    /// The effective output table [V, d].
    pub fn table(&self) -> Tensor<2> {
        let t = self.weight.val().transpose();
        match &self.token_adapter {
            Some(a) => a.apply(t),
            None => t,
        }
    }
}

pub use super::config::inv_freq;

/// cos and sin tables [t, head_dim] for positions start..start+t, laid out as
/// HF does: the frequencies repeated twice, cat(freqs, freqs).
pub fn rope_tables(start: usize, t: usize, head_dim: usize, base: f64, device: &Device) -> (Tensor<2>, Tensor<2>) {
    let inv = inv_freq(head_dim, base);
    let mut cos = Vec::with_capacity(t * head_dim);
    let mut sin = Vec::with_capacity(t * head_dim);
    for p in start..start + t {
        for _ in 0..2 {
            for f in &inv {
                let a = p as f32 * f;
                cos.push(a.cos());
                sin.push(a.sin());
            }
        }
    }
    let shape = [t, head_dim];
    (
        Tensor::from_data(TensorData::new(cos, shape), device),
        Tensor::from_data(TensorData::new(sin, shape), device),
    )
}

/// x * cos + rotate_half(x) * sin with rotate_half(x) = cat(-x2, x1).
fn apply_rope(x: Tensor<4>, cos: &Tensor<2>, sin: &Tensor<2>) -> Tensor<4> {
    let [_, _, _, hd] = x.dims();
    let x1 = x.clone().narrow(3, 0, hd / 2);
    let x2 = x.clone().narrow(3, hd / 2, hd / 2);
    let rotated = Tensor::cat(vec![x2.neg(), x1], 3);
    x * cos.clone().unsqueeze::<4>() + rotated * sin.clone().unsqueeze::<4>()
}

/// [b, n_kv, t, hd] -> [b, n_kv * rep, t, hd], each key/value head repeated for its query heads.
fn repeat_kv(x: Tensor<4>, rep: usize) -> Tensor<4> {
    if rep == 1 {
        return x;
    }
    let [b, kv, t, hd] = x.dims();
    x.unsqueeze_dim::<5>(2)
        .expand([b, kv, rep, t, hd])
        .reshape([b, kv * rep, t, hd])
}

/// One layer's cached keys and values [b, n_kv, T, hd].
type LayerCache = Option<(Tensor<4>, Tensor<4>)>;

/// What every layer of one forward pass shares: the RoPE tables of the new
/// positions and the causal mask [t, T] (true where a query may not see a key).
struct Positions {
    cos: Tensor<2>,
    sin: Tensor<2>,
    mask: Tensor<2, Bool>,
}

/// Keys and values of the positions seen so far, per layer (after RoPE,
/// before the head repetition).
#[derive(Debug, Clone, Default)]
pub struct KvCache {
    layers: Vec<LayerCache>,
    /// Positions held.
    pub len: usize,
}

impl KvCache {
    pub fn new() -> Self {
        Self::default()
    }
}

#[derive(Module, Debug)]
pub struct Attention {
    pub q_proj: LoraLinear,
    pub k_proj: LoraLinear,
    pub v_proj: LoraLinear,
    pub o_proj: LoraLinear,
    pub n_heads: usize,
    pub n_kv: usize,
    pub head_dim: usize,
}

impl Attention {
    fn new(cfg: &LlmConfig, device: &Device) -> Self {
        let (d, hd) = (cfg.hidden_size, cfg.head_dim());
        let (h, kv) = (cfg.num_attention_heads, cfg.kv_heads());
        let lin = |i: usize, o: usize, bias: bool| LoraLinear::new(i, o, bias, device);
        Self {
            q_proj: lin(d, h * hd, cfg.qkv_bias()),
            k_proj: lin(d, kv * hd, cfg.qkv_bias()),
            v_proj: lin(d, kv * hd, cfg.qkv_bias()),
            o_proj: lin(h * hd, d, cfg.o_bias()),
            n_heads: h,
            n_kv: kv,
            head_dim: hd,
        }
    }

    /// x: [b, t, d] -> [b, t, d]
    /// The attention output before `o_proj`: [b, t, d] -> [b, t, h*hd]
    fn attend(&self, x: Tensor<3>, pos: &Positions, cache: Option<&mut LayerCache>) -> Tensor<3> {
        let [b, t, _] = x.dims();
        let (h, kv, hd) = (self.n_heads, self.n_kv, self.head_dim);
        let q = self.q_proj.forward(x.clone()).reshape([b, t, h, hd]).swap_dims(1, 2); // [b, h, t, hd]
        let k = self.k_proj.forward(x.clone()).reshape([b, t, kv, hd]).swap_dims(1, 2); // [b, kv, t, hd]
        let v = self.v_proj.forward(x).reshape([b, t, kv, hd]).swap_dims(1, 2); // [b, kv, t, hd]
        let q = apply_rope(q, &pos.cos, &pos.sin);
        let mut k = apply_rope(k, &pos.cos, &pos.sin);
        let mut v = v;
        if let Some(slot) = cache {
            if let Some((pk, pv)) = slot.take() {
                k = Tensor::cat(vec![pk, k], 2); // [b, kv, T, hd]
                v = Tensor::cat(vec![pv, v], 2);
            }
            *slot = Some((k.clone(), v.clone()));
        }
        let total = k.dims()[2];
        let k = repeat_kv(k, h / kv); // [b, h, T, hd]
        let v = repeat_kv(v, h / kv);
        let scores = q.matmul(k.swap_dims(2, 3)).div_scalar((hd as f64).sqrt()); // [b, h, t, T]
        let mask = pos.mask.clone().unsqueeze::<4>().expand([b, h, t, total]);
        let probs = softmax(scores.mask_fill(mask, f32::NEG_INFINITY), 3);
        probs.matmul(v).swap_dims(1, 2).reshape([b, t, h * hd]) // [b, t, h*hd]
    }
}

#[derive(Module, Debug)]
pub struct Mlp {
    pub gate_proj: LoraLinear,
    pub up_proj: LoraLinear,
    pub down_proj: LoraLinear,
}

impl Mlp {
    fn new(cfg: &LlmConfig, device: &Device) -> Self {
        let lin = |i: usize, o: usize| LoraLinear::new(i, o, false, device);
        let (d, f) = (cfg.hidden_size, cfg.intermediate_size);
        Self {
            gate_proj: lin(d, f),
            up_proj: lin(d, f),
            down_proj: lin(f, d),
        }
    }

    /// silu(gate(x)) * up(x): the input of `down_proj`, [b, t, d] -> [b, t, f]
    fn inner(&self, x: Tensor<3>) -> Tensor<3> {
        silu(self.gate_proj.forward(x.clone())) * self.up_proj.forward(x)
    }
}

#[derive(Module, Debug)]
pub struct DecoderLayer {
    pub self_attn: Attention,
    pub mlp: Mlp,
    pub input_layernorm: RmsNorm,
    pub post_attention_layernorm: RmsNorm,
}

#[derive(Module, Debug)]
pub struct Decoder {
    pub embed_tokens: TokenEmbedding,
    pub layers: Vec<DecoderLayer>,
    pub norm: RmsNorm,
}

/// The causal LM: decoder plus `lm_head` (None: tied to the embedding).
#[derive(Module, Debug)]
pub struct CausalLm {
    pub model: Decoder,
    pub lm_head: Option<LmHead>,
    pub rope_base: f64,
}

/// Hidden states a forward pass produces, for parity checks and heads.
#[derive(Debug, Clone)]
pub struct Hidden {
    /// Embedding output [b, t, d].
    pub embedded: Tensor<3>,
    /// After the final norm [b, t, d].
    pub last: Tensor<3>,
}

/// Causal mask [t, T] for queries at positions start..start+t over keys 0..T
/// (T = start + t): true where the key lies in the future.
fn causal_mask(start: usize, t: usize, device: &Device) -> Tensor<2, Bool> {
    let total = start + t;
    let v: Vec<bool> = (0..t).flat_map(|q| (0..total).map(move |k| k > start + q)).collect();
    Tensor::from_data(TensorData::new(v, [t, total]), device)
}

impl CausalLm {
    /// A freshly initialised model (N(0, 0.02) weights, unit norms).
    pub fn new(cfg: &LlmConfig, device: &Device) -> Self {
        let d = cfg.hidden_size;
        let layers = (0..cfg.num_hidden_layers)
            .map(|_| DecoderLayer {
                self_attn: Attention::new(cfg, device),
                mlp: Mlp::new(cfg, device),
                input_layernorm: RmsNorm::new(d, cfg.rms_norm_eps, device),
                post_attention_layernorm: RmsNorm::new(d, cfg.rms_norm_eps, device),
            })
            .collect();
        let lm_head = (!cfg.tie_word_embeddings).then(|| LmHead {
            weight: Initializer::Normal { mean: 0.0, std: 0.02 }.init([d, cfg.vocab_size], device),
            token_adapter: None,
        });
        Self {
            model: Decoder {
                embed_tokens: TokenEmbedding::new(cfg.vocab_size, d, device),
                layers,
                norm: RmsNorm::new(d, cfg.rms_norm_eps, device),
            },
            lm_head,
            rope_base: cfg.rope_base(),
        }
    }

    /// Rebuilds every layer's seven projections with `f(projection, HF name)`.
    fn map_projections(mut self, f: impl Fn(LoraLinear, &str) -> LoraLinear) -> Self {
        self.model.layers = self
            .model
            .layers
            .into_iter()
            .map(|l| DecoderLayer {
                self_attn: Attention {
                    q_proj: f(l.self_attn.q_proj, "q_proj"),
                    k_proj: f(l.self_attn.k_proj, "k_proj"),
                    v_proj: f(l.self_attn.v_proj, "v_proj"),
                    o_proj: f(l.self_attn.o_proj, "o_proj"),
                    ..l.self_attn
                },
                mlp: Mlp {
                    gate_proj: f(l.mlp.gate_proj, "gate_proj"),
                    up_proj: f(l.mlp.up_proj, "up_proj"),
                    down_proj: f(l.mlp.down_proj, "down_proj"),
                },
                ..l
            })
            .collect();
        self
    }

    /// Adds LoRA adapters to the targeted projections of every layer and
    /// freezes the rest of the model.
    pub fn with_lora(self, lora: &LoraConfig, device: &Device) -> Self {
        self.no_grad().map_projections(|p, name| {
            if lora.targets(name) {
                p.with_adapter(lora.r, lora.lora_alpha, lora.lora_dropout, device)
            } else {
                p
            }
        })
    }

    /// Makes the embedding rows `first..first + n` (and the same rows of an
    /// untied `lm_head`) trainable through zero-initialised deltas.
    pub fn with_trainable_tokens(mut self, first: usize, n: usize, device: &Device) -> Self {
        let d = self.model.norm.weight.shape().dims::<1>()[0];
        self.model.embed_tokens.token_adapter = Some(TokenAdapter::new(first, n, d, device));
        if let Some(head) = self.lm_head.as_mut() {
            head.token_adapter = Some(TokenAdapter::new(first, n, d, device));
        }
        self
    }

    /// Folds every adapter into its base weight (W + scaling * B A) and the
    /// trainable-token deltas into their tables.
    pub fn merged(mut self) -> Self {
        let frozen = |t: Tensor<2>| Param::from_tensor(t.detach()).set_require_grad(false);
        if self.model.embed_tokens.token_adapter.is_some() {
            self.model.embed_tokens.weight = frozen(self.model.embed_tokens.table());
            self.model.embed_tokens.token_adapter = None;
        }
        if let Some(head) = self.lm_head.as_mut() {
            if head.token_adapter.is_some() {
                head.weight = frozen(head.table().transpose());
                head.token_adapter = None;
            }
        }
        self.map_projections(|p, _| p.merged())
    }

    /// tokens [b, t] -> hidden states; with a cache, the tokens continue the
    /// cached positions and the cache grows by t.
    pub fn hidden(&self, tokens: Tensor<2, Int>, cache: Option<&mut KvCache>) -> Hidden {
        let [_, t] = tokens.dims();
        let device = tokens.device();
        let embedded = self.model.embed_tokens.forward(tokens); // [b, t, d]
        let hd = self.model.layers.first().map(|l| l.self_attn.head_dim).unwrap_or(2);
        let start = cache.as_ref().map(|c| c.len).unwrap_or(0);
        let (cos, sin) = rope_tables(start, t, hd, self.rope_base, &device);
        let pos = Positions {
            cos,
            sin,
            mask: causal_mask(start, t, &device),
        };
        let mut x = embedded.clone();
        match cache {
            Some(c) => {
                c.layers.resize(self.model.layers.len(), None);
                for (layer, slot) in self.model.layers.iter().zip(c.layers.iter_mut()) {
                    x = layer.forward(x, &pos, Some(slot));
                }
                c.len += t;
            }
            None => {
                for layer in &self.model.layers {
                    x = layer.forward(x, &pos, None);
                }
            }
        }
        Hidden {
            embedded,
            last: self.model.norm.forward(x),
        }
    }

    /// Logits [.., vocab] of final hidden states [.., d].
    pub fn logits<const D: usize>(&self, last: Tensor<D>) -> Tensor<D> {
        let table = match &self.lm_head {
            Some(head) => head.table(),
            None => self.model.embed_tokens.table(),
        }; // [V, d]
        burn::tensor::module::linear(last, table.transpose(), None)
    }

    pub fn forward(&self, tokens: Tensor<2, Int>, cache: Option<&mut KvCache>) -> Tensor<3> {
        self.logits(self.hidden(tokens, cache).last)
    }

    /// Logits [n, vocab] at the flat positions `rows` (row * t + position,
    /// distinct and increasing) of tokens [b, t]: the output head runs on
    /// those positions only, the ones a loss scores.
    pub fn forward_at(&self, tokens: Tensor<2, Int>, rows: Tensor<1, Int>) -> Tensor<2> {
        let last = self.hidden(tokens, None).last; // [b, t, d]
        let [b, t, d] = last.dims();
        let flat = last.reshape([b * t, d]);
        // Every position, in order: nothing to pick.
        let picked = if rows.dims()[0] == b * t {
            flat
        } else {
            flat.select(0, rows)
        }; // [n, d]
        self.logits(picked)
    }

    /// Greedy continuation of `prompt` by `max_new` tokens (the prompt included
    /// in the result), stopping early at `eos`.
    pub fn generate_greedy(
        &self,
        prompt: &[u32],
        max_new: usize,
        eos: Option<u32>,
        use_cache: bool,
        device: &Device,
    ) -> Vec<u32> {
        let mut out = prompt.to_vec();
        let mut cache = KvCache::new();
        for _ in 0..max_new {
            let feed: &[u32] = if use_cache && cache.len > 0 {
                &out[out.len() - 1..]
            } else {
                &out
            };
            let ids: Vec<i64> = feed.iter().map(|&t| t as i64).collect();
            let tokens = Tensor::<2, Int>::from_data(TensorData::new(ids, [1, feed.len()]), device);
            let logits = self.forward(tokens, use_cache.then_some(&mut cache)); // [1, t, V]
            let [_, t, v] = logits.dims();
            let last = logits.narrow(1, t - 1, 1).reshape([v]);
            let next = last.argmax(0).into_scalar::<i64>() as u32;
            out.push(next);
            if Some(next) == eos {
                break;
            }
        }
        out
    }
}

/// The inputs of a layer's projections and its output, for calibration
/// (GPTQ): q/k/v see `attn_in`, o sees `o_in`, gate/up see `mlp_in`, down
/// sees `down_in`.
pub struct LayerTrace {
    pub attn_in: Tensor<3>,
    pub o_in: Tensor<3>,
    pub mlp_in: Tensor<3>,
    pub down_in: Tensor<3>,
    pub out: Tensor<3>,
}

impl DecoderLayer {
    /// One layer over a whole sequence x [b, t, d] from position 0, with the
    /// inputs of each of its linears (what GPTQ calibrates on).
    pub fn trace(&self, x: Tensor<3>, rope_base: f64) -> LayerTrace {
        let [_, t, _] = x.dims();
        let device = x.device();
        let (cos, sin) = rope_tables(0, t, self.self_attn.head_dim, rope_base, &device);
        let pos = Positions {
            cos,
            sin,
            mask: causal_mask(0, t, &device),
        };
        self.step(x, &pos, None)
    }

    fn forward(&self, x: Tensor<3>, pos: &Positions, cache: Option<&mut LayerCache>) -> Tensor<3> {
        self.step(x, pos, cache).out
    }

    /// The layer's one computation, its intermediates kept: `forward` and
    /// `trace` both run it.
    fn step(&self, x: Tensor<3>, pos: &Positions, cache: Option<&mut LayerCache>) -> LayerTrace {
        let attn_in = self.input_layernorm.forward(x.clone());
        let o_in = self.self_attn.attend(attn_in.clone(), pos, cache);
        let h = x + self.self_attn.o_proj.forward(o_in.clone());
        let mlp_in = self.post_attention_layernorm.forward(h.clone());
        let down_in = self.mlp.inner(mlp_in.clone());
        let out = h + self.mlp.down_proj.forward(down_in.clone());
        LayerTrace {
            attn_in,
            o_in,
            mlp_in,
            down_in,
            out,
        }
    }
}
