//! The AVX2 + FMA forms.

use super::super::int4::{Int4Matrix, Out, BLOCK, STEP, STEP_BYTES};
use std::arch::x86_64::*;

/// Input rows per tile of the f32 broadcast kernel: 6 rows x 16 outputs
/// hold 12 accumulators, two weight vectors and one broadcast in the 16
/// registers.
const TILE_ROWS: usize = 6;

/// y [m, n] = x [m, k] W^T, W k-major: tiles of up to 6 input rows x 16
/// outputs, one broadcast per input value; the outputs past the last
/// multiple of 16 in a tile of 8 and a masked one (never scalar).
#[target_feature(enable = "avx2,fma")]
pub unsafe fn kmajor(wt: &[f32], ld: usize, n: usize, k: usize, x: &[f32], m: usize, y: &mut [f32]) {
    let (wp, xp, yp) = (wt.as_ptr(), x.as_ptr(), y.as_mut_ptr());
    // Only the last strip of outputs is masked, by n % 8 lanes.
    let mask = tail_mask(n % 8);
    let mut i0 = 0;
    while i0 < m {
        let rows = (m - i0).min(TILE_ROWS);
        let (xr, yr) = (xp.add(i0 * k), yp.add(i0 * n));
        let mut j0 = 0;
        while j0 < n {
            let cols = (n - j0).min(16);
            let t = Tile {
                w: wp.add(j0),
                ld,
                k,
                x: xr,
                y: yr.add(j0),
                n,
                mask,
            };
            match (rows, cols) {
                (1, 16) => t.one_row(),
                (_, 16) => t.run_rows::<2, false>(rows),
                (_, 8) => t.run_rows::<1, false>(rows),
                (_, 9..) => t.run_rows::<2, true>(rows),
                _ => t.run_rows::<1, true>(rows),
            }
            j0 += cols;
        }
        i0 += rows;
    }
}

/// The lanes below `cols` (1..8) set; all of them for 0.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn tail_mask(cols: usize) -> __m256i {
    let lanes = if cols == 0 { 8 } else { cols as i32 };
    _mm256_cmpgt_epi32(_mm256_set1_epi32(lanes), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7))
}

/// One tile of the f32 broadcast kernel: rows of x from `x` (stride k)
/// times columns of wt from `w` (stride ld) into y from `y` (stride n).
struct Tile {
    w: *const f32,
    ld: usize,
    k: usize,
    x: *const f32,
    y: *mut f32,
    n: usize,
    /// The lanes of the last vector in use (all when the tile is full).
    mask: __m256i,
}

impl Tile {
    #[target_feature(enable = "avx2,fma")]
    unsafe fn run_rows<const V: usize, const MASKED: bool>(&self, rows: usize) {
        match rows {
            1 => self.run::<1, V, MASKED>(),
            2 => self.run::<2, V, MASKED>(),
            3 => self.run::<3, V, MASKED>(),
            4 => self.run::<4, V, MASKED>(),
            5 => self.run::<5, V, MASKED>(),
            _ => self.run::<TILE_ROWS, V, MASKED>(),
        }
    }

    /// R rows x V vectors of 8 outputs, the last one masked when MASKED.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn run<const R: usize, const V: usize, const MASKED: bool>(&self) {
        let mut acc = [[_mm256_setzero_ps(); V]; R];
        for c in 0..self.k {
            let wc = self.w.add(c * self.ld);
            let mut w = [_mm256_setzero_ps(); V];
            for (v, wv) in w.iter_mut().enumerate() {
                *wv = if MASKED && v == V - 1 {
                    _mm256_maskload_ps(wc.add(8 * v), self.mask)
                } else {
                    _mm256_loadu_ps(wc.add(8 * v))
                };
            }
            for (r, a) in acc.iter_mut().enumerate() {
                let xa = _mm256_broadcast_ss(&*self.x.add(r * self.k + c));
                for (av, wv) in a.iter_mut().zip(&w) {
                    *av = _mm256_fmadd_ps(*wv, xa, *av);
                }
            }
        }
        for (r, a) in acc.iter().enumerate() {
            let yr = self.y.add(r * self.n);
            for (v, &a) in a.iter().enumerate() {
                if MASKED && v == V - 1 {
                    _mm256_maskstore_ps(yr.add(8 * v), self.mask, a);
                } else {
                    _mm256_storeu_ps(yr.add(8 * v), a);
                }
            }
        }
    }

    /// One input row x 16 outputs: four accumulator pairs by input index
    /// in turn, so the FMAs do not wait on each other.
    #[target_feature(enable = "avx2,fma")]
    unsafe fn one_row(&self) {
        let mut acc = [[_mm256_setzero_ps(); 2]; 4];
        for c in 0..self.k {
            let wc = self.w.add(c * self.ld);
            let xa = _mm256_broadcast_ss(&*self.x.add(c));
            let a = &mut acc[c % 4];
            a[0] = _mm256_fmadd_ps(_mm256_loadu_ps(wc), xa, a[0]);
            a[1] = _mm256_fmadd_ps(_mm256_loadu_ps(wc.add(8)), xa, a[1]);
        }
        let [a0, a1, a2, a3] = acc;
        for h in 0..2 {
            let s = _mm256_add_ps(_mm256_add_ps(a0[h], a1[h]), _mm256_add_ps(a2[h], a3[h]));
            _mm256_storeu_ps(self.y.add(8 * h), s);
        }
    }
}

