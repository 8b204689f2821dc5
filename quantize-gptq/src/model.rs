//! Whole-model quantization, layer by layer as AutoGPTQ with
//! `true_sequential`: the calibration sequences run through the model one
//! decoder layer at a time; inside a layer the linears are quantized in
//! four steps (q/k/v, then o, then gate/up, then down), each step's inputs
//! recomputed with the earlier steps already quantized; the layer's outputs,
//! recomputed with all of its linears quantized, feed the next layer.
//! Embeddings, norms and lm_head stay in floating point. After each layer
//! its packed linears go to `partial/layer-N.safetensors`, so a killed run
//! resumes at the next layer.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::time::Instant;

use burn::module::Param;
use burn::tensor::{Device, Int, Tensor, TensorData};
use sft_lora::llm::{CausalLm, DecoderLayer};
use sft_lora::lora::LoraLinear;

use bevpilot_core::gptq_format::SEQUENTIAL;
use bevpilot_core::tensors::{serialize, Reader};

use crate::checkpoint::PackedLinear;
use crate::error::{io_at, Error, Result};
use crate::gptq::{gptq, rtn, GptqConfig, Hessian};

#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    Gptq,
    Rtn,
}

fn proj<'a>(layer: &'a mut DecoderLayer, name: &str) -> &'a mut LoraLinear {
    match name {
        "q_proj" => &mut layer.self_attn.q_proj,
        "k_proj" => &mut layer.self_attn.k_proj,
        "v_proj" => &mut layer.self_attn.v_proj,
        "o_proj" => &mut layer.self_attn.o_proj,
        "gate_proj" => &mut layer.mlp.gate_proj,
        "up_proj" => &mut layer.mlp.up_proj,
        _ => &mut layer.mlp.down_proj,
    }
}

/// Row-major [out, in] weight of a projection (burn keeps [in, out]).
fn weight_out_in(p: &LoraLinear) -> (usize, usize, Vec<f32>) {
    let w = p.weight.val().transpose(); // [out, in]
    let [out, inp] = w.dims();
    (
        out,
        inp,
        w.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32"),
    )
}

fn set_weight(p: &mut LoraLinear, w: &[f32], out: usize, inp: usize, device: &Device) {
    let t = Tensor::<2>::from_data(TensorData::new(w.to_vec(), [out, inp]), device).transpose();
    p.weight = Param::from_tensor(t).set_require_grad(false);
}

fn values(t: Tensor<3>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_to_vec::<f32>().expect("f32")
}

/// The quantized model: dequantized weights in place, packed linears by HF prefix.
pub struct QuantizedModel {
    pub model: CausalLm,
    pub linears: BTreeMap<String, PackedLinear>,
    /// Seconds per layer (0 for layers restored from `partial/`).
    pub layer_seconds: Vec<f64>,
    /// Largest damping any linear needed.
    pub max_damp: f64,
    /// True unless some asymmetric zero point is 0 (see `checkpoint`).
    pub v1: bool,
}

