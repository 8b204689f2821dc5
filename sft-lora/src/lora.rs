//! LoRA (Hu et al. 2021) on the decoder's projections, in PEFT's layout:
//!   y = x W^T + b + scaling * dropout(x) A^T B^T,  scaling = alpha / r,
//! with A [r, in] (Kaiming-uniform) and B [out, r] (zeros, so a fresh adapter
//! leaves the model unchanged). `merge` folds W + scaling * B A into the base
//! weight for quantisation; `adapter_tensors` are the PEFT names
//! (`base_model.model.model.layers.N.self_attn.q_proj.lora_A.weight`).

// PEFT's tensor names are `lora_A` / `lora_B`; the fields carry them.
#![allow(non_snake_case)]

use burn::module::{Module, Param};
use burn::nn::{Initializer, Linear, LinearConfig};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use bevpilot_core::train::weights::{export_tensors, tensors_to_safetensors, Exported};
use burn::tensor::{Device, Distribution, Tensor};
use serde::{Deserialize, Serialize};

use crate::error::Result;
use crate::llm::CausalLm;

/// A linear projection that can carry a LoRA adapter. Field names follow HF
/// (`weight`, `bias`) and PEFT (`lora_A`, `lora_B`); `weight` is stored
/// `[in, out]` like burn's `Linear` and exported `[out, in]`.
#[derive(Module, Debug)]
pub struct LoraLinear {
    pub weight: Param<Tensor<2>>,
    pub bias: Option<Param<Tensor<1>>>,
    pub lora_A: Option<Linear>,
    pub lora_B: Option<Linear>,
    pub scaling: f64,
    /// Dropout probability on the adapter's input while training.
    pub dropout: f64,
}

impl LoraLinear {
    /// A plain projection `d_in -> d_out`, N(0, 0.02) weights.
    pub fn new(d_in: usize, d_out: usize, bias: bool, device: &Device) -> Self {
        let lin = LinearConfig::new(d_in, d_out)
            .with_bias(bias)
            .with_initializer(Initializer::Normal { mean: 0.0, std: 0.02 })
            .init(device);
        Self {
            weight: lin.weight,
            bias: lin.bias,
            lora_A: None,
            lora_B: None,
            scaling: 0.0,
            dropout: 0.0,
        }
    }

    /// [.., in] -> [.., out]
    pub fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        let y = burn::tensor::module::linear(x.clone(), self.weight.val(), self.bias.as_ref().map(|b| b.val()));
        match (&self.lora_A, &self.lora_B) {
            (Some(a), Some(b)) => {
                // Dropout only on an autodiff device, i.e. while training.
                let x = if self.dropout > 0.0 && x.device().is_autodiff() {
                    let keep = 1.0 - self.dropout;
                    x.clone() * x.random_like(Distribution::Bernoulli(keep)).div_scalar(keep)
                } else {
                    x
                };
                y + b.forward(a.forward(x)).mul_scalar(self.scaling)
            }
            _ => y,
        }
    }

    /// Adds a fresh adapter of rank `r` (B = 0, input dropout `dropout`) and
    /// freezes the base weight.
    pub fn with_adapter(self, r: usize, alpha: f64, dropout: f64, device: &Device) -> Self {
        let [d_in, d_out] = self.weight.shape().dims();
        Self {
            weight: self.weight.set_require_grad(false),
            bias: self.bias.map(|b| b.set_require_grad(false)),
            lora_A: Some(LinearConfig::new(d_in, r).with_bias(false).init(device)),
            lora_B: Some(
                LinearConfig::new(r, d_out)
                    .with_bias(false)
                    .with_initializer(Initializer::Zeros)
                    .init(device),
            ),
            scaling: alpha / r as f64,
            dropout,
        }
    }

    /// Folds the adapter into the weight: W + scaling * B A (here in [in, out]
    /// layout: W + scaling * A^T B^T).
    pub fn merged(self) -> Self {
        let weight = match (&self.lora_A, &self.lora_B) {
            (Some(a), Some(b)) => {
                let delta = a.weight.val().matmul(b.weight.val()).mul_scalar(self.scaling); // [in, out]
                let w = self.weight.val().detach() + delta.detach();
                Param::from_tensor(w).set_require_grad(false)
            }
            _ => self.weight,
        };
        Self {
            weight,
            bias: self.bias,
            lora_A: None,
            lora_B: None,
            scaling: 0.0,
            dropout: 0.0,
        }
    }
}