/// One column's codes of a step for 8 outputs, as f32.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn column<const S: i32>(v: __m256i) -> __m256 {
    _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srli_epi32::<S>(v), _mm256_set1_epi32(15)))
}

#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn column_fma<const S: i32, const R: usize>(
    v: [__m256i; 2],
    x: *const f32,
    k: usize,
    c: usize,
    acc: &mut [[__m256; 2]; R],
) {
    let w = [column::<S>(v[0]), column::<S>(v[1])];
    for (i, a) in acc.iter_mut().enumerate() {
        let xb = _mm256_set1_ps(*x.add(i * k + c));
        a[0] = _mm256_fmadd_ps(w[0], xb, a[0]);
        a[1] = _mm256_fmadd_ps(w[1], xb, a[1]);
    }
}

/// `rows` f32 input rows x one block of 32 Int4 outputs into out
/// [rows, 32] with 8-lane vectors: each half of the block (16 outputs)
/// in turn, the rows two at a time.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn rows_f32(w: &Int4Matrix, blk: usize, x: &[f32], sums: &[f32], rows: usize, out: Out) {
    let mut tile = vec![0.0f32; rows * BLOCK];
    let groups = w.groups();
    for i0 in (0..rows).step_by(2) {
        for half in 0..2 {
            let (xs, ss) = (&x[i0 * w.k..], &sums[i0 * groups..]);
            let t = &mut tile[i0 * BLOCK + half * 16..];
            if rows - i0 >= 2 {
                half_tile::<2>(w, blk, half, xs, ss, t);
            } else {
                half_tile::<1>(w, blk, half, xs, ss, t);
            }
        }
    }
    for i in 0..rows {
        out.row(i, &tile[i * BLOCK..(i + 1) * BLOCK]);
    }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn half_tile<const R: usize>(w: &Int4Matrix, blk: usize, half: usize, x: &[f32], sums: &[f32], out: &mut [f32]) {
    let (k, groups, steps) = (w.k, w.groups(), w.k / STEP);
    let codes = w.codes.as_ptr().add(blk * steps * STEP_BYTES + half * 64);
    let xp = x.as_ptr();
    let mut acc = [[_mm256_setzero_ps(); 2]; R];
    for g in 0..groups {
        let mut part = [[_mm256_setzero_ps(); 2]; R];
        for s in g * w.group / STEP..(g + 1) * w.group / STEP {
            let p = codes.add(s * STEP_BYTES);
            let v = [
                _mm256_loadu_si256(p as *const _),
                _mm256_loadu_si256(p.add(32) as *const _),
            ];
            let c = s * STEP;
            column_fma::<0, R>(v, xp, k, c, &mut part);
            column_fma::<8, R>(v, xp, k, c + 1, &mut part);
            column_fma::<16, R>(v, xp, k, c + 2, &mut part);
            column_fma::<24, R>(v, xp, k, c + 3, &mut part);
            column_fma::<4, R>(v, xp, k, c + 4, &mut part);
            column_fma::<12, R>(v, xp, k, c + 5, &mut part);
            column_fma::<20, R>(v, xp, k, c + 6, &mut part);
            column_fma::<28, R>(v, xp, k, c + 7, &mut part);
        }
        let at = (blk * groups + g) * BLOCK + half * 16;
        let (sc, mn) = scale_min(w, at);
        for i in 0..R {
            let sum = _mm256_set1_ps(sums[i * groups + g]);
            for h in 0..2 {
                acc[i][h] = _mm256_fmadd_ps(part[i][h], sc[h], acc[i][h]);
                acc[i][h] = _mm256_fnmadd_ps(mn[h], sum, acc[i][h]);
            }
        }
    }
    for (i, a) in acc.iter().enumerate() {
        _mm256_storeu_ps(out.as_mut_ptr().add(i * BLOCK), a[0]);
        _mm256_storeu_ps(out.as_mut_ptr().add(i * BLOCK + 8), a[1]);
    }
}