/// Quantizes every decoder linear of `model` (plain device) with GPTQ on
/// the calibration token sequences, or with RTN. `partial`: where finished
/// layers are kept for resuming (None: not kept). `on_layer(done, total)`.
pub fn quantize_model(
    mut model: CausalLm,
    calib: &[Vec<u32>],
    cfg: &GptqConfig,
    method: Method,
    partial: Option<&Path>,
    on_layer: &mut dyn FnMut(usize, usize),
) -> Result<QuantizedModel> {
    if method == Method::Gptq && calib.is_empty() {
        return Err(Error::Invalid("GPTQ needs at least one calibration sequence".into()));
    }
    let device = model.model.norm.weight.val().device();
    let rope = model.rope_base;
    let mut xs: Vec<Tensor<3>> = calib
        .iter()
        .map(|s| {
            let ids: Vec<i64> = s.iter().map(|&t| t as i64).collect();
            let tokens = Tensor::<2, Int>::from_data(TensorData::new(ids, [1, s.len()]), &device);
            model.model.embed_tokens.forward(tokens)
        })
        .collect();
    let n_layers = model.model.layers.len();
    let mut linears = BTreeMap::new();
    let mut layer_seconds = Vec::with_capacity(n_layers);
    let mut max_damp: f64 = 0.0;
    let mut layers = std::mem::take(&mut model.model.layers);
    for (l, layer) in layers.iter_mut().enumerate() {
        let t0 = Instant::now();
        let file = partial.map(|d| d.join(format!("layer-{l}.safetensors")));
        let restored = match &file {
            Some(f) if f.exists() => Some(read_partial(f, l, cfg.bits)?),
            _ => None,
        };
        let mut packed = BTreeMap::new();
        for stage in SEQUENTIAL {
            // This step's inputs, with the earlier steps already quantized.
            let h = if method == Method::Gptq && restored.is_none() {
                let mut h: Option<Hessian> = None;
                for x in &xs {
                    let tr = layer.trace(x.clone(), rope);
                    let input = match stage[0].1 {
                        "q_proj" => tr.attn_in,
                        "o_proj" => tr.o_in,
                        "gate_proj" => tr.mlp_in,
                        _ => tr.down_in,
                    };
                    let cols = input.dims()[2];
                    h.get_or_insert_with(|| Hessian::new(cols)).add_sequence(&values(input));
                }
                h
            } else {
                None
            };
            for (block, name) in stage {
                let prefix = format!("model.layers.{l}.{block}.{name}");
                let p = proj(layer, name);
                let (out, inp, w) = weight_out_in(p);
                let pl = match &restored {
                    Some(r) => r
                        .get(&prefix)
                        .cloned()
                        .ok_or_else(|| Error::Invalid(format!("{prefix} missing from the partial file")))?,
                    None => {
                        let q = match &h {
                            Some(h) => gptq(&w, out, inp, h, cfg),
                            None => rtn(&w, out, inp, cfg),
                        }
                        .map_err(|e| Error::Invalid(format!("{prefix}: {e}")))?;
                        max_damp = max_damp.max(q.damp_used.unwrap_or(0.0));
                        let bias = p
                            .bias
                            .as_ref()
                            .map(|b| b.val().into_data().convert::<f32>().try_to_vec::<f32>().expect("f32"));
                        crate::checkpoint::pack_layer(&q, cfg.bits, bias)?
                    }
                };
                packed.insert(prefix, pl);
            }
            // Replace the step's weights by their dequantized values.
            for (block, name) in stage {
                let prefix = format!("model.layers.{l}.{block}.{name}");
                let pl = &packed[&prefix];
                let w = pl.dequantize(cfg.bits)?;
                set_weight(proj(layer, name), &w, pl.out, pl.inp, &device);
            }
        }
        xs = xs.into_iter().map(|x| layer.trace(x, rope).out).collect();
        if let (Some(f), None) = (&file, &restored) {
            write_partial(f, &packed, cfg.bits)?;
        }
        layer_seconds.push(if restored.is_some() {
            0.0
        } else {
            t0.elapsed().as_secs_f64()
        });
        linears.extend(packed);
        on_layer(l + 1, n_layers);
    }
    model.model.layers = layers;
    let v1 = linears.values().all(|p: &PackedLinear| p.v1);
    Ok(QuantizedModel {
        model,
        linears,
        layer_seconds,
        max_damp,
        v1,
    })
}

/// A finished layer's packed linears (zeros as they are, "gptq_v2").
fn write_partial(path: &Path, packed: &BTreeMap<String, PackedLinear>, bits: u32) -> Result<()> {
    std::fs::create_dir_all(path.parent().expect("a file in a directory")).map_err(io_at(path))?;
    let mut t = Vec::new();
    for (prefix, p) in packed {
        t.extend(p.clone().with_format(bits, false)?.tensors(prefix, bits));
    }
    bevpilot_core::io::write_atomic(path, &serialize(&t, HashMap::new(), path)?)?;
    Ok(())
}

fn read_partial(path: &Path, layer: usize, bits: u32) -> Result<BTreeMap<String, PackedLinear>> {
    let bytes = std::fs::read(path).map_err(io_at(path))?;
    let r = Reader::new(&bytes, path)?;
    let mut out = BTreeMap::new();
    for stage in SEQUENTIAL {
        for (block, name) in stage {
            let prefix = format!("model.layers.{layer}.{block}.{name}");
            let p = PackedLinear::read(&r, &prefix, bits, false)?;
            // Back to "gptq" zeros when none is 0, as a fresh run packs them.
            let v1 = !bevpilot_core::gptq_format::unpack_qzeros(&p.qzeros, p.out, p.groups, bits, false)?.contains(&0);
            out.insert(prefix, p.with_format(bits, v1)?);
        }
    }
    Ok(out)
}
