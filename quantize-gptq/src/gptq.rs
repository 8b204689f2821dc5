//! GPTQ (Frantar et al. 2022) for one linear layer, as the reference
//! implementation (IST-DASLab `gptq.py`, AutoGPTQ `fasterquant`):
//!
//!   H = 2/N sum_x x x^T (N = sequences fed), dead columns (H_ii = 0) get
//!   H_ii = 1 and W_:,i = 0; optional act-order (columns by descending H_ii);
//!   H += damp * mean(diag H) I; Hinv = upper Cholesky factor of H^-1;
//!   columns in blocks of 128: quantize column i, spread its error
//!   (w - q) / Hinv_ii over the block's later columns along Hinv's row i,
//!   and the block's errors over the remaining columns at the block's end.
//!
//! Groups of `group_size` columns get their own scale and zero, found when
//! the first column of a group is reached (from the weights as updated so
//! far), or all up front from the original weights (`static_groups`).
//! Linear algebra in f64. Round-to-nearest with the same quantizer is [`rtn`].

use nalgebra::DMatrix;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::quant::{code, find_params, value, Params, QuantSpec};

/// GPTQ's settings (AutoGPTQ's `quantize_config.json` names).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GptqConfig {
    pub bits: u32,
    /// Columns per group; -1: one group per row.
    pub group_size: i64,
    pub sym: bool,
    /// Act-order: quantize columns by descending Hessian diagonal.
    pub desc_act: bool,
    pub static_groups: bool,
    /// Damping as a fraction of the mean Hessian diagonal.
    pub damp_percent: f64,
    pub block_size: usize,
}

impl Default for GptqConfig {
    /// The study's setting: 4-bit, asymmetric, groups of 128.
    fn default() -> Self {
        Self {
            bits: 4,
            group_size: 128,
            sym: false,
            desc_act: false,
            static_groups: false,
            damp_percent: 0.01,
            block_size: 128,
        }
    }
}

impl bevpilot_core::config::Validate for GptqConfig {
    fn validate(&self) -> std::result::Result<(), bevpilot_core::config::FieldError> {
        use bevpilot_core::config::FieldError;
        if ![2, 3, 4, 8].contains(&self.bits) {
            return Err(FieldError::new(
                "bits",
                format!("must be 2, 3, 4 or 8, got {}", self.bits),
            ));
        }
        if self.group_size != -1 && self.group_size <= 0 {
            return Err(FieldError::new(
                "group_size",
                format!("must be -1 (one group per row) or positive, got {}", self.group_size),
            ));
        }
        if !(self.damp_percent >= 0.0 && self.damp_percent <= 1.0) {
            return Err(FieldError::new(
                "damp_percent",
                format!("must be in [0, 1], got {}", self.damp_percent),
            ));
        }
        if self.block_size == 0 {
            return Err(FieldError::new("block_size", "must be at least 1"));
        }
        Ok(())
    }
}

impl GptqConfig {
    pub fn spec(&self) -> QuantSpec {
        QuantSpec {
            bits: self.bits,
            sym: self.sym,
        }
    }

    /// Columns per group for a layer with `cols` inputs; errors unless the
    /// group size divides `cols`.
    pub fn group_len(&self, cols: usize) -> Result<usize> {
        if ![2, 3, 4, 8].contains(&self.bits) {
            return Err(Error::Invalid(format!("bits must be 2, 3, 4 or 8, got {}", self.bits)));
        }
        if self.group_size == -1 {
            return Ok(cols);
        }
        let g = usize::try_from(self.group_size).unwrap_or(0);
        if g == 0 || !cols.is_multiple_of(g) {
            return Err(Error::Invalid(format!(
                "group_size {} does not divide the layer's {cols} input columns (use -1 or a divisor)",
                self.group_size
            )));
        }
        Ok(g)
    }
}

/// The Hessian H = 2/N sum x x^T of one layer's inputs, accumulated one
/// sequence at a time as the reference's `add_batch`.
#[derive(Debug, Clone)]
pub struct Hessian {
    pub cols: usize,
    /// Row-major [cols, cols].
    pub h: Vec<f64>,
    pub samples: usize,
}

impl Hessian {
    pub fn new(cols: usize) -> Self {
        Self {
            cols,
            h: vec![0.0; cols * cols],
            samples: 0,
        }
    }