/// `rows` int8 input rows x one block of 32 Int4 outputs into out with
/// 8-lane vectors, for CPUs without AVX-512 VNNI: `vpmaddubsw` multiplies
/// the unsigned codes with the signed inputs and adds pairs into int16 (at
/// most 2 x 15 x 128 per pair, so no saturation), the low and high nibbles'
/// pairs of four steps are added in int16, and `vpmaddwd` with ones sums
/// them into int32 per output. Each half of the block in turn, the rows two at a time.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn rows_int8(w: &Int4Matrix, blk: usize, q: &[i8], scale: &[f32], qsum: &[f32], rows: usize, out: Out) {
    let mut tile = vec![0.0f32; rows * BLOCK];
    let (k, nb) = (w.k, w.k / w.act_block());
    for i0 in (0..rows).step_by(2) {
        for half in 0..2 {
            let (qs, sc, qsm) = (&q[i0 * k..], &scale[i0 * nb..], &qsum[i0 * nb..]);
            let t = &mut tile[i0 * BLOCK + half * 16..];
            if rows - i0 >= 2 {
                half_tile_int8::<2>(w, blk, half, qs, sc, qsm, t);
            } else {
                half_tile_int8::<1>(w, blk, half, qs, sc, qsm, t);
            }
        }
    }
    for i in 0..rows {
        out.row(i, &tile[i * BLOCK..(i + 1) * BLOCK]);
    }
}

#[target_feature(enable = "avx2,fma")]
unsafe fn half_tile_int8<const R: usize>(
    w: &Int4Matrix,
    blk: usize,
    half: usize,
    q: &[i8],
    scale: &[f32],
    qsum: &[f32],
    out: &mut [f32],
) {
    let (k, groups, steps, ab) = (w.k, w.groups(), w.k / STEP, w.act_block());
    let nb = k / ab;
    let codes = w.codes.as_ptr().add(blk * steps * STEP_BYTES + half * 64);
    let (nib, ones) = (_mm256_set1_epi8(15), _mm256_set1_epi16(1));
    let mut acc = [[_mm256_setzero_ps(); 2]; R];
    for b in 0..nb {
        let mut dot = [[_mm256_setzero_si256(); 2]; R];
        let mut pairs = [[_mm256_setzero_si256(); 2]; R];
        let (first, last) = (b * ab / STEP, (b + 1) * ab / STEP - 1);
        for s in first..=last {
            let p = codes.add(s * STEP_BYTES);
            let v = [
                _mm256_loadu_si256(p as *const _),
                _mm256_loadu_si256(p.add(32) as *const _),
            ];
            let lo = [_mm256_and_si256(v[0], nib), _mm256_and_si256(v[1], nib)];
            let hi = [
                _mm256_and_si256(_mm256_srli_epi16::<4>(v[0]), nib),
                _mm256_and_si256(_mm256_srli_epi16::<4>(v[1]), nib),
            ];
            // A step's pairs are at most 2 x 2 x 15 x 128 = 7680 in magnitude,
            // so four steps add up in int16 before one widening `vpmaddwd`.
            let widen = (s - first) % 4 == 3 || s == last;
            for (i, (d, pr)) in dot.iter_mut().zip(pairs.iter_mut()).enumerate() {
                let xq = q.as_ptr().add(i * k + s * STEP);
                let xl = _mm256_set1_epi32(std::ptr::read_unaligned(xq as *const i32));
                let xh = _mm256_set1_epi32(std::ptr::read_unaligned(xq.add(4) as *const i32));
                for h in 0..2 {
                    let step = _mm256_add_epi16(_mm256_maddubs_epi16(lo[h], xl), _mm256_maddubs_epi16(hi[h], xh));
                    pr[h] = _mm256_add_epi16(pr[h], step);
                    if widen {
                        d[h] = _mm256_add_epi32(d[h], _mm256_madd_epi16(pr[h], ones));
                        pr[h] = _mm256_setzero_si256();
                    }
                }
            }
        }
        let at = (blk * groups + b * ab / w.group) * BLOCK + half * 16;
        let (sc, mn) = scale_min(w, at);
        for i in 0..R {
            let (xs, xq) = (_mm256_set1_ps(scale[i * nb + b]), _mm256_set1_ps(qsum[i * nb + b]));
            for h in 0..2 {
                let t = _mm256_mul_ps(_mm256_cvtepi32_ps(dot[i][h]), sc[h]);
                acc[i][h] = _mm256_fmadd_ps(t, xs, acc[i][h]);
                acc[i][h] = _mm256_fnmadd_ps(mn[h], xq, acc[i][h]);
            }
        }
    }
    for (i, a) in acc.iter().enumerate() {
        _mm256_storeu_ps(out.as_mut_ptr().add(i * BLOCK), a[0]);
        _mm256_storeu_ps(out.as_mut_ptr().add(i * BLOCK + 8), a[1]);
    }
}