/// Trainable rows `first..first + n` of an embedding table [V, d] (here the
/// control tokens), the rest frozen. Trained as a zero-initialised delta
/// added to the table; saved the way PEFT's `TrainableTokensLayer` holds
/// them, as `<module>.token_adapter.trainable_tokens_delta` [n, d] with the
/// **trained rows themselves** (PEFT merges them with `index_copy`,
/// replacing the base rows), see [`adapter_tensors`].
#[derive(Module, Debug)]
pub struct TokenAdapter {
    pub trainable_tokens_delta: Param<Tensor<2>>,
    pub first: usize,
}

impl TokenAdapter {
    pub fn new(first: usize, n: usize, d: usize, device: &Device) -> Self {
        Self {
            trainable_tokens_delta: Initializer::Zeros.init([n, d], device),
            first,
        }
    }

    /// table [V, d] + the delta placed at its rows.
    pub fn apply(&self, table: Tensor<2>) -> Tensor<2> {
        let [v, d] = table.dims();
        let delta = self.trainable_tokens_delta.val(); // [n, d]
        let n = delta.dims()[0];
        let device = table.device();
        let mut parts = Vec::with_capacity(3);
        if self.first > 0 {
            parts.push(Tensor::zeros([self.first, d], &device));
        }
        parts.push(delta);
        if self.first + n < v {
            parts.push(Tensor::zeros([v - self.first - n, d], &device));
        }
        table + Tensor::cat(parts, 0)
    }
}

/// Which projections get adapters, and their shape (PEFT's `LoraConfig`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoraConfig {
    pub r: usize,
    pub lora_alpha: f64,
    pub lora_dropout: f64,
    /// Module names: q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj.
    pub target_modules: Vec<String>,
}

impl Default for LoraConfig {
    fn default() -> Self {
        Self {
            r: 16,
            lora_alpha: 32.0,
            lora_dropout: 0.05,
            target_modules: [
                "q_proj",
                "k_proj",
                "v_proj",
                "o_proj",
                "gate_proj",
                "up_proj",
                "down_proj",
            ]
            .map(String::from)
            .to_vec(),
        }
    }
}

impl LoraConfig {
    pub fn targets(&self, name: &str) -> bool {
        self.target_modules.iter().any(|t| t == name)
    }

    /// PEFT's `adapter_config.json`; `trainable_tokens` are the rows trained
    /// beside the adapters, by module (PEFT's `trainable_token_indices`:
    /// `embed_tokens`, and `lm_head` when it is untied).
    pub fn peft_json(&self, base_model: &str, trainable_tokens: &BTreeMap<&str, Vec<u32>>) -> serde_json::Value {
        let mut v = serde_json::json!({
            "peft_type": "LORA",
            "task_type": "CAUSAL_LM",
            "base_model_name_or_path": base_model,
            "r": self.r,
            "lora_alpha": self.lora_alpha,
            "lora_dropout": self.lora_dropout,
            "target_modules": self.target_modules,
            "bias": "none",
            "fan_in_fan_out": false,
            "inference_mode": true,
        });
        if !trainable_tokens.is_empty() {
            v["trainable_token_indices"] = serde_json::json!(trainable_tokens);
        }
        v
    }
}

/// Whether the tensor named `name` (HF / PEFT path) is trained by SFT: the
/// LoRA matrices and the trainable-token deltas; everything else is frozen.
pub fn is_trainable(name: &str) -> bool {
    name.contains(".lora_A.") || name.contains(".lora_B.") || name.contains("token_adapter.")
}

/// The modules with trainable token rows (`embed_tokens`, an untied
/// `lm_head`), with their HF path, effective table [V, d] and adapter.
fn token_tables(model: &CausalLm) -> Vec<(&'static str, &'static str, Tensor<2>, &TokenAdapter)> {
    let mut v = Vec::new();
    if let Some(a) = &model.model.embed_tokens.token_adapter {
        v.push((
            "embed_tokens",
            "model.embed_tokens",
            model.model.embed_tokens.table(),
            a,
        ));
    }
    if let Some(head) = &model.lm_head {
        if let Some(a) = &head.token_adapter {
            v.push(("lm_head", "lm_head", head.table(), a));
        }
    }
    v
}

