//! Matrix kernels of the CPU engine: y [m, n] = x [m, k] W^T for W [n, k]
//! held in f32 or in 4-bit codes with a scale and zero point per (row,
//! group). Runtime CPU-feature dispatch (AVX2 + FMA, else portable); rayon
//! splits the work when it is large enough to pay for the hand-off.
//!
//! f32 weights are held k-major ([k, n]): each input value is broadcast
//! against a row of W^T into tiles of 4 inputs x 16 outputs (no horizontal
//! sums). Int4 prefill (several input rows) dequantizes the weight once into
//! that layout and runs the same kernel; Int4 decoding (one input row)
//! unpacks the codes in registers, a row of W at a time. `matmul_f32` (W
//! row-major, dot products over 2 x 4 tiles) serves the tied output head and
//! attention.
//!
//! Int4 layout (repacked at load from the GPTQ tensors): per row, the codes
//! in chunks of 32, byte j of a chunk holding code j (low nibble) and code
//! j + 16 (high nibble), so a vector of bytes unpacks into two runs of 16
//! consecutive codes. Per (row, group): `scale` and `min` = scale * zero, so
//!   y = sum_g scale_g * (sum_{k in g} code_k x_k) - min_g * (sum_{k in g} x_k).
//! Act-order checkpoints (groups not contiguous in k) get their columns
//! permuted at load so that groups are contiguous; inputs are gathered
//! through the same permutation.

use rayon::prelude::*;

/// Which instruction set the kernels use, detected once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512F (with AVX2 + FMA for the kernels that have no 512-bit form).
    Avx512,
    Avx2Fma,
    Portable,
}

impl Isa {
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            let avx2 = std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma");
            if avx2 && std::arch::is_x86_feature_detected!("avx512f") {
                return Self::Avx512;
            }
            if avx2 {
                return Self::Avx2Fma;
            }
        }
        Self::Portable
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Avx512 => "avx512",
            Self::Avx2Fma => "avx2+fma",
            Self::Portable => "portable",
        }
    }
}

/// An f32 weight, held transposed ([k, n], k-major) for the broadcast kernel.
#[derive(Debug, Clone)]
pub struct F32Matrix {
    pub n: usize,
    pub k: usize,
    /// [k, n]
    pub wt: Vec<f32>,
}

impl F32Matrix {
    /// From a row-major W [n, k].
    pub fn new(n: usize, k: usize, w: &[f32]) -> Self {
        let mut wt = vec![0.0f32; n * k];
        for r in 0..n {
            for c in 0..k {
                wt[c * n + r] = w[r * k + c];
            }
        }
        Self { n, k, wt }
    }
}

/// A 4-bit weight [n, k] in the engine's layout.
#[derive(Debug, Clone)]
pub struct Int4Matrix {
    pub n: usize,
    pub k: usize,
    pub group: usize,
    /// [n, k / 2] bytes, chunked as the module docs say.
    pub codes: Vec<u8>,
    /// [n, k / group]
    pub scale: Vec<f32>,
    /// [n, k / group], scale * zero
    pub min: Vec<f32>,
    /// Input column of each position (None: identity).
    pub perm: Option<Vec<u32>>,
}

impl Int4Matrix {
    /// From codes [n, k] (original column order), zeros and scales [n, groups]
    /// and each column's group `g_idx`. `k` must be a multiple of 32 and
    /// every group must hold the same number of columns.
    pub fn new(n: usize, k: usize, codes: &[u32], scale: &[f32], zero: &[f32], g_idx: &[u32]) -> Self {
        let groups = scale.len() / n;
        let group = k / groups;
        assert!(
            k.is_multiple_of(32) && group.is_multiple_of(32),
            "Int4 kernels need k and the group size to be multiples of 32"
        );
        let contiguous = g_idx.iter().enumerate().all(|(c, &g)| g as usize == c / group);
        let perm: Option<Vec<u32>> = (!contiguous).then(|| {
            let mut p: Vec<u32> = (0..k as u32).collect();
            p.sort_by_key(|&c| g_idx[c as usize]);
            p
        });
        let col = |i: usize| perm.as_ref().map(|p| p[i] as usize).unwrap_or(i);
        let mut packed = vec![0u8; n * k / 2];
        for r in 0..n {
            for c0 in (0..k).step_by(32) {
                for j in 0..16 {
                    let lo = codes[r * k + col(c0 + j)] as u8 & 15;
                    let hi = codes[r * k + col(c0 + j + 16)] as u8 & 15;
                    packed[r * k / 2 + c0 / 2 + j] = lo | (hi << 4);
                }
            }
        }
        let min = scale.iter().zip(zero).map(|(s, z)| s * z).collect();
        Self {
            n,
            k,
            group,
            codes: packed,
            scale: scale.to_vec(),
            min,
            perm,
        }
    }