    /// Adds one sequence `x` [tokens, cols] (row-major).
    pub fn add_sequence(&mut self, x: &[f32]) {
        let n = self.cols;
        let t = x.len() / n;
        let old = self.samples as f64;
        self.samples += 1;
        let keep = old / self.samples as f64;
        let w = 2.0 / self.samples as f64;
        // Column-major copy: xt[i] is input feature i over the tokens.
        let xt: Vec<Vec<f64>> = (0..n).map(|i| (0..t).map(|k| x[k * n + i] as f64).collect()).collect();
        self.h.par_chunks_mut(n).enumerate().for_each(|(i, row)| {
            for j in 0..n {
                let dot: f64 = xt[i].iter().zip(&xt[j]).map(|(a, b)| a * b).sum();
                row[j] = row[j] * keep + w * dot;
            }
        });
    }
}

/// A quantized layer: codes and per-(row, group) parameters in the
/// original column order, and the weight they stand for.
#[derive(Debug, Clone)]
pub struct Quantized {
    pub rows: usize,
    pub cols: usize,
    /// [rows, cols]
    pub codes: Vec<u32>,
    /// [rows, groups]
    pub scale: Vec<f64>,
    /// [rows, groups]
    pub zero: Vec<f64>,
    /// Group of each input column [cols].
    pub g_idx: Vec<u32>,
    pub groups: usize,
    /// scale * (code - zero), [rows, cols]
    pub dequantized: Vec<f64>,
    /// The damping that made the Cholesky factorisation succeed (None for RTN).
    pub damp_used: Option<f64>,
}

/// Collects each group's parameters as [rows, groups].
fn gather(groups: &[Params], rows: usize) -> (Vec<f64>, Vec<f64>) {
    let g = groups.len();
    let (mut s, mut z) = (vec![0.0; rows * g], vec![0.0; rows * g]);
    for (k, p) in groups.iter().enumerate() {
        for r in 0..rows {
            s[r * g + k] = p.scale[r];
            z[r * g + k] = p.zero[r];
        }
    }
    (s, z)
}

/// Round-to-nearest of `w` [rows, cols] with the same quantizer and groups.
pub fn rtn(w: &[f32], rows: usize, cols: usize, cfg: &GptqConfig) -> Result<Quantized> {
    check_weights(w, rows, cols)?;
    let gl = cfg.group_len(cols)?;
    let spec = cfg.spec();
    let wf: Vec<f64> = w.iter().map(|&x| x as f64).collect();
    let groups: Vec<Params> = (0..cols / gl)
        .map(|g| find_params(spec, &wf, rows, cols, g * gl, (g + 1) * gl))
        .collect();
    let g_idx: Vec<u32> = (0..cols).map(|c| (c / gl) as u32).collect();
    Ok(assemble(&wf, rows, cols, &groups, g_idx, spec, None))
}

/// Codes and values of `w` (original order) under per-column groups.
fn assemble(
    w: &[f64],
    rows: usize,
    cols: usize,
    groups: &[Params],
    g_idx: Vec<u32>,
    spec: QuantSpec,
    damp_used: Option<f64>,
) -> Quantized {
    let maxq = spec.maxq();
    let mut codes = vec![0u32; rows * cols];
    let mut deq = vec![0.0; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            let p = &groups[g_idx[c] as usize];
            let q = code(w[r * cols + c], p.scale[r], p.zero[r], maxq);
            codes[r * cols + c] = q as u32;
            deq[r * cols + c] = value(q, p.scale[r], p.zero[r]);
        }
    }
    finish(rows, cols, codes, deq, groups, g_idx, damp_used)
}

/// A `Quantized` from codes and values in the original order.
fn finish(
    rows: usize,
    cols: usize,
    codes: Vec<u32>,
    dequantized: Vec<f64>,
    groups: &[Params],
    g_idx: Vec<u32>,
    damp_used: Option<f64>,
) -> Quantized {
    let (scale, zero) = gather(groups, rows);
    Quantized {
        rows,
        cols,
        codes,
        scale,
        zero,
        g_idx,
        groups: groups.len(),
        dequantized,
        damp_used,
    }
}

fn check_weights(w: &[f32], rows: usize, cols: usize) -> Result<()> {
    if w.len() != rows * cols {
        return Err(Error::Invalid(format!(
            "weight holds {} values, expected {rows} x {cols}",
            w.len()
        )));
    }
    if let Some(i) = w.iter().position(|x| !x.is_finite()) {
        return Err(Error::Invalid(format!(
            "weight value at row {}, column {} is {} (not finite)",
            i / cols,
            i % cols,
            w[i]
        )));
    }
    Ok(())
}

