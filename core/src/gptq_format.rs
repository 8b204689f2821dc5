//! The GPTQ checkpoint layout (AutoGPTQ), shared by the writer
//! (quantize-gptq) and the reader (deploy's engine). Codes are packed into
//! int32 words as one little-endian bit stream, value k at bits `bits * k`
//! upward (so 2, 4 and 8 bits never straddle words and 3 bits do, as
//! AutoGPTQ's 3-bit packing):
//!   qweight int32 [in * bits / 32, out]: the stream runs down each output column
//!   qzeros  int32 [groups, out * bits / 32]: the stream runs along each group's row
//!   scales  f16   [groups, out]
//!   g_idx   int32 [in]
//! `checkpoint_format: "gptq"` stores zero - 1 (masked to `bits`; loaders add
//! 1 back), `"gptq_v2"` the zero itself. The directory holds `config.json`
//! (with `quantization_config`), `quantize_config.json`, `model.safetensors`
//! (every other tensor in f32), `tokenizer.json` and `generation_config.json`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{file_err, Error, Result};
use crate::tensors::{Out, Reader};

pub const QUANTIZE_CONFIG: &str = "quantize_config.json";
pub const WEIGHTS: &str = "model.safetensors";

/// The decoder's linears per layer, in GPTQ's true-sequential order: each
/// group is quantized on the inputs the earlier groups' quantized outputs give.
pub const SEQUENTIAL: [&[(&str, &str)]; 4] = [
    &[
        ("self_attn", "q_proj"),
        ("self_attn", "k_proj"),
        ("self_attn", "v_proj"),
    ],
    &[("self_attn", "o_proj")],
    &[("mlp", "gate_proj"), ("mlp", "up_proj")],
    &[("mlp", "down_proj")],
];

/// The HF prefixes of the decoder's linears (`model.layers.0.self_attn.q_proj`, ...).
pub fn linear_prefixes(layers: usize) -> Vec<String> {
    (0..layers)
        .flat_map(|l| {
            SEQUENTIAL
                .iter()
                .flat_map(|s| s.iter())
                .map(move |(block, name)| format!("model.layers.{l}.{block}.{name}"))
        })
        .collect()
}

/// Packs `values` (each below 2^bits) into 32-bit words, LSB first.
pub fn pack_stream(values: &[u32], bits: u32) -> Vec<u32> {
    let total = values.len() * bits as usize;
    let mut words = vec![0u32; total.div_ceil(32)];
    for (k, &v) in values.iter().enumerate() {
        let bit = k * bits as usize;
        let (w, off) = (bit / 32, bit % 32);
        words[w] |= v << off;
        if off + bits as usize > 32 {
            words[w + 1] |= v >> (32 - off);
        }
    }
    words
}

/// The first `n` values of a packed stream.
pub fn unpack_stream(words: &[u32], bits: u32, n: usize) -> Vec<u32> {
    let mask = ((1u64 << bits) - 1) as u32;
    (0..n)
        .map(|k| {
            let bit = k * bits as usize;
            let (w, off) = (bit / 32, bit % 32);
            let mut v = words[w] >> off;
            if off + bits as usize > 32 {
                v |= words[w + 1] << (32 - off);
            }
            v & mask
        })
        .collect()
}

fn check_multiple(n: usize, bits: u32, what: &str) -> Result<usize> {
    if !(n * bits as usize).is_multiple_of(32) {
        return Err(Error::Invalid(format!(
            "{what} {n} x {bits} bits is not a whole number of 32-bit words"
        )));
    }
    Ok(n * bits as usize / 32)
}

/// qweight [in * bits / 32, out] (row-major) from codes [out, in].
pub fn pack_qweight(codes: &[u32], out: usize, inp: usize, bits: u32) -> Result<Vec<i32>> {
    let words = check_multiple(inp, bits, "input width")?;
    let mut q = vec![0i32; words * out];
    for n in 0..out {
        for (w, v) in pack_stream(&codes[n * inp..(n + 1) * inp], bits)
            .into_iter()
            .enumerate()
        {
            q[w * out + n] = v as i32;
        }
    }
    Ok(q)
}