    pub fn bytes(&self) -> usize {
        self.codes.len() + 4 * (self.scale.len() + self.min.len()) + 4 * self.perm.as_ref().map_or(0, Vec::len)
    }

    /// Rows r0..r0 + cols dequantized into a k-major panel [k, cols]
    /// (positions permuted).
    fn dequant_panel(&self, r0: usize, cols: usize, row: &mut [f32], panel: &mut [f32]) {
        for j in 0..cols {
            self.dequant_row(r0 + j, row);
            for (c, &v) in row.iter().enumerate() {
                panel[c * cols + j] = v;
            }
        }
    }

    /// Row r dequantized into `out` [k] (positions in the permuted order).
    fn dequant_row(&self, r: usize, out: &mut [f32]) {
        let g_per_row = self.k / self.group;
        let bytes = &self.codes[r * self.k / 2..(r + 1) * self.k / 2];
        for c0 in (0..self.k).step_by(32) {
            let g = r * g_per_row + c0 / self.group;
            let (s, m) = (self.scale[g], self.min[g]);
            for j in 0..16 {
                let b = bytes[c0 / 2 + j];
                out[c0 + j] = s * (b & 15) as f32 - m;
                out[c0 + j + 16] = s * (b >> 4) as f32 - m;
            }
        }
    }
}

/// A weight in either form.
#[derive(Debug, Clone)]
pub enum Weight {
    F32(F32Matrix),
    Int4(Int4Matrix),
}

impl Weight {
    pub fn n(&self) -> usize {
        match self {
            Self::F32(w) => w.n,
            Self::Int4(w) => w.n,
        }
    }

    pub fn k(&self) -> usize {
        match self {
            Self::F32(w) => w.k,
            Self::Int4(w) => w.k,
        }
    }

    pub fn bytes(&self) -> usize {
        match self {
            Self::F32(w) => 4 * w.wt.len(),
            Self::Int4(w) => w.bytes(),
        }
    }

    /// y [m, n] = x [m, k] W^T.
    pub fn matmul(&self, isa: Isa, x: &[f32], m: usize, y: &mut [f32]) {
        match self {
            Self::F32(w) => matmul_kmajor(isa, &w.wt, w.n, w.k, x, m, y),
            Self::Int4(w) => matmul_int4(isa, w, x, m, y),
        }
    }
}

/// Output rows per parallel task.
const ROWS_PER_TASK: usize = 16;

/// Below this many multiply-adds a product runs on the calling thread:
/// handing tiny products to the pool costs more than it saves.
const PARALLEL_MACS: usize = 1 << 18;

/// Runs `f` on every task's block, in parallel only when the work is large.
fn for_blocks(out: &mut [f32], block: usize, macs: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    if macs < PARALLEL_MACS {
        out.chunks_mut(block).enumerate().for_each(|(t, b)| f(t, b));
    } else {
        out.par_chunks_mut(block).enumerate().for_each(|(t, b)| f(t, b));
    }
}

/// y [m, n] = x [m, k] W^T for f32 W [n, k].
pub fn matmul_f32(isa: Isa, w: &[f32], n: usize, k: usize, x: &[f32], m: usize, y: &mut [f32]) {
    // Work on y^T blocks: each task owns output columns r0..r1 of every row.
    let mut yt = vec![0.0f32; n * m];
    for_blocks(&mut yt, ROWS_PER_TASK * m, n * k * m, |t, block| {
        let r0 = t * ROWS_PER_TASK;
        let rows = block.len() / m;
        rows_times_x(isa, &w[r0 * k..(r0 + rows) * k], rows, k, x, m, block);
    });
    transpose_into(&yt, n, m, y);
}