/// One block of inputs (a multiple of 32) to int8 (see
/// `int4::quantize_block`), with 8-lane vectors.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn quantize_block(xs: &[f32], qs: &mut [i8]) -> (f32, i32) {
    let n = xs.len().min(qs.len()) / 32 * 32;
    let sign = _mm256_set1_ps(-0.0);
    let mut amax = _mm256_setzero_ps();
    for c in (0..n).step_by(8) {
        amax = _mm256_max_ps(amax, _mm256_andnot_ps(sign, _mm256_loadu_ps(xs.as_ptr().add(c))));
    }
    let amax = hmax(amax);
    let inv = _mm256_set1_ps(if amax > 0.0 { 127.0 / amax } else { 0.0 });
    let mut sum = _mm256_setzero_si256();
    // The packs interleave 128-bit lanes; this puts the 4-byte runs back in order.
    let order = _mm256_setr_epi32(0, 4, 1, 5, 2, 6, 3, 7);
    for c in (0..n).step_by(32) {
        // Round to nearest, ties to even (the default rounding mode).
        let q: [__m256i; 4] = std::array::from_fn(|j| {
            _mm256_cvtps_epi32(_mm256_mul_ps(_mm256_loadu_ps(xs.as_ptr().add(c + 8 * j)), inv))
        });
        for v in &q {
            sum = _mm256_add_epi32(sum, *v);
        }
        let bytes = _mm256_packs_epi16(_mm256_packs_epi32(q[0], q[1]), _mm256_packs_epi32(q[2], q[3]));
        _mm256_storeu_si256(
            qs.as_mut_ptr().add(c) as *mut __m256i,
            _mm256_permutevar8x32_epi32(bytes, order),
        );
    }
    let s = _mm_add_epi32(_mm256_castsi256_si128(sum), _mm256_extracti128_si256(sum, 1));
    let s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0b01_00_11_10));
    let s = _mm_add_epi32(s, _mm_shuffle_epi32(s, 0b10_11_00_01));
    (amax / 127.0, _mm_cvtsi128_si32(s))
}

/// The scales and scale * zero of 16 outputs from `at` (two vectors each).
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn scale_min(w: &Int4Matrix, at: usize) -> ([__m256; 2], [__m256; 2]) {
    let (s, m) = (w.scale.as_ptr().add(at), w.min.as_ptr().add(at));
    (
        [_mm256_loadu_ps(s), _mm256_loadu_ps(s.add(8))],
        [_mm256_loadu_ps(m), _mm256_loadu_ps(m.add(8))],
    )
}

/// Sum of the 8 lanes.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn hsum(v: __m256) -> f32 {
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    _mm_cvtss_f32(_mm_add_ss(s, _mm_shuffle_ps(s, s, 1)))
}

/// Largest of the 8 lanes.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn hmax(v: __m256) -> f32 {
    let m = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
    let m = _mm_max_ps(m, _mm_movehl_ps(m, m));
    _mm_cvtss_f32(_mm_max_ss(m, _mm_shuffle_ps(m, m, 1)))
}

/// exp of 8 lanes (see `exp_in_place`): the AVX-512 form's range reduction
/// and polynomial at half the width.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn exp8(x: __m256) -> __m256 {
    let x = _mm256_min_ps(_mm256_max_ps(x, _mm256_set1_ps(-87.0)), _mm256_set1_ps(88.0));
    let y = _mm256_mul_ps(x, _mm256_set1_ps(std::f32::consts::LOG2_E));
    let n = _mm256_round_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(y);
    let f = _mm256_sub_ps(y, n);
    let c = |v: f32| _mm256_set1_ps(v);
    let mut p = _mm256_fmadd_ps(f, c(0.000_154_035_3), c(0.001_333_355));
    p = _mm256_fmadd_ps(f, p, c(0.009_618_129));
    p = _mm256_fmadd_ps(f, p, c(0.055_504_11));
    p = _mm256_fmadd_ps(f, p, c(0.240_226_5));
    p = _mm256_fmadd_ps(f, p, c(std::f32::consts::LN_2));
    p = _mm256_fmadd_ps(f, p, c(1.0));
    let e = _mm256_slli_epi32::<23>(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)));
    _mm256_mul_ps(p, _mm256_castsi256_ps(e))
}

