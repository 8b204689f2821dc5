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
//! Linear algebra in f32 as the reference (faer: blocked GEMM, Cholesky,
//! triangular inverse; runtime SIMD; rayon). Round-to-nearest with the same quantizer is [`rtn`].

use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::{cholesky_in_place, cholesky_in_place_scratch};
use faer::linalg::matmul::matmul;
use faer::linalg::matmul::triangular::{self, BlockStructure};
use faer::linalg::triangular_inverse::invert_lower_triangular;
use faer::prelude::*;
use faer::{Accum, Par};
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
        use bevpilot_core::config::{check_unit, FieldError};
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
        check_unit("damp_percent", self.damp_percent)?;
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

/// The Hessian H = 2/N sum x x^T of one layer's inputs (N sequences),
/// accumulated one sequence at a time as the reference's `add_batch`.
///
/// Stored as f32, as the reference keeps it: the lower triangle of the
/// running sum sum x x^T (column-major [cols, cols]; the strict upper part is
/// not kept), and the weight 2/N that turns it into H. Each sequence adds
/// X^T X's lower triangle as blocked matrix products (faer's GEMM, runtime
/// SIMD, rayon), so memory stays at the Hessian plus the sequence fed.
#[derive(Debug, Clone)]
pub struct Hessian {
    pub cols: usize,
    sum: Vec<f32>,
    weight: f32,
    pub samples: usize,
}

/// From this width on, the sequence is copied column-major before the
/// product: faer's GEMM packs a column-major right-hand side faster, which
/// pays for the copy at wide layers and not at narrow ones (timed on the
/// product alone, 2048-token sequences, 2 threads: at 256 and 512 columns
/// the row-major original was 1.3-2x faster, from 1024 on the copy 8-15 %).
const COPY_FROM_COLS: usize = 1024;

/// faer's parallelism: the current rayon pool.
fn par() -> Par {
    Par::rayon(0)
}

impl Hessian {
    pub fn new(cols: usize) -> Self {
        Self {
            cols,
            sum: vec![0.0; cols * cols],
            weight: 0.0,
            samples: 0,
        }
    }

    /// A Hessian given whole: `h` [cols, cols], symmetric.
    pub fn from_matrix(cols: usize, h: Vec<f32>) -> Self {
        assert_eq!(h.len(), cols * cols, "a {cols} x {cols} Hessian");
        Self {
            cols,
            sum: h,
            weight: 1.0,
            samples: 1,
        }
    }

    /// Adds one sequence `x` [tokens, cols] (row-major).
    pub fn add_sequence(&mut self, x: &[f32]) {
        let n = self.cols;
        let t = x.len() / n;
        self.samples += 1;
        self.weight = 2.0 / self.samples as f32;
        let xm = MatRef::from_row_major_slice(&x[..t * n], t, n); // [t, n]
        let copy = (n >= COPY_FROM_COLS).then(|| column_major(&x[..t * n], t, n));
        let rhs = match &copy {
            Some(xc) => MatRef::from_column_major_slice(xc, t, n),
            None => xm,
        };
        // sum += X^T X, the lower triangle only (faer's triangular product:
        // blocked GEMM on the blocks under the diagonal, half the work of
        // the square).
        triangular::matmul(
            MatMut::from_column_major_slice_mut(&mut self.sum, n, n),
            BlockStructure::TriangularLower,
            Accum::Add,
            xm.transpose(),
            BlockStructure::Rectangular,
            rhs,
            BlockStructure::Rectangular,
            1.0,
            par(),
        );
    }

    /// H_ij.
    pub fn get(&self, i: usize, j: usize) -> f32 {
        let (r, c) = if i >= j { (i, j) } else { (j, i) };
        self.weight * self.sum[c * self.cols + r]
    }

    /// The whole matrix, row-major (symmetric, so column-major alike).
    pub fn to_matrix(&self) -> Vec<f32> {
        let n = self.cols;
        let mut m = vec![0.0; n * n];
        m.par_chunks_mut(n).enumerate().for_each(|(i, row)| {
            for (j, v) in row.iter_mut().enumerate() {
                *v = self.get(i, j);
            }
        });
        m
    }
}

