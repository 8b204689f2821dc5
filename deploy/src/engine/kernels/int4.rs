//! Int4 weights and their products, with f32 inputs (exact) or int8 inputs
//! (W4A8, integer dot products).
//!
//! Layout (repacked at load from the GPTQ tensors), made for VNNI: outputs
//! in blocks of 32 (the last one zero padded), each block's codes in steps
//! of 8 input columns, a step holding two 64-byte vectors (outputs 0..16 and
//! 16..32 of the block). In a vector, byte 4 j + b holds the code of output
//! j at column 8 s + b in its low nibble and at column 8 s + 4 + b in its
//! high nibble: masking the nibbles gives, per output lane, the 4 unsigned
//! bytes `vpdpbusd` multiplies with 4 consecutive int8 inputs; shifting a
//! 32-bit lane gives one column's code per output for the f32 path.
//!
//! Per (block, group, output): `scale` and `min` = scale * zero, so
//!   y = sum_g scale_g * (sum_{k in g} code_k x_k) - min_g * (sum_{k in g} x_k).
//! With int8 inputs x_k ~ s_b q_k per input block b (64 columns, or 32
//! when the group size is not a multiple of 64):
//!   sum_{k in b} ~ s_b * (sum code_k q_k) and sum x_k ~ s_b * (sum q_k).
//! Act-order checkpoints (groups not contiguous in k) get their columns
//! permuted at load so that groups are contiguous; inputs are gathered
//! through the same permutation.

use super::{for_tasks, Activations, Isa, SharedOut};

/// Outputs per block.
pub(super) const BLOCK: usize = 32;
/// Input columns per step (two nibbles of 4 columns).
pub(super) const STEP: usize = 8;
/// Bytes per step and block: two vectors of 16 outputs x 4 bytes.
pub(super) const STEP_BYTES: usize = 128;
/// Input rows per tile of the kernels.
pub const TILE_ROWS: usize = 4;
/// Columns per int8 input block (one scale each) when the weight's group
/// size allows; else 32.
pub const ACT_BLOCK: usize = 64;

/// A 4-bit weight [n, k] in the engine's layout.
#[derive(Debug, Clone)]
pub struct Int4Matrix {
    pub n: usize,
    pub k: usize,
    pub group: usize,
    /// [blocks, k / 8, 128] bytes, as the module docs say.
    pub codes: Vec<u8>,
    /// [blocks, k / group, 32]
    pub scale: Vec<f32>,
    /// [blocks, k / group, 32], scale * zero
    pub min: Vec<f32>,
    /// Input column of each position (None: identity).
    pub perm: Option<Vec<u32>>,
}