/// y [m, n] = x [m, k] W^T for Int4 W.
pub fn matmul_int4(isa: Isa, w: &Int4Matrix, x: &[f32], m: usize, y: &mut [f32]) {
    let k = w.k;
    let gathered;
    let x = match &w.perm {
        Some(p) => {
            gathered = (0..m)
                .flat_map(|i| p.iter().map(move |&c| x[i * k + c as usize]))
                .collect::<Vec<f32>>();
            &gathered[..]
        }
        None => x,
    };
    if m == 1 {
        // Decode: unpack in registers, one row at a time.
        let gsum = group_sums(x, k, w.group);
        for_blocks(&mut y[..w.n], ROWS_PER_TASK, w.n * k, |t, block| {
            for (i, out) in block.iter_mut().enumerate() {
                *out = int4_row_dot(isa, w, t * ROWS_PER_TASK + i, x, &gsum);
            }
        });
    } else {
        // Prefill: per block of 32 outputs, dequantize a k-major panel once
        // and run the broadcast kernel over every input row.
        const COLS: usize = 32;
        let block = |b: usize| {
            let (r0, cols) = (b * COLS, COLS.min(w.n - b * COLS));
            let (mut row, mut panel) = (vec![0.0f32; k], vec![0.0f32; k * cols]);
            w.dequant_panel(r0, cols, &mut row, &mut panel);
            let mut out = vec![0.0f32; m * cols];
            kmajor_serial(isa, &panel, cols, k, x, m, &mut out);
            out
        };
        let blocks = w.n.div_ceil(COLS);
        let outs: Vec<Vec<f32>> = if w.n * k * m < PARALLEL_MACS {
            (0..blocks).map(block).collect()
        } else {
            (0..blocks).into_par_iter().map(block).collect()
        };
        for (b, out) in outs.iter().enumerate() {
            let (r0, cols) = (b * COLS, COLS.min(w.n - b * COLS));
            for i in 0..m {
                y[i * w.n + r0..i * w.n + r0 + cols].copy_from_slice(&out[i * cols..(i + 1) * cols]);
            }
        }
    }
}

/// Input rows per parallel task of the broadcast kernel.
const INPUT_ROWS_PER_TASK: usize = 16;

/// y [m, n] = x [m, k] W^T with W held k-major, wt [k, n]: each input row's
/// values broadcast against rows of wt (no horizontal sums, no transpose).
pub fn matmul_kmajor(isa: Isa, wt: &[f32], n: usize, k: usize, x: &[f32], m: usize, y: &mut [f32]) {
    for_blocks(y, INPUT_ROWS_PER_TASK * n, n * k * m, |t, block| {
        let i0 = t * INPUT_ROWS_PER_TASK;
        let rows = block.len() / n;
        kmajor_serial(isa, wt, n, k, &x[i0 * k..(i0 + rows) * k], rows, block);
    });
}

/// The broadcast kernel on the calling thread.
fn kmajor_serial(isa: Isa, wt: &[f32], n: usize, k: usize, xs: &[f32], rows: usize, block: &mut [f32]) {
    {
        match isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: each Isa is only detected when the CPU has its features.
            Isa::Avx512 => unsafe { avx512::kmajor(wt, n, k, xs, rows, block) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above.
            Isa::Avx2Fma => unsafe { avx2::kmajor(wt, n, k, xs, rows, block) },
            _ => portable_kmajor(wt, n, k, xs, rows, block),
        }
    }
}

fn portable_kmajor(wt: &[f32], n: usize, k: usize, x: &[f32], m: usize, y: &mut [f32]) {
    for i in 0..m {
        let out = &mut y[i * n..(i + 1) * n];
        out.iter_mut().for_each(|v| *v = 0.0);
        for c in 0..k {
            let xv = x[i * k + c];
            out.iter_mut()
                .zip(&wt[c * n..(c + 1) * n])
                .for_each(|(o, w)| *o += xv * w);
        }
    }
}