/// The upper Cholesky factor U of (H + damp I)^-1 (U^T U = H^-1), raising
/// the damping tenfold (from at least 1 %) until the factorisation succeeds.
fn inverse_factor(h: &DMatrix<f64>, damp_percent: f64) -> Result<(DMatrix<f64>, f64)> {
    let n = h.nrows();
    let mean_diag = (0..n).map(|i| h[(i, i)]).sum::<f64>() / n as f64;
    let mut damp = damp_percent;
    for _ in 0..8 {
        let mut m = h.clone();
        for i in 0..n {
            m[(i, i)] += damp * mean_diag;
        }
        if let Some(inv) = m.cholesky().map(|c| c.inverse()) {
            if let Some(c) = inv.cholesky() {
                return Ok((c.l().transpose(), damp));
            }
        }
        damp = (damp * 10.0).max(0.01);
    }
    Err(Error::Invalid(format!(
        "the Hessian stays singular up to damping {damp}: the calibration inputs do not span the layer"
    )))
}

/// GPTQ of `w` [rows, cols] (PyTorch layout [out, in]) with Hessian `h`.
pub fn gptq(w: &[f32], rows: usize, cols: usize, h: &Hessian, cfg: &GptqConfig) -> Result<Quantized> {
    check_weights(w, rows, cols)?;
    if h.cols != cols {
        return Err(Error::Invalid(format!(
            "the Hessian is {0} x {0}, the weight has {cols} input columns",
            h.cols
        )));
    }
    let gl = cfg.group_len(cols)?;
    let spec = cfg.spec();
    let maxq = spec.maxq();
    let mut wm: Vec<f64> = w.iter().map(|&x| x as f64).collect();
    let mut hm = DMatrix::from_row_slice(cols, cols, &h.h);
    // Per-row parameters over the whole row come from the weights as given.
    let mut current = find_params(spec, &wm, rows, cols, 0, cols);
    for i in 0..cols {
        if hm[(i, i)] == 0.0 {
            hm[(i, i)] = 1.0;
            for r in 0..rows {
                wm[r * cols + i] = 0.0;
            }
        }
    }
    let static_groups: Vec<Params> = if cfg.static_groups {
        (0..cols / gl)
            .map(|g| find_params(spec, &wm, rows, cols, g * gl, (g + 1) * gl))
            .collect()
    } else {
        Vec::new()
    };
    // perm[p] = original column quantized at position p.
    let mut perm: Vec<usize> = (0..cols).collect();
    if cfg.desc_act {
        // Stable descending sort, as torch.argsort(descending=True) on ties in practice.
        perm.sort_by(|&a, &b| hm[(b, b)].total_cmp(&hm[(a, a)]));
        let wp = wm.clone();
        for r in 0..rows {
            for (p, &c) in perm.iter().enumerate() {
                wm[r * cols + p] = wp[r * cols + c];
            }
        }
        hm = DMatrix::from_fn(cols, cols, |i, j| hm[(perm[i], perm[j])]);
    }
    let (hinv, damp_used) = inverse_factor(&hm, cfg.damp_percent)?;
    let grouped = cfg.group_size != -1;
    let mut q = vec![0.0f64; rows * cols]; // codes, permuted order
    let mut found: Vec<Params> = Vec::new(); // groups met in order (dynamic groups)
    let mut col_group = vec![0usize; cols]; // permuted position -> index into found / static
    let bs = cfg.block_size.max(1);
    for i1 in (0..cols).step_by(bs) {
        let i2 = (i1 + bs).min(cols);
        let count = i2 - i1;
        let mut w1: Vec<f64> = (0..rows)
            .flat_map(|r| wm[r * cols + i1..r * cols + i2].to_vec())
            .collect();
        let mut err1 = vec![0.0f64; rows * count];
        for i in 0..count {
            let col = i1 + i;
            if grouped {
                if cfg.static_groups {
                    col_group[col] = perm[col] / gl;
                    current = static_groups[col_group[col]].clone();
                } else {
                    if col % gl == 0 {
                        // From the weights as of this block's start, as the reference.
                        found.push(find_params(spec, &wm, rows, cols, col, col + gl));
                    }
                    current = found.last().expect("a group was found at column 0").clone();
                    col_group[col] = found.len() - 1;
                }
            }
            let d = hinv[(col, col)];
            for r in 0..rows {
                let x = w1[r * count + i];
                let c = code(x, current.scale[r], current.zero[r], maxq);
                q[r * cols + col] = c;
                let e = (x - value(c, current.scale[r], current.zero[r])) / d;
                err1[r * count + i] = e;
                for j in i..count {
                    w1[r * count + j] -= e * hinv[(col, i1 + j)];
                }
            }
        }
        if i2 < cols {
            // Lazy update of the columns after the block.
            wm.par_chunks_mut(cols).enumerate().for_each(|(r, row)| {
                for (i, &e) in err1[r * count..(r + 1) * count].iter().enumerate() {
                    if e != 0.0 {
                        for c in i2..cols {
                            row[c] -= e * hinv[(i1 + i, c)];
                        }
                    }
                }
            });
        }
    }
    // Back to the original column order.
    let groups: Vec<Params> = if !grouped {
        vec![current]
    } else if cfg.static_groups {
        static_groups
    } else {
        found
    };
    let mut g_idx = vec![0u32; cols];
    let mut codes = vec![0u32; rows * cols];
    let mut deq = vec![0.0; rows * cols];
    for (p, &c) in perm.iter().enumerate() {
        let g = if grouped { col_group[p] } else { 0 };
        g_idx[c] = g as u32;
        for r in 0..rows {
            let k = q[r * cols + p];
            codes[r * cols + c] = k as u32;
            deq[r * cols + c] = value(k, groups[g].scale[r], groups[g].zero[r]);
        }
    }
    Ok(finish(rows, cols, codes, deq, &groups, g_idx, Some(damp_used)))
}