/// Applies `f` to `xs` 8 lanes at a time in place, the last partial vector
/// through a zero-padded copy; returns the sum of the results.
#[target_feature(enable = "avx2,fma")]
#[inline]
unsafe fn map8(xs: &mut [f32], f: impl Fn(__m256) -> __m256) -> f32 {
    let mut sum = _mm256_setzero_ps();
    let mut chunks = xs.chunks_exact_mut(8);
    for c in &mut chunks {
        let e = f(_mm256_loadu_ps(c.as_ptr()));
        _mm256_storeu_ps(c.as_mut_ptr(), e);
        sum = _mm256_add_ps(sum, e);
    }
    let rest = chunks.into_remainder();
    let mut tail = 0.0;
    if !rest.is_empty() {
        let mut buf = [0.0f32; 8];
        buf[..rest.len()].copy_from_slice(rest);
        _mm256_storeu_ps(buf.as_mut_ptr(), f(_mm256_loadu_ps(buf.as_ptr())));
        rest.copy_from_slice(&buf[..rest.len()]);
        tail = rest.iter().sum();
    }
    hsum(sum) + tail
}

#[target_feature(enable = "avx2,fma")]
pub unsafe fn exp_in_place(xs: &mut [f32]) -> f32 {
    map8(xs, |v| exp8(v))
}

/// Softmax of one row in place: max, exp(x - max) and its sum, scale.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn softmax(row: &mut [f32]) {
    let mut mx = _mm256_set1_ps(f32::NEG_INFINITY);
    let mut chunks = row.chunks_exact(8);
    for c in &mut chunks {
        mx = _mm256_max_ps(mx, _mm256_loadu_ps(c.as_ptr()));
    }
    let max = chunks.remainder().iter().fold(hmax(mx), |m, &x| m.max(x));
    let m = _mm256_set1_ps(max);
    let inv = _mm256_set1_ps(1.0 / map8(row, |v| exp8(_mm256_sub_ps(v, m))));
    map8(row, |v| _mm256_mul_ps(v, inv));
}

/// out = g u / (1 + exp(-g)).
#[target_feature(enable = "avx2,fma")]
pub unsafe fn silu_mul(g: &[f32], u: &[f32], out: &mut [f32]) {
    let len = g.len().min(u.len()).min(out.len());
    let (one, zero) = (_mm256_set1_ps(1.0), _mm256_setzero_ps());
    let n8 = len / 8 * 8;
    let f = |gv: __m256, uv: __m256| {
        let e = exp8(_mm256_sub_ps(zero, gv));
        _mm256_div_ps(_mm256_mul_ps(gv, uv), _mm256_add_ps(one, e))
    };
    for at in (0..n8).step_by(8) {
        let y = f(_mm256_loadu_ps(g.as_ptr().add(at)), _mm256_loadu_ps(u.as_ptr().add(at)));
        _mm256_storeu_ps(out.as_mut_ptr().add(at), y);
    }
    if n8 < len {
        let (mut gb, mut ub, mut ob) = ([0.0f32; 8], [0.0f32; 8], [0.0f32; 8]);
        gb[..len - n8].copy_from_slice(&g[n8..len]);
        ub[..len - n8].copy_from_slice(&u[n8..len]);
        _mm256_storeu_ps(
            ob.as_mut_ptr(),
            f(_mm256_loadu_ps(gb.as_ptr()), _mm256_loadu_ps(ub.as_ptr())),
        );
        out[n8..len].copy_from_slice(&ob[..len - n8]);
    }
}

#[target_feature(enable = "avx2,fma")]
pub unsafe fn sum(xs: &[f32]) -> f32 {
    let mut acc = _mm256_setzero_ps();
    let mut chunks = xs.chunks_exact(8);
    for c in &mut chunks {
        acc = _mm256_add_ps(acc, _mm256_loadu_ps(c.as_ptr()));
    }
    hsum(acc) + chunks.remainder().iter().sum::<f32>()
}

#[target_feature(enable = "avx2,fma")]
pub unsafe fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let n8 = n / 8 * 8;
    let mut acc = _mm256_setzero_ps();
    for i in (0..n8).step_by(8) {
        acc = _mm256_fmadd_ps(
            _mm256_loadu_ps(a.as_ptr().add(i)),
            _mm256_loadu_ps(b.as_ptr().add(i)),
            acc,
        );
    }
    hsum(acc) + (n8..n).map(|i| a[i] * b[i]).sum::<f32>()
}