/// `x` [t, n] row-major copied column-major, in tiles of 64 columns.
fn column_major(x: &[f32], t: usize, n: usize) -> Vec<f32> {
    const TILE: usize = 64;
    let mut xc = vec![0.0f32; t * n];
    xc.par_chunks_mut(t * TILE).enumerate().for_each(|(k, cols)| {
        let c0 = k * TILE;
        let w = cols.len() / t;
        for r in 0..t {
            let row = &x[r * n + c0..r * n + c0 + w];
            for (c, &v) in row.iter().enumerate() {
                cols[c * t + r] = v;
            }
        }
    });
    xc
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
    let groups: Vec<Params> = (0..cols / gl)
        .map(|g| find_params(spec, w, rows, cols, g * gl, (g + 1) * gl))
        .collect();
    let g_idx: Vec<u32> = (0..cols).map(|c| (c / gl) as u32).collect();
    Ok(assemble(w, rows, cols, &groups, g_idx, spec, None))
}

/// Codes and values of `w` (original order) under per-column groups.
fn assemble(
    w: &[f32],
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
            let q = code(w[r * cols + c] as f64, p.scale[r], p.zero[r], maxq);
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

/// The upper Cholesky factor U of (H + damp I)^-1 (U^T U = H^-1) of the
/// permuted Hessian `hp(i, j)`, as the lower-triangular matrix `V` it is the
/// reversal of: U_ij = V_{n-1-i, n-1-j}. One Cholesky factorisation and one
/// triangular inverse: with J the reversal, J H J = L L^T gives
/// H = (J L J)(J L J)^T with J L J upper, so U = (J L J)^-1 = J L^-1 J.
/// The damping rises tenfold (from at least 1 %) until the factorisation
/// succeeds.
fn inverse_factor(n: usize, hp: &(dyn Fn(usize, usize) -> f32 + Sync), damp_percent: f64) -> Result<(Mat<f32>, f64)> {
    let mean_diag = (0..n).map(|i| hp(i, i) as f64).sum::<f64>() / n as f64;
    let mut damp = damp_percent;
    let mut stack = MemBuffer::new(cholesky_in_place_scratch::<f32>(n, par(), Default::default()));
    for _ in 0..8 {
        // M = J (H + damp I) J, lower triangle, column-major.
        let add = (damp * mean_diag) as f32;
        let mut m = vec![0.0f32; n * n];
        m.par_chunks_mut(n).enumerate().for_each(|(b, col)| {
            for (a, v) in col.iter_mut().enumerate().skip(b) {
                *v = hp(n - 1 - a, n - 1 - b) + if a == b { add } else { 0.0 };
            }
        });
        let mut mm = MatMut::from_column_major_slice_mut(&mut m, n, n);
        let ok = cholesky_in_place(
            mm.rb_mut(),
            Default::default(),
            par(),
            MemStack::new(&mut stack),
            Default::default(),
        )
        .is_ok();
        if ok {
            let mut v = Mat::<f32>::zeros(n, n);
            invert_lower_triangular(v.as_mut(), mm.rb(), par());
            return Ok((v, damp));
        }
        damp = (damp * 10.0).max(0.01);
    }
    Err(Error::Invalid(format!(
        "the Hessian stays singular up to damping {damp}: the calibration inputs do not span the layer"
    )))
}

/// GPTQ of `w` [rows, cols] (PyTorch layout [out, in]) with Hessian `h`.
///
/// f32 arithmetic as the reference; the codes and values in f64. Within a
/// block every row runs on its own (rows in parallel); the block's errors
/// reach the later columns as one matrix product.
pub fn gptq(w: &[f32], rows: usize, cols: usize, h: &Hessian, cfg: &GptqConfig) -> Result<Quantized> {
    check_weights(w, rows, cols)?;
    if h.cols != cols {
        return Err(Error::Invalid(format!(
            "the Hessian is {0} x {0}, the weight has {cols} input columns",
            h.cols
        )));
    }
    let n = cols;
    let gl = cfg.group_len(cols)?;
    let spec = cfg.spec();
    let maxq = spec.maxq();
    // Per-row parameters over the whole row come from the weights as given.
    let current = find_params(spec, w, rows, cols, 0, cols);
    let dead: Vec<bool> = (0..n).map(|i| h.get(i, i) == 0.0).collect();
    let hd = |i: usize, j: usize| -> f32 {
        if i == j && dead[i] {
            1.0
        } else {
            h.get(i, j)
        }
    };
    let mut wz = w.to_vec();
    for r in 0..rows {
        for (c, _) in dead.iter().enumerate().filter(|(_, d)| **d) {
            wz[r * cols + c] = 0.0;
        }
    }
    let static_groups: Vec<Params> = if cfg.static_groups {
        (0..cols / gl)
            .map(|g| find_params(spec, &wz, rows, cols, g * gl, (g + 1) * gl))
            .collect()
    } else {
        Vec::new()
    };
    // perm[p] = original column quantized at position p.
    let mut perm: Vec<usize> = (0..cols).collect();
    if cfg.desc_act {
        // Stable descending sort, as torch.argsort(descending=True) on ties in practice.
        perm.sort_by(|&a, &b| hd(b, b).total_cmp(&hd(a, a)));
    }
    let mut wm = vec![0.0f32; rows * cols]; // [rows, cols], permuted
    wm.par_chunks_mut(cols).enumerate().for_each(|(r, row)| {
        for (p, v) in row.iter_mut().enumerate() {
            *v = wz[r * cols + perm[p]];
        }
    });
    drop(wz);
    let (v, damp_used) = inverse_factor(n, &|i, j| hd(perm[i], perm[j]), cfg.damp_percent)?;
    let u = |i: usize, j: usize| v[(n - 1 - i, n - 1 - j)]; // U_ij, i <= j
    let grouped = cfg.group_size != -1;
    let mut q = vec![0u8; rows * cols]; // codes, permuted order
    let mut found: Vec<Params> = Vec::new(); // groups met in order (dynamic groups)
    let mut col_group = vec![0usize; cols]; // permuted position -> index into found / static
    let bs = cfg.block_size.max(1);
    for i1 in (0..cols).step_by(bs) {
        let i2 = (i1 + bs).min(cols);
        let count = i2 - i1;
        let width = n - i1;
        // U[i1..i2, i1..] as a row-major [count, width] block.
        let mut ub = vec![0.0f32; count * width];
        ub.par_chunks_mut(width).enumerate().for_each(|(k, row)| {
            for (jj, x) in row.iter_mut().enumerate().skip(k) {
                *x = u(i1 + k, i1 + jj);
            }
        });
        // Each column's quantizer.
        for col in i1..i2 {
            if !grouped {
                continue;
            }
            if cfg.static_groups {
                col_group[col] = perm[col] / gl;
            } else {
                if col % gl == 0 {
                    // From the weights as of this block's start, as the reference.
                    found.push(find_params(spec, &wm, rows, cols, col, col + gl));
                }
                col_group[col] = found.len() - 1;
            }
        }
        let params: Vec<&Params> = (i1..i2)
            .map(|col| match (grouped, cfg.static_groups) {
                (false, _) => &current,
                (true, true) => &static_groups[col_group[col]],
                (true, false) => &found[col_group[col]],
            })
            .collect();
        let mut err1 = vec![0.0f32; rows * count]; // [rows, count]
        wm.par_chunks_mut(cols)
            .zip(err1.par_chunks_mut(count))
            .zip(q.par_chunks_mut(cols))
            .enumerate()
            .for_each(|(r, ((wrow, erow), qrow))| {
                let w1 = &mut wrow[i1..i2];
                for i in 0..count {
                    let p = params[i];
                    let x = w1[i] as f64;
                    let c = code(x, p.scale[r], p.zero[r], maxq);
                    qrow[i1 + i] = c as u8;
                    let urow = &ub[i * width..i * width + count];
                    let e = ((x - value(c, p.scale[r], p.zero[r])) / urow[i] as f64) as f32;
                    erow[i] = e;
                    for (wj, &uj) in w1[i + 1..].iter_mut().zip(&urow[i + 1..]) {
                        *wj -= e * uj;
                    }
                }
            });
        if i2 < cols {
            // Lazy update of the columns after the block: W[:, i2:] -= Err1 U[i1:i2, i2:].
            let wall = MatMut::from_row_major_slice_mut(&mut wm, rows, cols);
            let rest = wall.submatrix_mut(0, i2, rows, cols - i2);
            let e = MatRef::from_row_major_slice(&err1, rows, count);
            let ur = MatRef::from_row_major_slice(&ub, count, width).submatrix(0, count, count, cols - i2);
            matmul(rest, Accum::Add, e, ur, -1.0, par());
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
            let k = q[r * cols + p] as f64;
            codes[r * cols + c] = k as u32;
            deq[r * cols + c] = value(k, groups[g].scale[r], groups[g].zero[r]);
        }
    }
    Ok(finish(rows, cols, codes, deq, &groups, g_idx, Some(damp_used)))
}

/// D = W - Q as f64 [rows, cols].
fn difference(w: &[f32], deq: &[f64]) -> Vec<f64> {
    w.iter().zip(deq).map(|(&a, &b)| a as f64 - b).collect()
}

/// sum over the rows of X [tokens, cols] of ((W - Q) x)^2, as matrix
/// products over chunks of tokens (f64).
pub fn output_sq_error(w: &[f32], deq: &[f64], rows: usize, cols: usize, x: &[f32]) -> f64 {
    const CHUNK: usize = 1024;
    let d = difference(w, deq);
    let dm = MatRef::from_row_major_slice(&d, rows, cols);
    let mut total = 0.0;
    for xc in x.chunks(CHUNK * cols) {
        let t = xc.len() / cols;
        let x64: Vec<f64> = xc.iter().map(|&v| v as f64).collect();
        let xm = MatRef::from_row_major_slice(&x64, t, cols);
        let mut e = Mat::<f64>::zeros(t, rows);
        matmul(e.as_mut(), Accum::Replace, xm, dm.transpose(), 1.0, par());
        total += e.col_iter().map(|c| c.iter().map(|v| v * v).sum::<f64>()).sum::<f64>();
    }
    total
}

/// sum over the rows of d H d^T with d = W - Q: the output error under H
/// (2/N times the X-based error when H = 2/N sum x x^T).
pub fn hessian_sq_error(w: &[f32], deq: &[f64], rows: usize, cols: usize, h: &Hessian) -> f64 {
    let d = difference(w, deq);
    let dm = MatRef::from_row_major_slice(&d, rows, cols);
    let hm: Vec<f64> = h.to_matrix().iter().map(|&v| v as f64).collect();
    let hm = MatRef::from_row_major_slice(&hm, cols, cols);
    let mut e = Mat::<f64>::zeros(rows, cols);
    matmul(e.as_mut(), Accum::Replace, dm, hm, 1.0, par());
    (0..rows)
        .map(|r| (0..cols).map(|c| e[(r, c)] * d[r * cols + c]).sum::<f64>())
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_singular_hessian_raises_the_damping_instead_of_failing() {
        // Two identical inputs: H = [[1, 1], [1, 1]] is singular.
        let h = Hessian::from_matrix(2, vec![1.0, 1.0, 1.0, 1.0]);
        let cfg = GptqConfig {
            group_size: -1,
            damp_percent: 0.0,
            ..GptqConfig::default()
        };
        let q = gptq(&[0.3, -0.7, 1.1, 0.2], 2, 2, &h, &cfg).unwrap();
        assert!(q.damp_used.unwrap() > 0.0, "{:?}", q.damp_used);
    }

    #[test]
    fn the_hessian_is_two_over_n_times_the_sum_of_x_xt_on_both_product_paths() {
        // One width under COPY_FROM_COLS (the row-major product), one at it
        // (the column-major copy); two sequences of different lengths.
        for n in [37, COPY_FROM_COLS] {
            let seqs: Vec<Vec<f32>> = [5usize, 3]
                .iter()
                .enumerate()
                .map(|(s, &t)| (0..t * n).map(|i| ((i * 7 + s * 13) % 11) as f32 - 5.0).collect())
                .collect();
            let mut h = Hessian::new(n);
            seqs.iter().for_each(|x| h.add_sequence(x));
            for (i, j) in [(0, 0), (n - 1, 0), (0, n - 1), (n / 2, n / 3), (n - 1, n - 1)] {
                let sum: f64 = seqs
                    .iter()
                    .flat_map(|x| x.chunks(n).map(|r| r[i] as f64 * r[j] as f64))
                    .sum();
                let want = 2.0 / seqs.len() as f64 * sum;
                assert_eq!(h.get(i, j) as f64, want, "n {n}: H[{i}, {j}]");
            }
        }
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