/// sum over the rows of X [tokens, cols] of ((W - Q) x)^2.
pub fn output_sq_error(w: &[f32], deq: &[f64], rows: usize, cols: usize, x: &[f32]) -> f64 {
    let t = x.len() / cols;
    (0..rows)
        .into_par_iter()
        .map(|r| {
            let d: Vec<f64> = (0..cols).map(|c| w[r * cols + c] as f64 - deq[r * cols + c]).collect();
            (0..t)
                .map(|k| {
                    let e: f64 = d
                        .iter()
                        .zip(&x[k * cols..(k + 1) * cols])
                        .map(|(a, &b)| a * b as f64)
                        .sum();
                    e * e
                })
                .sum::<f64>()
        })
        .sum()
}

/// sum over the rows of d H d^T with d = W - Q: the output error under H
/// (2/N times the X-based error when H = 2/N sum x x^T).
pub fn hessian_sq_error(w: &[f32], deq: &[f64], rows: usize, cols: usize, h: &Hessian) -> f64 {
    (0..rows)
        .into_par_iter()
        .map(|r| {
            let d: Vec<f64> = (0..cols).map(|c| w[r * cols + c] as f64 - deq[r * cols + c]).collect();
            (0..cols)
                .map(|i| d[i] * (0..cols).map(|j| h.h[i * cols + j] * d[j]).sum::<f64>())
                .sum::<f64>()
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_singular_hessian_raises_the_damping_instead_of_failing() {
        // Two identical inputs: H = [[1, 1], [1, 1]] is singular.
        let h = Hessian {
            cols: 2,
            h: vec![1.0, 1.0, 1.0, 1.0],
            samples: 1,
        };
        let cfg = GptqConfig {
            group_size: -1,
            damp_percent: 0.0,
            ..GptqConfig::default()
        };
        let q = gptq(&[0.3, -0.7, 1.1, 0.2], 2, 2, &h, &cfg).unwrap();
        assert!(q.damp_used.unwrap() > 0.0, "{:?}", q.damp_used);
    }

    #[test]
    fn bad_shapes_and_values_are_clear_errors() {
        let h = Hessian::new(4);
        let cfg = GptqConfig {
            group_size: 3,
            ..GptqConfig::default()
        };
        let e = gptq(&[0.0; 8], 2, 4, &h, &cfg).unwrap_err().to_string();
        assert!(e.contains("group_size 3") && e.contains("4 input columns"), "{e}");
        let e = rtn(&[0.0, f32::NAN, 0.0, 0.0], 1, 4, &GptqConfig::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("column 1") && e.contains("NaN"), "{e}");
    }
}