impl Int4Matrix {
    /// From codes [n, k] (original column order), zeros and scales [n, groups]
    /// and each column's group `g_idx`. `k` must be a multiple of 32 and
    /// every group must hold the same number of columns, a multiple of 32.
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
        let blocks = n.div_ceil(BLOCK);
        let steps = k / STEP;
        let mut packed = vec![0u8; blocks * steps * STEP_BYTES];
        for r in 0..n {
            let (blk, lane) = (r / BLOCK, r % BLOCK);
            for s in 0..steps {
                let at = (blk * steps + s) * STEP_BYTES + (lane / 16) * 64 + (lane % 16) * 4;
                for b in 0..4 {
                    let lo = codes[r * k + col(s * STEP + b)] as u8 & 15;
                    let hi = codes[r * k + col(s * STEP + 4 + b)] as u8 & 15;
                    packed[at + b] = lo | (hi << 4);
                }
            }
        }
        let mut sc = vec![0.0f32; blocks * groups * BLOCK];
        let mut mn = vec![0.0f32; blocks * groups * BLOCK];
        for r in 0..n {
            for g in 0..groups {
                let at = ((r / BLOCK) * groups + g) * BLOCK + r % BLOCK;
                sc[at] = scale[r * groups + g];
                mn[at] = scale[r * groups + g] * zero[r * groups + g];
            }
        }
        Self {
            n,
            k,
            group,
            codes: packed,
            scale: sc,
            min: mn,
            perm,
        }
    }

    pub fn bytes(&self) -> usize {
        self.codes.len() + 4 * (self.scale.len() + self.min.len()) + 4 * self.perm.as_ref().map_or(0, Vec::len)
    }

    pub(super) fn blocks(&self) -> usize {
        self.n.div_ceil(BLOCK)
    }

    pub(super) fn groups(&self) -> usize {
        self.k / self.group
    }

    /// Columns per int8 input block: `ACT_BLOCK` when it divides the group
    /// size (a block must not span two groups), else 32.
    pub fn act_block(&self) -> usize {
        if self.group.is_multiple_of(ACT_BLOCK) {
            ACT_BLOCK
        } else {
            32
        }
    }

    /// The code of output r at (permuted) position c.
    fn code(&self, r: usize, c: usize) -> u8 {
        let (blk, lane, s, b) = (r / BLOCK, r % BLOCK, c / STEP, c % STEP);
        let at = (blk * (self.k / STEP) + s) * STEP_BYTES + (lane / 16) * 64 + (lane % 16) * 4 + b % 4;
        (self.codes[at] >> (4 * (b / 4))) & 15
    }

    /// Scale and min of output r in group g.
    fn scale_min(&self, r: usize, g: usize) -> (f32, f32) {
        let at = ((r / BLOCK) * self.groups() + g) * BLOCK + r % BLOCK;
        (self.scale[at], self.min[at])
    }

    /// Row r dequantized, positions in the permuted order.
    pub fn dequantize_row(&self, r: usize) -> Vec<f32> {
        (0..self.k)
            .map(|c| {
                let (s, m) = self.scale_min(r, c / self.group);
                s * self.code(r, c) as f32 - m
            })
            .collect()
    }

    /// x [m, k] gathered into the permuted column order (borrowed when there
    /// is no permutation).
    fn gather<'a>(&self, x: &'a [f32], m: usize) -> std::borrow::Cow<'a, [f32]> {
        match &self.perm {
            Some(p) => (0..m)
                .flat_map(|i| p.iter().map(move |&c| x[i * self.k + c as usize]))
                .collect::<Vec<f32>>()
                .into(),
            None => x[..m * self.k].into(),
        }
    }
}

/// Input rows quantized to int8 per block of `block` columns:
/// x ~ scale_b * q, with `qsum_scaled` = scale_b * sum_b q.
#[derive(Debug, Clone, Default)]
pub struct QuantRows {
    pub m: usize,
    pub k: usize,
    /// Columns per block (a multiple of 16 dividing k).
    pub block: usize,
    /// [m, k]
    pub q: Vec<i8>,
    /// [m, k / block]
    pub scale: Vec<f32>,
    /// [m, k / block]
    pub qsum_scaled: Vec<f32>,
}

impl QuantRows {
    /// Symmetric int8 per block: scale = max |x| / 127, q = x / scale
    /// rounded to nearest, ties to even (the same on every instruction set).
    pub fn new(isa: Isa, x: &[f32], m: usize, k: usize, block: usize) -> Self {
        assert!(
            block.is_multiple_of(16) && k.is_multiple_of(block),
            "int8 blocks of {block} in rows of {k}"
        );
        let nb = k / block;
        let mut out = Self {
            m,
            k,
            block,
            q: vec![0; m * k],
            scale: vec![0.0; m * nb],
            qsum_scaled: vec![0.0; m * nb],
        };
        for (b, (xs, qs)) in x[..m * k]
            .chunks_exact(block)
            .zip(out.q.chunks_exact_mut(block))
            .enumerate()
        {
            let (scale, sum) = match isa {
                #[cfg(target_arch = "x86_64")]
                // SAFETY: both Avx512 kinds are only detected with AVX-512 F and BW.
                Isa::Avx512 | Isa::Avx512Vnni => unsafe { super::x86::avx512::quantize_block(xs, qs) },
                #[cfg(target_arch = "x86_64")]
                // SAFETY: Avx2Fma is only detected with AVX2 and FMA; blocks
                // are multiples of 32 (checked above for 16, and both sizes
                // used are 32 or 64).
                Isa::Avx2Fma if block.is_multiple_of(32) => unsafe { super::x86::avx2::quantize_block(xs, qs) },
                _ => quantize_block(xs, qs),
            };
            out.scale[b] = scale;
            out.qsum_scaled[b] = scale * sum as f32;
        }
        out
    }
}