/// The adapter tensors of `model` under PEFT's names: the LoRA matrices,
/// and for trainable tokens the trained rows (base + delta), which PEFT
/// copies over the base rows when it merges.
pub fn adapter_tensors(model: &CausalLm) -> BTreeMap<String, Exported> {
    let mut out: BTreeMap<String, Exported> = export_tensors(model)
        .into_iter()
        .filter(|(n, _)| is_trainable(n))
        .map(|(n, e)| (format!("base_model.model.{n}"), e))
        .collect();
    for (_, path, table, a) in token_tables(model) {
        let n = a.trainable_tokens_delta.shape().dims::<2>()[0];
        let rows = table.narrow(0, a.first, n); // [n, d]
        let shape = rows.dims().to_vec();
        let values = rows.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32 rows");
        out.insert(
            format!("base_model.model.{path}.token_adapter.trainable_tokens_delta"),
            Exported { shape, values },
        );
    }
    out
}

pub const ADAPTER_WEIGHTS: &str = "adapter_model.safetensors";
pub const ADAPTER_CONFIG: &str = "adapter_config.json";

/// Writes PEFT's `adapter_model.safetensors` and `adapter_config.json`.
pub fn save_adapter(model: &CausalLm, cfg: &LoraConfig, base_model: &str, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(crate::error::io_at(dir))?;
    let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
    let bytes = tensors_to_safetensors(adapter_tensors(model), meta)?;
    bevpilot_core::io::write_atomic(&dir.join(ADAPTER_WEIGHTS), &bytes)?;
    let tokens: BTreeMap<&str, Vec<u32>> = token_tables(model)
        .into_iter()
        .map(|(module, _, _, a)| {
            let n = a.trainable_tokens_delta.shape().dims::<2>()[0];
            (module, (a.first as u32..(a.first + n) as u32).collect())
        })
        .collect();
    bevpilot_core::io::write_json(&dir.join(ADAPTER_CONFIG), &cfg.peft_json(base_model, &tokens))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::{Distribution, Int, TensorData};

    fn fixture() -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/hf-tiny/llama-tiny")
    }

    fn tokens(device: &Device) -> Tensor<2, Int> {
        let ids: Vec<i64> = (0..20).map(|i| (i * 37 % 512) as i64).collect();
        Tensor::from_data(TensorData::new(ids, [2, 10]), device)
    }

    fn values(t: Tensor<3>) -> Vec<f32> {
        t.into_data().try_to_vec::<f32>().unwrap()
    }

    #[test]
    fn a_fresh_adapter_leaves_the_model_unchanged() {
        let device = Device::flex();
        let (_, base) = crate::llm::load_dir(&fixture(), &device).unwrap();
        let want = values(base.forward(tokens(&device), None));
        let lora = base.with_lora(&LoraConfig::default(), &device);
        assert_eq!(values(lora.forward(tokens(&device), None)), want);
    }

    #[test]
    fn the_head_at_picked_rows_gives_those_rows_of_the_full_forward() {
        let device = Device::flex();
        let (_, base) = crate::llm::load_dir(&fixture(), &device).unwrap();
        let full = base.forward(tokens(&device), None); // [2, 10, V]
        let [b, t, v] = full.dims();
        let rows = |r: Vec<i64>| {
            let n = r.len();
            Tensor::<1, Int>::from_data(TensorData::new(r, [n]), &device)
        };
        let picked = vec![3i64, 4, 12, 19];
        let want = full.clone().reshape([b * t, v]).select(0, rows(picked.clone()));
        let got = base.forward_at(tokens(&device), rows(picked));
        let d = (got - want).abs().max().into_scalar::<f32>();
        assert!(d < 1e-5, "picked rows differ by {d}");
        // Every row: the full forward flattened.
        let all = base.forward_at(tokens(&device), rows((0..(b * t) as i64).collect()));
        assert_eq!(all.into_data().try_to_vec::<f32>().unwrap(), values(full));
    }

    #[test]
    fn merged_equals_unmerged() {
        let device = Device::flex();
        let mut p = LoraLinear::new(64, 48, true, &device).with_adapter(8, 16.0, 0.0, &device);
        p.lora_B = Some(LinearConfig::new(8, 48).with_bias(false).init(&device)); // a trained-looking B
        let x = Tensor::<3>::random([2, 5, 64], Distribution::Normal(0.0, 1.0), &device);
        let unmerged = values(p.forward(x.clone()));
        let merged = values(p.merged().forward(x));
        let d = unmerged
            .iter()
            .zip(&merged)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f32::max);
        assert!(d < 1e-5, "merge changed the output by {d}");
    }

    #[test]
    fn adapter_export_uses_peft_names_and_shapes() {
        let device = Device::flex();
        let (cfg, base) = crate::llm::load_dir(&fixture(), &device).unwrap();
        let lora = LoraConfig {
            r: 4,
            ..LoraConfig::default()
        };
        let model = base.with_lora(&lora, &device);
        let t = adapter_tensors(&model);
        assert_eq!(t.len(), cfg.num_hidden_layers * 7 * 2);
        let a = &t["base_model.model.model.layers.0.self_attn.q_proj.lora_A.weight"];
        let b = &t["base_model.model.model.layers.1.mlp.down_proj.lora_B.weight"];
        assert_eq!(a.shape, vec![4, 64]); // [r, in]
        assert_eq!(b.shape, vec![64, 4]); // [out, r]
                                          // The base model's own export is unchanged in names.
        assert!(export_tensors(&model).contains_key("model.layers.0.self_attn.q_proj.weight"));
    }

    /// PEFT's merge (`PeftModel.from_pretrained(base, dir).merge_and_unload()`)
    /// emulated on the written adapter: W + (alpha / r) B A for every LoRA
    /// pair, and `index_copy` of the trainable-token rows over the base rows
    /// of each module `trainable_token_indices` names. It must give our
    /// merged model.
    #[test]
    fn the_written_adapter_merges_in_peft_to_our_merged_model() {
        use burn::optim::{AdamWConfig, GradientsParams};
        let device = Device::flex().autodiff();
        let (_, base) = crate::llm::load_dir(&fixture(), &device).unwrap();
        let lora = LoraConfig {
            r: 4,
            lora_alpha: 8.0,
            ..LoraConfig::default()
        };
        let base_tensors = export_tensors(&base);
        let model = base.with_lora(&lora, &device).with_trainable_tokens(500, 12, &device);
        let model = bevpilot_core::train::weights::set_trainable(model, &is_trainable);
        // One optimiser step moves the adapters and the token rows off their start.
        let loss = model.forward(tokens(&device), None).powi_scalar(2).mean();
        let grads = GradientsParams::from_grads(loss.backward(), &model);
        let mut optim = AdamWConfig::new().init();
        let model = optim.step(0.05, model, grads).valid();
        let tmp = tempfile::tempdir().unwrap();
        save_adapter(&model, &lora, "fixture", tmp.path()).unwrap();
        let bytes = std::fs::read(tmp.path().join(ADAPTER_WEIGHTS)).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let peft: serde_json::Value =
            serde_json::from_slice(&std::fs::read(tmp.path().join(ADAPTER_CONFIG)).unwrap()).unwrap();
        let read = |name: &str| -> (Vec<usize>, Vec<f32>) {
            let v = st.tensor(name).unwrap_or_else(|_| panic!("{name} is missing"));
            let vals = v
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            (v.shape().to_vec(), vals)
        };
        let scaling = peft["lora_alpha"].as_f64().unwrap() / peft["r"].as_f64().unwrap();
        let ours = export_tensors(&model.merged());
        let mut checked = 0;
        for (name, w) in &base_tensors {
            let mut merged: Vec<f64> = w.values.iter().map(|&x| x as f64).collect();
            let module = name.strip_suffix(".weight").unwrap_or(name);
            if let Ok(a) = st.tensor(&format!("base_model.model.{module}.lora_A.weight")) {
                let (sa, va) = read(&format!("base_model.model.{module}.lora_A.weight"));
                let (sb, vb) = read(&format!("base_model.model.{module}.lora_B.weight"));
                let (r, inp, out) = (sa[0], sa[1], sb[0]);
                assert_eq!(a.shape(), [r, inp]);
                for o in 0..out {
                    for i in 0..inp {
                        let ba: f64 = (0..r).map(|k| vb[o * r + k] as f64 * va[k * inp + i] as f64).sum();
                        merged[o * inp + i] += scaling * ba;
                    }
                }
            }
            let short = module.rsplit('.').next().unwrap();
            if let Some(ids) = peft["trainable_token_indices"][short].as_array() {
                let (s, rows) = read(&format!(
                    "base_model.model.{module}.token_adapter.trainable_tokens_delta"
                ));
                let d = s[1];
                for (k, id) in ids.iter().enumerate() {
                    let id = id.as_u64().unwrap() as usize;
                    for j in 0..d {
                        merged[id * d + j] = rows[k * d + j] as f64;
                    }
                }
                checked += 1;
            }
            let mine = &ours[name].values;
            let worst = mine
                .iter()
                .zip(&merged)
                .map(|(a, b)| (*a as f64 - b).abs())
                .fold(0.0, f64::max);
            assert!(worst < 1e-5, "{name}: PEFT's merge differs from ours by {worst}");
        }
        // embed_tokens and the untied lm_head both carry token rows.
        assert_eq!(checked, 2);
        assert_eq!(peft["trainable_token_indices"]["lm_head"].as_array().unwrap().len(), 12);
    }
}
