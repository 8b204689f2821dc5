//! `bevpilot quantize-gptq layer`: one linear layer from a safetensors file,
//! a parity check anyone can run against another GPTQ implementation.
//! Input: `W` f32 [out, in] (PyTorch layout) and either `X` f32 [tokens, in]
//! (fed `seq_len` tokens per sequence) or `H` f32 [in, in]. Output:
//! `dequantized` f32 [out, in], `codes` i32 [out, in], `scale` and `zero` f32
//! [out, groups], `g_idx` i32 [in], `output_sq_error` f64 [1] (sum over X of
//! ((W - Q) x)^2; with only H given, sum over rows of d H d^T), and for bit
//! widths that pack, `packed.{qweight,qzeros,scales,g_idx}` in the GPTQ layout.

use std::collections::HashMap;
use std::path::Path;

use crate::error::{io_at, Error, Result};
use crate::gptq::{gptq, hessian_sq_error, output_sq_error, rtn, GptqConfig, Hessian, Quantized};
use bevpilot_core::gptq_format::{pack_qweight, pack_qzeros};
use bevpilot_core::tensors::{serialize, Out, Reader};

/// What a layer run prints.
#[derive(Debug, Clone, PartialEq)]
pub struct LayerReport {
    pub rows: usize,
    pub cols: usize,
    pub groups: usize,
    pub output_sq_error: f64,
    /// The output error of round-to-nearest with the same quantizer.
    pub rtn_sq_error: f64,
    pub damp_used: Option<f64>,
}

/// The layer's weight and Hessian (and X when given).
pub struct LayerInput {
    pub w: Vec<f32>,
    pub rows: usize,
    pub cols: usize,
    pub x: Option<Vec<f32>>,
    pub h: Hessian,
}

pub fn read_input(path: &Path, seq_len: usize) -> Result<LayerInput> {
    let bytes = std::fs::read(path).map_err(io_at(path))?;
    let r = Reader::new(&bytes, path)?;
    let (ws, w) = r.f32("W", 2)?;
    let (rows, cols) = (ws[0], ws[1]);
    let (x, h) = if r.has("X") {
        let (xs, x) = r.f32("X", 2)?;
        if xs[1] != cols {
            return Err(Error::File {
                path: path.into(),
                message: format!("tensor `X`: expected [tokens, {cols}], found {xs:?}"),
            });
        }
        let mut h = Hessian::new(cols);
        let step = if seq_len == 0 { xs[0] } else { seq_len };
        for chunk in x.chunks(step.max(1) * cols) {
            h.add_sequence(chunk);
        }
        (Some(x), h)
    } else if r.has("H") {
        let (hs, hv) = r.f32("H", 2)?;
        if hs != [cols, cols] {
            return Err(Error::File {
                path: path.into(),
                message: format!("tensor `H`: expected [{cols}, {cols}], found {hs:?}"),
            });
        }
        let h = Hessian::from_matrix(cols, hv);
        (None, h)
    } else {
        return Err(Error::File {
            path: path.into(),
            message: "needs tensor `X` [tokens, in] or `H` [in, in] beside `W`".into(),
        });
    };
    Ok(LayerInput { w, rows, cols, x, h })
}

fn error_of(input: &LayerInput, q: &Quantized) -> f64 {
    match &input.x {
        Some(x) => output_sq_error(&input.w, &q.dequantized, input.rows, input.cols, x),
        None => hessian_sq_error(&input.w, &q.dequantized, input.rows, input.cols, &input.h),
    }
}

/// Quantizes the layer in `input_path` and writes the result to `out`.
pub fn run(input_path: &Path, out: &Path, cfg: &GptqConfig, use_rtn: bool, seq_len: usize) -> Result<LayerReport> {
    let input = read_input(input_path, seq_len)?;
    let (rows, cols) = (input.rows, input.cols);
    let base = rtn(&input.w, rows, cols, cfg)?;
    let q = if use_rtn {
        base.clone()
    } else {
        gptq(&input.w, rows, cols, &input.h, cfg)?
    };
    let err = error_of(&input, &q);
    let g = q.groups;
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let mut t = vec![
        Out::f32("dequantized", vec![rows, cols], &f32s(&q.dequantized)),
        Out::i32(
            "codes",
            vec![rows, cols],
            &q.codes.iter().map(|&c| c as i32).collect::<Vec<_>>(),
        ),
        Out::f32("scale", vec![rows, g], &f32s(&q.scale)),
        Out::f32("zero", vec![rows, g], &f32s(&q.zero)),
        Out::i32(
            "g_idx",
            vec![cols],
            &q.g_idx.iter().map(|&c| c as i32).collect::<Vec<_>>(),
        ),
        Out::f64("output_sq_error", vec![1], &[err]),
    ];
    if let (Ok(qw), Ok(qz)) = (
        pack_qweight(&q.codes, rows, cols, cfg.bits),
        pack_qzeros(&zeros_u32(&q), rows, g, cfg.bits, true),
    ) {
        t.push(Out::i32(
            "packed.qweight",
            vec![cols * cfg.bits as usize / 32, rows],
            &qw,
        ));
        t.push(Out::i32("packed.qzeros", vec![g, rows * cfg.bits as usize / 32], &qz));
        t.push(Out::f16("packed.scales", vec![g, rows], &scales_f16(&q)));
        t.push(Out::i32(
            "packed.g_idx",
            vec![cols],
            &q.g_idx.iter().map(|&c| c as i32).collect::<Vec<_>>(),
        ));
    }
    let meta = HashMap::from([(
        "config".to_string(),
        serde_json::to_string(cfg).expect("config serialises"),
    )]);
    let bytes = serialize(&t, meta, out)?;
    bevpilot_core::io::write_atomic(out, &bytes)?;
    Ok(LayerReport {
        rows,
        cols,
        groups: g,
        output_sq_error: err,
        rtn_sq_error: error_of(&input, &base),
        damp_used: q.damp_used,
    })
}

/// Zero points as integers [rows, groups].
pub fn zeros_u32(q: &Quantized) -> Vec<u32> {
    q.zero.iter().map(|&z| z as u32).collect()
}

/// Scales as f16, transposed to the checkpoint's [groups, rows].
pub fn scales_f16(q: &Quantized) -> Vec<half::f16> {
    let (rows, g) = (q.rows, q.groups);
    (0..g * rows)
        .map(|i| half::f16::from_f64(q.scale[(i % rows) * g + i / rows]))
        .collect()
}