/// One block of `ACT_BLOCK` inputs to int8: returns the scale and the sum of
/// the codes.
fn quantize_block(xs: &[f32], qs: &mut [i8]) -> (f32, i32) {
    let amax = xs.iter().fold(0.0f32, |a, v| a.max(v.abs()));
    let inv = if amax > 0.0 { 127.0 / amax } else { 0.0 };
    let mut sum = 0i32;
    for (q, &v) in qs.iter_mut().zip(xs) {
        // Adding and taking away 1.5 * 2^23 rounds to the nearest integer,
        // ties to even, as the vector conversion does (|v * inv| <= 127).
        let r = (v * inv + 12_582_912.0) - 12_582_912.0;
        *q = r as i8;
        sum += r as i32;
    }
    (amax / 127.0, sum)
}

/// How many times cheaper an Int4 multiply-add is than an f32 one, for the
/// decision to split a product over threads.
const INT4_COST: usize = 4;

/// Row ranges a product with several tiles of input rows is split into.
const ROW_PARTS: usize = 4;

/// A task's inputs, prepared for its rows.
enum Prepared {
    /// Per (row, group) sums [rows, groups] of the f32 inputs (which the
    /// kernels read as they are).
    F32(Vec<f32>),
    /// The rows quantized to int8.
    Int8(QuantRows),
}

/// y [m, n] = x [m, k] W^T for Int4 W, the inputs as `act` says.
///
/// Several tiles of input rows: split into row ranges, each task preparing
/// its own rows' inputs (so they stay in the cache of the core that reads
/// them) and running every block of outputs. One tile (decoding): the
/// inputs prepared once, the blocks split over the tasks.
pub fn matmul_int4(isa: Isa, act: Activations, w: &Int4Matrix, x: &[f32], m: usize, y: &mut [f32]) {
    let k = w.k;
    let x = w.gather(x, m);
    let prepare = |i0: usize, rows: usize| {
        let xs = &x[i0 * k..(i0 + rows) * k];
        match act {
            Activations::F32 => Prepared::F32(xs.chunks(w.group).map(|c| super::sum(isa, c)).collect()),
            Activations::Int8 => Prepared::Int8(QuantRows::new(isa, xs, rows, k, w.act_block())),
        }
    };
    let out = SharedOut(y.as_mut_ptr());
    let run = |blk: usize, i0: usize, rows: usize, prep: &Prepared| {
        let out = Out {
            // SAFETY: row i0, column blk * 32 lies inside y [m, n].
            ptr: unsafe { out.at(i0 * w.n + blk * BLOCK) },
            ld: w.n,
            cols: BLOCK.min(w.n - blk * BLOCK),
        };
        // SAFETY: each task writes only its own block's columns of its own
        // rows, inside y [m, n].
        unsafe { block_dispatch(isa, w, blk, &x[i0 * k..], prep, rows, out) };
    };
    let tiles = m.div_ceil(TILE_ROWS);
    if tiles >= 2 {
        let parts = tiles.min(ROW_PARTS);
        let rows_per_part = tiles.div_ceil(parts) * TILE_ROWS;
        for_tasks(parts, m * k * w.n / INT4_COST, |part| {
            let i0 = part * rows_per_part;
            let rows = rows_per_part.min(m.saturating_sub(i0));
            if rows > 0 {
                let prep = prepare(i0, rows);
                (0..w.blocks()).for_each(|blk| run(blk, i0, rows, &prep));
            }
        });
    } else {
        let prep = prepare(0, m);
        for_tasks(w.blocks(), m * k * w.n / INT4_COST, |blk| run(blk, 0, m, &prep));
    }
}

/// Where a block's outputs go: row i, column j at ptr + i * ld + j, j < cols.
#[derive(Clone, Copy)]
pub(super) struct Out {
    pub ptr: *mut f32,
    pub ld: usize,
    pub cols: usize,
}

impl Out {
    /// Stores row i's 32 values (the first `cols`).
    ///
    /// # Safety
    /// Row i's `cols` values must lie inside the output.
    #[inline]
    pub unsafe fn row(&self, i: usize, vals: &[f32]) {
        std::ptr::copy_nonoverlapping(vals.as_ptr(), self.ptr.add(i * self.ld), self.cols.min(vals.len()));
    }
}

