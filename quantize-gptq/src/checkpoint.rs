//! The quantized model directory, in the layout GPTQ loaders (AutoGPTQ,
//! transformers' GPTQ integration) read:
//!   config.json           the model's config with `quantization_config`
//!   quantize_config.json  bits, group_size, desc_act, static_groups, sym,
//!                         true_sequential, damp_percent, quant_method, checkpoint_format
//!   model.safetensors     per quantized linear `qweight`, `qzeros`, `scales`,
//!                         `g_idx` (and `bias`); everything else in f32
//!   tokenizer.json, generation_config.json
//!
//! Zero points: `"gptq"` stores zero - 1, so an asymmetric zero of 0 would
//! wrap to 2^bits - 1 and load as 2^bits. A checkpoint that has such a zero
//! is written as `"gptq_v2"` instead (zeros stored as they are), which the
//! same loaders read; `quantize_config.json` says which.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use bevpilot_core::error::IoContext;
pub use bevpilot_core::gptq_format::{
    linear_prefixes, module_of, PackedLinear, QuantizeConfig, QUANTIZE_CONFIG, WEIGHTS,
};
use bevpilot_core::gptq_format::{pack_qweight, pack_qzeros};
use bevpilot_core::tensors::{serialize, Out, Reader};
use burn::tensor::Device;
use sft_lora::llm::{CausalLm, LlmConfig};

use crate::error::{io_at, Result};
use crate::gptq::{GptqConfig, Quantized};

/// `quantize_config.json` for a checkpoint quantized with `cfg`.
pub fn quantize_config(cfg: &GptqConfig, v1: bool, lm_head: bool) -> QuantizeConfig {
    QuantizeConfig {
        bits: cfg.bits,
        group_size: cfg.group_size,
        desc_act: cfg.desc_act,
        static_groups: cfg.static_groups,
        sym: cfg.sym,
        true_sequential: true,
        damp_percent: cfg.damp_percent,
        quant_method: "gptq".into(),
        checkpoint_format: if v1 { "gptq" } else { "gptq_v2" }.into(),
        lm_head,
        model_file_base_name: "model".into(),
    }
}

/// Packs a quantized layer; "gptq" zeros unless one of them is 0.
pub fn pack_layer(q: &Quantized, bits: u32, bias: Option<Vec<f32>>) -> Result<PackedLinear> {
    let zeros: Vec<u32> = q.zero.iter().map(|&z| z as u32).collect();
    let v1 = !zeros.contains(&0);
    Ok(PackedLinear {
        out: q.rows,
        inp: q.cols,
        groups: q.groups,
        qweight: pack_qweight(&q.codes, q.rows, q.cols, bits)?,
        qzeros: pack_qzeros(&zeros, q.rows, q.groups, bits, v1)?,
        scales: crate::layer::scales_f16(q),
        g_idx: q.g_idx.iter().map(|&g| g as i32).collect(),
        bias,
        v1,
    })
}

/// Writes the quantized model: the float tensors of `model` except the
/// quantized linears' weights, and the packed linears by HF prefix; the
/// tokenizer and the control spec come from the model directory `source`.
pub fn save(
    dir: &Path,
    cfg: &LlmConfig,
    model: &CausalLm,
    linears: &BTreeMap<String, PackedLinear>,
    qc: &QuantizeConfig,
    source: &Path,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io_at(dir))?;
    let mut tensors = Vec::new();
    for (name, e) in bevpilot_core::train::weights::export_tensors(model) {
        if !linears.contains_key(module_of(&name)) {
            tensors.push(Out::f32(name, e.shape, &e.values));
        }
    }
    for (prefix, p) in linears {
        tensors.extend(p.clone().with_format(qc.bits, qc.v1())?.tensors(prefix, qc.bits));
    }
    let path = dir.join(WEIGHTS);
    let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
    bevpilot_core::io::write_atomic(&path, &serialize(&tensors, meta, &path)?)?;
    let mut c = cfg.clone();
    c.extra.insert(
        "quantization_config".into(),
        serde_json::to_value(qc).expect("serialises"),
    );
    bevpilot_core::io::write_json(&dir.join("config.json"), &c)?;
    bevpilot_core::io::write_json(&dir.join(QUANTIZE_CONFIG), qc)?;
    sft_lora::llm::checkpoint::write_generation_config(cfg, dir)?;
    let tokenizer = source.join(sft_lora::tokenizer::TOKENIZER);
    let tk = std::fs::read(&tokenizer).map_err(io_at(&tokenizer))?;
    bevpilot_core::io::write_atomic(&dir.join(sft_lora::tokenizer::TOKENIZER), &tk)?;
    sft_lora::control::ControlSpec::copy(source, dir)?;
    Ok(())
}

/// A loaded quantized directory.
pub struct Loaded {
    pub config: LlmConfig,
    pub quantize: QuantizeConfig,
    /// The model with every quantized linear dequantized to f32.
    pub model: CausalLm,
    pub linears: BTreeMap<String, PackedLinear>,
}

/// Reads a directory written by [`save`].
pub fn load(dir: &Path, device: &Device) -> Result<Loaded> {
    let qc = QuantizeConfig::load(dir)?;
    let config = LlmConfig::load(&dir.join("config.json"))?;
    let path = dir.join(WEIGHTS);
    let bytes = std::fs::read(&path).at(&path)?;
    let r = Reader::new(&bytes, &path)?;
    let mut linears = BTreeMap::new();
    let mut dense: Vec<Out> = Vec::new();
    for prefix in linear_prefixes(config.num_hidden_layers) {
        let p = PackedLinear::read(&r, &prefix, qc.bits, qc.v1())?;
        dense.push(Out::f32(
            format!("{prefix}.weight"),
            vec![p.out, p.inp],
            &p.dequantize(qc.bits)?,
        ));
        if let Some(b) = &p.bias {
            dense.push(Out::f32(format!("{prefix}.bias"), vec![b.len()], b));
        }
        linears.insert(prefix, p);
    }
    for name in r.st.names() {
        if !linears.contains_key(module_of(name)) {
            let (s, v) = r.f32_any_rank(name)?;
            dense.push(Out::f32(name.to_string(), s, &v));
        }
    }
    let bytes = serialize(&dense, HashMap::new(), &path)?;
    let model = bevpilot_core::train::weights::load_safetensors(CausalLm::new(&config, device), &bytes, &path)?;
    Ok(Loaded {
        config,
        quantize: qc,
        model,
        linears,
    })
}