fn transpose_into(yt: &[f32], n: usize, m: usize, y: &mut [f32]) {
    if m == 1 {
        y[..n].copy_from_slice(&yt[..n]);
        return;
    }
    for r in 0..n {
        for i in 0..m {
            y[i * n + r] = yt[r * m + i];
        }
    }
}

/// Sum of x over each group of columns.
fn group_sums(x: &[f32], k: usize, group: usize) -> Vec<f32> {
    (0..k / group)
        .map(|g| x[g * group..(g + 1) * group].iter().sum())
        .collect()
}

/// out [rows, m] = W [rows, k] x^T.
fn rows_times_x(isa: Isa, w: &[f32], rows: usize, k: usize, x: &[f32], m: usize, out: &mut [f32]) {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Avx512 and Avx2Fma are only detected with AVX2 and FMA present.
        Isa::Avx512 | Isa::Avx2Fma => unsafe { avx2::rows_times_x(w, rows, k, x, m, out) },
        _ => portable_rows_times_x(w, rows, k, x, m, out),
    }
}

fn portable_rows_times_x(w: &[f32], rows: usize, k: usize, x: &[f32], m: usize, out: &mut [f32]) {
    for r in 0..rows {
        let wr = &w[r * k..(r + 1) * k];
        for i in 0..m {
            out[r * m + i] = dot(wr, &x[i * k..(i + 1) * k]);
        }
    }
}