/// Codes [out, in] from qweight.
pub fn unpack_qweight(qweight: &[i32], out: usize, inp: usize, bits: u32) -> Result<Vec<u32>> {
    let words = check_multiple(inp, bits, "input width")?;
    let mut codes = vec![0u32; out * inp];
    for n in 0..out {
        let col: Vec<u32> = (0..words).map(|w| qweight[w * out + n] as u32).collect();
        codes[n * inp..(n + 1) * inp].copy_from_slice(&unpack_stream(&col, bits, inp));
    }
    Ok(codes)
}

/// qzeros [groups, out * bits / 32] from zero points [out, groups]; `v1`:
/// the "gptq" format's zero - 1.
pub fn pack_qzeros(zeros: &[u32], out: usize, groups: usize, bits: u32, v1: bool) -> Result<Vec<i32>> {
    let words = check_multiple(out, bits, "output width")?;
    let mask = ((1u64 << bits) - 1) as u32;
    let mut q = Vec::with_capacity(groups * words);
    for g in 0..groups {
        let row: Vec<u32> = (0..out)
            .map(|n| {
                let z = zeros[n * groups + g];
                if v1 {
                    z.wrapping_sub(1) & mask
                } else {
                    z
                }
            })
            .collect();
        q.extend(pack_stream(&row, bits).into_iter().map(|v| v as i32));
    }
    Ok(q)
}

/// Zero points [out, groups] from qzeros.
pub fn unpack_qzeros(qzeros: &[i32], out: usize, groups: usize, bits: u32, v1: bool) -> Result<Vec<u32>> {
    let words = check_multiple(out, bits, "output width")?;
    let mut z = vec![0u32; out * groups];
    for g in 0..groups {
        let row: Vec<u32> = qzeros[g * words..(g + 1) * words].iter().map(|&v| v as u32).collect();
        for (n, v) in unpack_stream(&row, bits, out).into_iter().enumerate() {
            z[n * groups + g] = if v1 { v + 1 } else { v };
        }
    }
    Ok(z)
}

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
    /// Reads `quantize_config.json`, naming the file and the field on errors.
    pub fn load(dir: &Path) -> Result<Self> {
        crate::config::load(&dir.join(QUANTIZE_CONFIG))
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

/// The module a tensor belongs to: its name without the last component
/// (`model.layers.0.mlp.up_proj` for `model.layers.0.mlp.up_proj.qweight`).
pub fn module_of(name: &str) -> &str {
    name.rsplit_once('.').map(|(p, _)| p).unwrap_or("")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pack_unpack_round_trips_for_2_3_4_8_bits() {
        let mut state = 5u64;
        let mut next = |max: u32| {
            state = crate::seeds::derive(state, &[]);
            (state % max as u64) as u32
        };
        for bits in [2u32, 3, 4, 8] {
            let (out, inp, groups) = (64, 96, 3);
            let max = 1u32 << bits;
            let codes: Vec<u32> = (0..out * inp).map(|_| next(max)).collect();
            let q = pack_qweight(&codes, out, inp, bits).unwrap();
            assert_eq!(q.len(), inp * bits as usize / 32 * out);
            assert_eq!(unpack_qweight(&q, out, inp, bits).unwrap(), codes, "{bits} bits");
            // v2 keeps any zero; v1 keeps 1..=max (0 would wrap).
            let zeros: Vec<u32> = (0..out * groups).map(|_| 1 + next(max - 1)).collect();
            for v1 in [false, true] {
                let qz = pack_qzeros(&zeros, out, groups, bits, v1).unwrap();
                assert_eq!(unpack_qzeros(&qz, out, groups, bits, v1).unwrap(), zeros);
            }
        }
        assert!(pack_qweight(&[0; 10], 1, 10, 4).is_err());
    }

    #[test]
    fn four_bit_values_sit_lsb_first() {
        let w = pack_stream(&[1, 2, 3, 4, 5, 6, 7, 8], 4);
        assert_eq!(w, vec![0x8765_4321]);
    }
}
