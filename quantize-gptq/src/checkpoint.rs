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

use burn::tensor::Device;
use serde::{Deserialize, Serialize};
use sft_lora::llm::{CausalLm, LlmConfig};

use crate::error::{file_err, io_at, Result};
use crate::gptq::{GptqConfig, Quantized};
use crate::pack::{pack_qweight, pack_qzeros, unpack_qweight, unpack_qzeros};
use crate::tensors::{serialize, Out, Reader};

pub const QUANTIZE_CONFIG: &str = "quantize_config.json";
pub const WEIGHTS: &str = "model.safetensors";

/// AutoGPTQ's `quantize_config.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct QuantizeConfig {
    pub bits: u32,
    pub group_size: i64,
    pub desc_act: bool,
    pub static_groups: bool,
    pub sym: bool,
    pub true_sequential: bool,
    pub damp_percent: f64,
    pub quant_method: String,
    /// "gptq" (zeros stored minus one) or "gptq_v2".
    pub checkpoint_format: String,
    /// Whether lm_head is quantized too.
    pub lm_head: bool,
    pub model_file_base_name: String,
}

impl QuantizeConfig {
    pub fn new(cfg: &GptqConfig, v1: bool, lm_head: bool) -> Self {
        Self {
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

    pub fn v1(&self) -> bool {
        self.checkpoint_format == "gptq"
    }
}

/// One linear in the checkpoint layout.
#[derive(Debug, Clone, PartialEq)]
pub struct PackedLinear {
    pub out: usize,
    pub inp: usize,
    pub groups: usize,
    /// [in * bits / 32, out]
    pub qweight: Vec<i32>,
    /// [groups, out * bits / 32]
    pub qzeros: Vec<i32>,
    /// [groups, out]
    pub scales: Vec<half::f16>,
    /// [in]
    pub g_idx: Vec<i32>,
    pub bias: Option<Vec<f32>>,
    /// Zeros stored minus one ("gptq") rather than as they are ("gptq_v2").
    pub v1: bool,
}

impl PackedLinear {
    /// Packs a quantized layer; "gptq" zeros unless one of them is 0.
    pub fn new(q: &Quantized, bits: u32, bias: Option<Vec<f32>>) -> Result<Self> {
        let zeros: Vec<u32> = q.zero.iter().map(|&z| z as u32).collect();
        let v1 = !zeros.contains(&0);
        Ok(Self {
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

    /// The same linear with its zeros stored in the other format.
    pub fn with_format(mut self, bits: u32, v1: bool) -> Result<Self> {
        if self.v1 != v1 {
            let zeros = unpack_qzeros(&self.qzeros, self.out, self.groups, bits, self.v1)?;
            self.qzeros = pack_qzeros(&zeros, self.out, self.groups, bits, v1)?;
            self.v1 = v1;
        }
        Ok(self)
    }

    /// W [out, in] = scale[g_idx[k], n] * (code[n, k] - zero[n, g_idx[k]]) in f32.
    pub fn dequantize(&self, bits: u32) -> Result<Vec<f32>> {
        let codes = unpack_qweight(&self.qweight, self.out, self.inp, bits)?;
        let zeros = unpack_qzeros(&self.qzeros, self.out, self.groups, bits, self.v1)?;
        let mut w = vec![0.0f32; self.out * self.inp];
        for n in 0..self.out {
            for k in 0..self.inp {
                let g = self.g_idx[k] as usize;
                let s = self.scales[g * self.out + n].to_f32();
                w[n * self.inp + k] = s * (codes[n * self.inp + k] as f32 - zeros[n * self.groups + g] as f32);
            }
        }
        Ok(w)
    }

    /// Bytes of the packed tensors (bias excluded).
    pub fn bytes(&self) -> usize {
        4 * self.qweight.len() + 4 * self.qzeros.len() + 2 * self.scales.len() + 4 * self.g_idx.len()
    }

    pub fn tensors(&self, prefix: &str, bits: u32) -> Vec<Out> {
        let mut t = vec![
            Out::i32(
                format!("{prefix}.qweight"),
                vec![self.inp * bits as usize / 32, self.out],
                &self.qweight,
            ),
            Out::i32(
                format!("{prefix}.qzeros"),
                vec![self.groups, self.out * bits as usize / 32],
                &self.qzeros,
            ),
            Out::f16(format!("{prefix}.scales"), vec![self.groups, self.out], &self.scales),
            Out::i32(format!("{prefix}.g_idx"), vec![self.inp], &self.g_idx),
        ];
        if let Some(b) = &self.bias {
            t.push(Out::f32(format!("{prefix}.bias"), vec![b.len()], b));
        }
        t
    }

    pub fn read(r: &Reader, prefix: &str, bits: u32, v1: bool) -> Result<Self> {
        let (qs, qweight) = r.i32(&format!("{prefix}.qweight"), 2)?;
        let (zs, qzeros) = r.i32(&format!("{prefix}.qzeros"), 2)?;
        let (ss, scales) = r.f16(&format!("{prefix}.scales"), 2)?;
        let (_, g_idx) = r.i32(&format!("{prefix}.g_idx"), 1)?;
        let (groups, out) = (ss[0], ss[1]);
        let inp = g_idx.len();
        let consistent = qs == [inp * bits as usize / 32, out]
            && zs == [groups, out * bits as usize / 32]
            && g_idx.iter().all(|&g| (g as usize) < groups && g >= 0);
        if !consistent {
            return Err(file_err(
                r.path,
                format!("`{prefix}`: qweight {qs:?}, qzeros {zs:?}, scales {ss:?} and g_idx [{inp}] do not fit {bits}-bit packing"),
            ));
        }
        let bias = if r.has(&format!("{prefix}.bias")) {
            Some(r.f32(&format!("{prefix}.bias"), 1)?.1)
        } else {
            None
        };
        Ok(Self {
            out,
            inp,
            groups,
            qweight,
            qzeros,
            scales,
            g_idx,
            bias,
            v1,
        })
    }
}

/// Writes the quantized model: the float tensors of `model` except the
/// quantized linears' weights, and the packed linears by HF prefix.
pub fn save(
    dir: &Path,
    cfg: &LlmConfig,
    model: &CausalLm,
    linears: &BTreeMap<String, PackedLinear>,
    qc: &QuantizeConfig,
    tokenizer: &Path,
) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(io_at(dir))?;
    let mut tensors = Vec::new();
    for (name, e) in train_bev::weights::export_tensors(model) {
        if !linears.contains_key(module_of(&name)) {
            tensors.push(Out::f32(name, e.shape, &e.values));
        }
    }
    for (prefix, p) in linears {
        tensors.extend(p.clone().with_format(qc.bits, qc.v1())?.tensors(prefix, qc.bits));
    }
    let path = dir.join(WEIGHTS);
    let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
    dataset_gen::io::write_atomic(&path, &serialize(&tensors, meta, &path)?)?;
    let mut c = cfg.clone();
    c.extra.insert(
        "quantization_config".into(),
        serde_json::to_value(qc).expect("serialises"),
    );
    dataset_gen::io::write_atomic(&dir.join("config.json"), &dataset_gen::io::json_pretty(&c))?;
    dataset_gen::io::write_atomic(&dir.join(QUANTIZE_CONFIG), &dataset_gen::io::json_pretty(qc))?;
    sft_lora::llm::checkpoint::write_generation_config(cfg, dir)?;
    let tk = std::fs::read(tokenizer).map_err(io_at(tokenizer))?;
    dataset_gen::io::write_atomic(&dir.join("tokenizer.json"), &tk)?;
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

/// The module a tensor belongs to: its name without the last component
/// (`model.layers.0.mlp.up_proj` for `model.layers.0.mlp.up_proj.qweight`).
pub fn module_of(name: &str) -> &str {
    name.rsplit_once('.').map(|(p, _)| p).unwrap_or("")
}

/// The HF prefixes of the decoder's linears.
pub fn linear_prefixes(cfg: &LlmConfig) -> Vec<String> {
    (0..cfg.num_hidden_layers)
        .flat_map(|l| {
            crate::model::STAGES
                .iter()
                .flat_map(|s| s.iter())
                .map(move |(block, name)| format!("model.layers.{l}.{block}.{name}"))
        })
        .collect()
}

/// Reads a directory written by [`save`].
pub fn load(dir: &Path, device: &Device) -> Result<Loaded> {
    let qpath = dir.join(QUANTIZE_CONFIG);
    let qc: QuantizeConfig =
        serde_json::from_slice(&std::fs::read(&qpath).map_err(io_at(&qpath))?).map_err(|e| file_err(&qpath, e))?;
    let config = LlmConfig::load(&dir.join("config.json"))?;
    let path = dir.join(WEIGHTS);
    let bytes = std::fs::read(&path).map_err(io_at(&path))?;
    let r = Reader::new(&bytes, &path)?;
    let mut linears = BTreeMap::new();
    let mut dense: Vec<Out> = Vec::new();
    for prefix in linear_prefixes(&config) {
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
    let model = train_bev::weights::load_safetensors(CausalLm::new(&config, device), &bytes, &path)?;
    Ok(Loaded {
        config,
        quantize: qc,
        model,
        linears,
    })
}