/// exp of every value in place (values <= 0, as after subtracting a row's
/// maximum); returns their sum. 2^(x log2 e) with the exponent's integer part
/// put into the float's bits and a degree-6 polynomial for the fraction
/// (relative error about 2e-7), written so the compiler vectorizes it.
pub fn exp_in_place(isa: Isa, xs: &mut [f32]) -> f32 {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: each Isa is only detected when the CPU has its features.
        Isa::Avx512 => unsafe { exp_avx512(xs) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx2Fma => unsafe { exp_avx2(xs) },
        _ => exp_portable(xs),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn exp_avx512(xs: &mut [f32]) -> f32 {
    exp_portable(xs)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_avx2(xs: &mut [f32]) -> f32 {
    exp_portable(xs)
}

#[inline(always)]
fn exp_portable(xs: &mut [f32]) -> f32 {
    for x in xs.iter_mut() {
        let y = x.max(-87.0) * std::f32::consts::LOG2_E;
        let n = y.round();
        let f = y - n; // [-0.5, 0.5]
                       // 2^f, Taylor coefficients of e^(f ln 2) to degree 6.
        let p = 1.0
            + f * (std::f32::consts::LN_2
                + f * (0.240_226_5
                    + f * (0.055_504_11 + f * (0.009_618_129 + f * (0.001_333_355 + f * 0.000_154_035_3)))));
        *x = p * f32::from_bits(((n as i32 + 127) as u32) << 23);
    }
    xs.iter().sum()
}

/// Dot product with four partial sums (the portable path).
pub fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut s = [0.0f32; 4];
    let chunks = a.len() / 4;
    for c in 0..chunks {
        for l in 0..4 {
            s[l] += a[4 * c + l] * b[4 * c + l];
        }
    }
    let mut t = (s[0] + s[1]) + (s[2] + s[3]);
    for i in 4 * chunks..a.len() {
        t += a[i] * b[i];
    }
    t
}

fn int4_row_dot(isa: Isa, w: &Int4Matrix, r: usize, x: &[f32], gsum: &[f32]) -> f32 {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx512 | Isa::Avx2Fma => unsafe { avx2::int4_row_dot(w, r, x, gsum) },
        _ => {
            let mut row = vec![0.0f32; w.k];
            w.dequant_row(r, &mut row);
            dot(&row, x)
        }
    }
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::Int4Matrix;
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx2,fma")]
    unsafe fn hsum(v: __m256) -> f32 {
        let lo = _mm256_castps256_ps128(v);
        let hi = _mm256_extractf128_ps(v, 1);
        let s = _mm_add_ps(lo, hi);
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
        _mm_cvtss_f32(s)
    }

    /// out [rows, m] = W [rows, k] x^T, blocks of 2 weight rows x 4 input rows.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn rows_times_x(w: &[f32], rows: usize, k: usize, x: &[f32], m: usize, out: &mut [f32]) {
        let k8 = k / 8 * 8;
        let mut r = 0;
        while r < rows {
            let nr = (rows - r).min(2);
            let mut i = 0;
            while i < m {
                let ni = (m - i).min(4);
                let mut acc = [[_mm256_setzero_ps(); 4]; 2];
                let mut c = 0;
                while c < k8 {
                    let mut xv = [_mm256_setzero_ps(); 4];
                    for (a, xa) in xv.iter_mut().enumerate().take(ni) {
                        *xa = _mm256_loadu_ps(x.as_ptr().add((i + a) * k + c));
                    }
                    for (b, accb) in acc.iter_mut().enumerate().take(nr) {
                        let wv = _mm256_loadu_ps(w.as_ptr().add((r + b) * k + c));
                        for a in 0..ni {
                            accb[a] = _mm256_fmadd_ps(wv, xv[a], accb[a]);
                        }
                    }
                    c += 8;
                }
                for b in 0..nr {
                    for a in 0..ni {
                        let mut s = hsum(acc[b][a]);
                        for cc in k8..k {
                            s += w[(r + b) * k + cc] * x[(i + a) * k + cc];
                        }
                        out[(r + b) * m + i + a] = s;
                    }
                }
                i += ni;
            }
            r += nr;
        }
    }

    /// y [m, n] = x [m, k] W^T, W k-major: tiles of 4 input rows x 16
    /// outputs in eight accumulators, one broadcast per input value.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn kmajor(wt: &[f32], n: usize, k: usize, x: &[f32], m: usize, y: &mut [f32]) {
        let n16 = n / 16 * 16;
        let (wp, xp, yp) = (wt.as_ptr(), x.as_ptr(), y.as_mut_ptr());
        let mut i0 = 0;
        while i0 < m {
            let mi = (m - i0).min(4);
            let mut j0 = 0;
            while j0 < n16 {
                let mut acc = [[_mm256_setzero_ps(); 2]; 4];
                if mi == 4 {
                    for c in 0..k {
                        let w0 = _mm256_loadu_ps(wp.add(c * n + j0));
                        let w1 = _mm256_loadu_ps(wp.add(c * n + j0 + 8));
                        for (a, acca) in acc.iter_mut().enumerate() {
                            let xa = _mm256_broadcast_ss(&*xp.add((i0 + a) * k + c));
                            acca[0] = _mm256_fmadd_ps(w0, xa, acca[0]);
                            acca[1] = _mm256_fmadd_ps(w1, xa, acca[1]);
                        }
                    }
                } else {
                    for c in 0..k {
                        let w0 = _mm256_loadu_ps(wp.add(c * n + j0));
                        let w1 = _mm256_loadu_ps(wp.add(c * n + j0 + 8));
                        for (a, acca) in acc.iter_mut().enumerate().take(mi) {
                            let xa = _mm256_broadcast_ss(&*xp.add((i0 + a) * k + c));
                            acca[0] = _mm256_fmadd_ps(w0, xa, acca[0]);
                            acca[1] = _mm256_fmadd_ps(w1, xa, acca[1]);
                        }
                    }
                }
                for (a, acca) in acc.iter().enumerate().take(mi) {
                    _mm256_storeu_ps(yp.add((i0 + a) * n + j0), acca[0]);
                    _mm256_storeu_ps(yp.add((i0 + a) * n + j0 + 8), acca[1]);
                }
                j0 += 16;
            }
            // Outputs past the last multiple of 16.
            for a in 0..mi {
                for j in n16..n {
                    let mut s = 0.0f32;
                    for c in 0..k {
                        s += x[(i0 + a) * k + c] * wt[c * n + j];
                    }
                    y[(i0 + a) * n + j] = s;
                }
            }
            i0 += mi;
        }
    }

    /// One Int4 row against one input row, codes unpacked in registers.
    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn int4_row_dot(w: &Int4Matrix, r: usize, x: &[f32], gsum: &[f32]) -> f32 {
        let k = w.k;
        let g_per_row = k / w.group;
        let bytes = w.codes.as_ptr().add(r * k / 2);
        let mask = _mm_set1_epi8(15);
        let mut total = 0.0f32;
        for (g, &sum) in gsum.iter().enumerate().take(g_per_row) {
            let mut acc0 = _mm256_setzero_ps();
            let mut acc1 = _mm256_setzero_ps();
            let c_end = (g + 1) * w.group;
            let mut c0 = g * w.group;
            while c0 < c_end {
                let b = _mm_loadu_si128(bytes.add(c0 / 2) as *const __m128i);
                let lo = _mm_and_si128(b, mask);
                let hi = _mm_and_si128(_mm_srli_epi16(b, 4), mask);
                let xp = x.as_ptr().add(c0);
                let q0 = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(lo));
                let q1 = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_srli_si128(lo, 8)));
                let q2 = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(hi));
                let q3 = _mm256_cvtepi32_ps(_mm256_cvtepu8_epi32(_mm_srli_si128(hi, 8)));
                acc0 = _mm256_fmadd_ps(q0, _mm256_loadu_ps(xp), acc0);
                acc1 = _mm256_fmadd_ps(q1, _mm256_loadu_ps(xp.add(8)), acc1);
                acc0 = _mm256_fmadd_ps(q2, _mm256_loadu_ps(xp.add(16)), acc0);
                acc1 = _mm256_fmadd_ps(q3, _mm256_loadu_ps(xp.add(24)), acc1);
                c0 += 32;
            }
            let gi = r * g_per_row + g;
            total += w.scale[gi] * hsum(_mm256_add_ps(acc0, acc1)) - w.min[gi] * sum;
        }
        total
    }
}