/// `rows` input rows (x from the first, f32, and `prep` for the same rows)
/// x one block of 32 outputs into `out`, in tiles of 4 rows.
///
/// # Safety
/// `out` must hold `rows` rows.
unsafe fn block_dispatch(isa: Isa, w: &Int4Matrix, blk: usize, x: &[f32], prep: &Prepared, rows: usize, out: Out) {
    match (isa, prep) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Avx512Vnni is only detected with AVX-512 F, BW and VNNI.
        (Isa::Avx512Vnni, Prepared::Int8(q)) => unsafe {
            super::x86::avx512::rows_int8(w, blk, &q.q, &q.scale, &q.qsum_scaled, rows, out)
        },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: both Avx512 kinds are only detected with AVX-512 F and BW.
        (Isa::Avx512 | Isa::Avx512Vnni, Prepared::F32(sums)) => unsafe {
            super::x86::avx512::rows_f32(w, blk, x, sums, rows, out)
        },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: every Isa but Portable is only detected with AVX2 and FMA.
        (Isa::Avx2Fma | Isa::Avx512, Prepared::Int8(q)) => unsafe {
            super::x86::avx2::rows_int8(w, blk, &q.q, &q.scale, &q.qsum_scaled, rows, out)
        },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Avx2Fma is only detected with AVX2 and FMA.
        (Isa::Avx2Fma, Prepared::F32(sums)) => unsafe { super::x86::avx2::rows_f32(w, blk, x, sums, rows, out) },
        (_, Prepared::F32(sums)) => portable_tile_f32(w, blk, x, sums, rows, out),
        (_, Prepared::Int8(q)) => portable_tile_int8(w, blk, &q.q, &q.scale, &q.qsum_scaled, rows, out),
    }
}

unsafe fn portable_tile_f32(w: &Int4Matrix, blk: usize, x: &[f32], sums: &[f32], rows: usize, out: Out) {
    let (k, groups) = (w.k, w.groups());
    let mut tile = vec![0.0f32; rows * BLOCK];
    for j in 0..BLOCK.min(w.n - blk * BLOCK) {
        let r = blk * BLOCK + j;
        for i in 0..rows {
            let mut acc = 0.0f32;
            for g in 0..groups {
                let mut dot = 0.0f32;
                for c in g * w.group..(g + 1) * w.group {
                    dot += w.code(r, c) as f32 * x[i * k + c];
                }
                let (s, m) = w.scale_min(r, g);
                acc += s * dot - m * sums[i * groups + g];
            }
            tile[i * BLOCK + j] = acc;
        }
    }
    for i in 0..rows {
        out.row(i, &tile[i * BLOCK..(i + 1) * BLOCK]);
    }
}