#[cfg(target_arch = "x86_64")]
mod avx512 {
    use std::arch::x86_64::*;

    /// The k-major broadcast kernel with 16-lane vectors: tiles of 4 input
    /// rows x 32 outputs.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn kmajor(wt: &[f32], n: usize, k: usize, x: &[f32], m: usize, y: &mut [f32]) {
        let n32 = n / 32 * 32;
        let (wp, xp, yp) = (wt.as_ptr(), x.as_ptr(), y.as_mut_ptr());
        let mut i0 = 0;
        while i0 < m {
            let mi = (m - i0).min(4);
            let mut j0 = 0;
            while j0 < n32 {
                let mut acc = [[_mm512_setzero_ps(); 2]; 4];
                for c in 0..k {
                    let w0 = _mm512_loadu_ps(wp.add(c * n + j0));
                    let w1 = _mm512_loadu_ps(wp.add(c * n + j0 + 16));
                    for (a, acca) in acc.iter_mut().enumerate().take(mi) {
                        let xa = _mm512_set1_ps(*xp.add((i0 + a) * k + c));
                        acca[0] = _mm512_fmadd_ps(w0, xa, acca[0]);
                        acca[1] = _mm512_fmadd_ps(w1, xa, acca[1]);
                    }
                }
                for (a, acca) in acc.iter().enumerate().take(mi) {
                    _mm512_storeu_ps(yp.add((i0 + a) * n + j0), acca[0]);
                    _mm512_storeu_ps(yp.add((i0 + a) * n + j0 + 16), acca[1]);
                }
                j0 += 32;
            }
            i0 += mi;
        }
        // Outputs past the last multiple of 32: the 256-bit kernel's tail.
        if n32 < n {
            for i in 0..m {
                for j in n32..n {
                    let mut s = 0.0f32;
                    for c in 0..k {
                        s += x[i * k + c] * wt[c * n + j];
                    }
                    y[i * n + j] = s;
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn reference(w: &[f32], n: usize, k: usize, x: &[f32], m: usize) -> Vec<f32> {
        let mut y = vec![0.0f32; m * n];
        for i in 0..m {
            for r in 0..n {
                y[i * n + r] = (0..k).map(|c| w[r * k + c] as f64 * x[i * k + c] as f64).sum::<f64>() as f32;
            }
        }
        y
    }

    /// Every instruction set this CPU can run.
    fn isas() -> Vec<Isa> {
        let best = Isa::detect();
        let mut v = vec![Isa::Portable];
        if best == Isa::Avx512 {
            v.push(Isa::Avx2Fma);
        }
        if best != Isa::Portable {
            v.push(best);
        }
        v
    }

    fn close(a: &[f32], b: &[f32], tol: f32) -> f32 {
        let d = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
        assert!(d < tol, "max difference {d}");
        d
    }

    #[test]
    fn fast_exp_matches_the_library_exp() {
        let mut xs: Vec<f32> = (0..2000).map(|i| -(i as f32) * 0.04).collect(); // down to -80
        let want: Vec<f32> = xs.iter().map(|x| x.exp()).collect();
        for isa in isas() {
            let mut v = xs.clone();
            let sum = exp_in_place(isa, &mut v);
            // The range reduction x log2 e rounds in f32: relative error grows with |x|.
            for ((a, b), x) in v.iter().zip(&want).zip(&xs) {
                assert!(
                    (a - b).abs() <= 1e-6 * (1.0 + x.abs()) * b + 1e-38,
                    "exp({x}): {a} vs {b}"
                );
            }
            assert!((sum - want.iter().sum::<f32>()).abs() < 1e-5);
        }
        xs.clear();
        assert_eq!(exp_in_place(Isa::Portable, &mut xs), 0.0);
    }

    #[test]
    fn f32_kernels_match_the_scalar_reference_on_odd_shapes() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for (n, k, m) in [(7, 13, 1), (33, 100, 5), (17, 129, 3), (64, 64, 9), (40, 96, 37)] {
            let w: Vec<f32> = (0..n * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let x: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let want = reference(&w, n, k, &x, m);
            let f = F32Matrix::new(n, k, &w);
            for isa in isas() {
                let mut y = vec![0.0; m * n];
                matmul_f32(isa, &w, n, k, &x, m, &mut y);
                close(&y, &want, 1e-4);
                let mut y = vec![0.0; m * n];
                matmul_kmajor(isa, &f.wt, n, k, &x, m, &mut y);
                close(&y, &want, 1e-4);
            }
        }
    }

    #[test]
    fn int4_kernels_match_the_dequantized_reference_for_groups_and_act_order() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        for (n, k, group, act_order) in [
            (19, 128, 32, false),
            (40, 192, 64, true),
            (9, 256, 128, false),
            (24, 384, 128, true),
        ] {
            let groups = k / group;
            let codes: Vec<u32> = (0..n * k).map(|_| rng.random_range(0..16)).collect();
            let scale: Vec<f32> = (0..n * groups).map(|_| rng.random_range(0.01..0.1)).collect();
            let zero: Vec<f32> = (0..n * groups).map(|_| rng.random_range(0..16) as f32).collect();
            let mut g_idx: Vec<u32> = (0..k).map(|c| (c / group) as u32).collect();
            if act_order {
                // Groups scattered over the columns, as desc_act writes them.
                for i in (1..k).rev() {
                    g_idx.swap(i, rng.random_range(0..=i));
                }
            }
            let dense: Vec<f32> = (0..n * k)
                .map(|i| {
                    let (r, c) = (i / k, i % k);
                    let g = g_idx[c] as usize;
                    scale[r * groups + g] * (codes[i] as f32 - zero[r * groups + g])
                })
                .collect();
            let w = Int4Matrix::new(n, k, &codes, &scale, &zero, &g_idx);
            assert_eq!(w.perm.is_some(), act_order);
            for m in [1, 3, 16] {
                let x: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
                let want = reference(&dense, n, k, &x, m);
                for isa in isas() {
                    let mut y = vec![0.0; m * n];
                    matmul_int4(isa, &w, &x, m, &mut y);
                    close(&y, &want, 1e-3);
                }
            }
        }
    }
}