unsafe fn portable_tile_int8(w: &Int4Matrix, blk: usize, q: &[i8], scale: &[f32], qsum: &[f32], rows: usize, out: Out) {
    let (k, ab) = (w.k, w.act_block());
    let nb = k / ab;
    let mut tile = vec![0.0f32; rows * BLOCK];
    for j in 0..BLOCK.min(w.n - blk * BLOCK) {
        let r = blk * BLOCK + j;
        for i in 0..rows {
            let mut acc = 0.0f32;
            for b in 0..nb {
                let dot: i32 = (b * ab..(b + 1) * ab)
                    .map(|c| w.code(r, c) as i32 * q[i * k + c] as i32)
                    .sum();
                let (s, m) = w.scale_min(r, b * ab / w.group);
                acc += s * (dot as f32 * scale[i * nb + b]) - m * qsum[i * nb + b];
            }
            tile[i * BLOCK + j] = acc;
        }
    }
    for i in 0..rows {
        out.row(i, &tile[i * BLOCK..(i + 1) * BLOCK]);
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{close, reference};
    use super::*;
    use rand::{Rng, SeedableRng};

    /// A random Int4 weight and its dequantized form [n, k] in the original
    /// column order.
    fn random(rng: &mut impl Rng, n: usize, k: usize, group: usize, act_order: bool) -> (Int4Matrix, Vec<f32>) {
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
        (w, dense)
    }

    const SHAPES: [(usize, usize, usize, bool); 5] = [
        (19, 128, 32, false),
        (40, 192, 64, true),
        (9, 256, 128, false),
        (24, 384, 128, true),
        (70, 96, 32, false),
    ];

    #[test]
    fn int4_f32_kernels_match_the_dequantized_reference_for_groups_and_act_order() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        for (n, k, group, act_order) in SHAPES {
            let (w, dense) = random(&mut rng, n, k, group, act_order);
            for m in [1, 3, 6, 16] {
                let x: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
                let want = reference(&dense, n, k, &x, m);
                for isa in Isa::available() {
                    let mut y = vec![0.0; m * n];
                    matmul_int4(isa, Activations::F32, &w, &x, m, &mut y);
                    close(&y, &want, 1e-3);
                }
            }
        }
    }

    #[test]
    fn w4a8_kernels_match_the_integer_reference_and_stay_near_f32() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for (n, k, group, act_order) in SHAPES {
            let (w, dense) = random(&mut rng, n, k, group, act_order);
            for m in [1, 5, 16] {
                let x: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
                // The exact product of the weight with the int8-rounded inputs.
                let xg = w.gather(&x, m);
                let ab = w.act_block();
                let qr = QuantRows::new(Isa::Portable, &xg, m, k, ab);
                let xdq: Vec<f32> = (0..m * k).map(|i| qr.q[i] as f32 * qr.scale[i / ab]).collect();
                let permuted: Vec<f32> = (0..n).flat_map(|r| w.dequantize_row(r)).collect();
                let want = reference(&permuted, n, k, &xdq, m);
                let exact = reference(&dense, n, k, &x, m);
                for isa in Isa::available() {
                    let mut y = vec![0.0; m * n];
                    matmul_int4(isa, Activations::Int8, &w, &x, m, &mut y);
                    close(&y, &want, 1e-4);
                    // Rounding the inputs to 8 bits moves the outputs by a little.
                    let scale = exact.iter().fold(0.0f32, |a, v| a.max(v.abs()));
                    close(&y, &exact, 0.02 * scale);
                }
            }
        }
    }

    #[test]
    fn w4a8_kernels_do_not_saturate_on_the_largest_codes_and_inputs() {
        // Every code 15 and every input at full scale (127 or -127 after
        // rounding): the integer sums reach their largest magnitude.
        let (n, k, group) = (32, 256, 64);
        let codes = vec![15u32; n * k];
        let (scale, zero) = (vec![1.0f32; n * k / group], vec![0.0f32; n * k / group]);
        let g_idx: Vec<u32> = (0..k).map(|c| (c / group) as u32).collect();
        let w = Int4Matrix::new(n, k, &codes, &scale, &zero, &g_idx);
        for sign in [1.0f32, -1.0] {
            let x = vec![sign; 2 * k];
            for isa in Isa::available() {
                let mut y = vec![0.0; 2 * n];
                matmul_int4(isa, Activations::Int8, &w, &x, 2, &mut y);
                close(&y, &vec![sign * 15.0 * k as f32; 2 * n], 1e-2);
            }
        }
    }

    #[test]
    fn quantized_rows_round_within_half_a_step() {
        let x: Vec<f32> = (0..128).map(|i| ((i * 37) % 101) as f32 / 50.0 - 1.0).collect();
        for block in [32, 64] {
            let want = QuantRows::new(Isa::Portable, &x, 2, 64, block);
            for (i, &v) in x.iter().enumerate() {
                let s = want.scale[i / block];
                assert!((want.q[i] as f32 * s - v).abs() <= 0.5 * s + 1e-7);
            }
            for isa in Isa::available() {
                let q = QuantRows::new(isa, &x, 2, 64, block);
                assert_eq!(
                    (&q.q, &q.scale, &q.qsum_scaled),
                    (&want.q, &want.scale, &want.qsum_scaled),
                    "{isa:?}"
                );
                let zeros = QuantRows::new(isa, &[0.0; 64], 1, 64, block);
                assert_eq!((zeros.scale[0], zeros.qsum_scaled[0]), (0.0, 0.0));
            }
        }
    }
}
