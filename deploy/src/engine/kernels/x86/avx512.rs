//! The AVX-512 forms (F + BW; VNNI for the int8 products).

use super::super::int4::{Int4Matrix, Out, BLOCK, STEP, STEP_BYTES, TILE_ROWS};
use std::arch::x86_64::*;

/// The k-major broadcast kernel with 16-lane vectors: tiles of 4 input
/// rows x 32 outputs.
#[target_feature(enable = "avx512f")]
pub unsafe fn kmajor(wt: &[f32], ld: usize, n: usize, k: usize, x: &[f32], m: usize, y: &mut [f32]) {
    let n32 = n / 32 * 32;
    let (wp, xp, yp) = (wt.as_ptr(), x.as_ptr(), y.as_mut_ptr());
    // Strips of 32 outputs outermost: a strip of W^T stays in L1 while
    // every input row runs over it.
    let mut j0 = 0;
    while j0 < n32 {
        let mut i0 = 0;
        while i0 < m {
            let mi = (m - i0).min(4);
            let mut acc = [[_mm512_setzero_ps(); 2]; 4];
            if mi == 1 {
                // One input row: the four accumulator pairs take the
                // columns in turn, so the FMAs do not wait on each other.
                for c in 0..k {
                    let w0 = _mm512_loadu_ps(wp.add(c * ld + j0));
                    let w1 = _mm512_loadu_ps(wp.add(c * ld + j0 + 16));
                    let xa = _mm512_set1_ps(*xp.add(i0 * k + c));
                    let a = &mut acc[c % 4];
                    a[0] = _mm512_fmadd_ps(w0, xa, a[0]);
                    a[1] = _mm512_fmadd_ps(w1, xa, a[1]);
                }
                let [a0, a1, a2, a3] = acc;
                acc[0] = [0, 1].map(|h| _mm512_add_ps(_mm512_add_ps(a0[h], a1[h]), _mm512_add_ps(a2[h], a3[h])));
            } else {
                for c in 0..k {
                    let w0 = _mm512_loadu_ps(wp.add(c * ld + j0));
                    let w1 = _mm512_loadu_ps(wp.add(c * ld + j0 + 16));
                    for (a, acca) in acc.iter_mut().enumerate().take(mi) {
                        let xa = _mm512_set1_ps(*xp.add((i0 + a) * k + c));
                        acca[0] = _mm512_fmadd_ps(w0, xa, acca[0]);
                        acca[1] = _mm512_fmadd_ps(w1, xa, acca[1]);
                    }
                }
            }
            for (a, acca) in acc.iter().enumerate().take(mi) {
                _mm512_storeu_ps(yp.add((i0 + a) * n + j0), acca[0]);
                _mm512_storeu_ps(yp.add((i0 + a) * n + j0 + 16), acca[1]);
            }
            i0 += mi;
        }
        j0 += 32;
    }
    // Outputs past the last multiple of 32 (all of them for the narrow
    // products of a convolution with 16 channels): strips of 16, the last
    // one masked, over tiles of 8 input rows.
    let mut j0 = n32;
    while j0 < n {
        let cols = (n - j0).min(16);
        let mask: __mmask16 = if cols == 16 { 0xffff } else { (1u16 << cols) - 1 };
        let mut i0 = 0;
        while i0 < m {
            let rows = (m - i0).min(8);
            let (xs, ys) = (xp.add(i0 * k), yp.add(i0 * n + j0));
            match rows {
                8 => strip16::<8>(wp.add(j0), ld, k, xs, ys, n, mask),
                7 => strip16::<7>(wp.add(j0), ld, k, xs, ys, n, mask),
                6 => strip16::<6>(wp.add(j0), ld, k, xs, ys, n, mask),
                5 => strip16::<5>(wp.add(j0), ld, k, xs, ys, n, mask),
                4 => strip16::<4>(wp.add(j0), ld, k, xs, ys, n, mask),
                3 => strip16::<3>(wp.add(j0), ld, k, xs, ys, n, mask),
                2 => strip16::<2>(wp.add(j0), ld, k, xs, ys, n, mask),
                _ => strip16::<1>(wp.add(j0), ld, k, xs, ys, n, mask),
            }
            i0 += rows;
        }
        j0 += 16;
    }
}

/// R input rows (x, row stride k) x the 16 outputs of `mask` (w, row
/// stride ld) into y (row stride n). Masked-out lanes are neither read nor
/// written.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn strip16<const R: usize>(
    w: *const f32,
    ld: usize,
    k: usize,
    x: *const f32,
    y: *mut f32,
    n: usize,
    mask: __mmask16,
) {
    let mut acc = [_mm512_setzero_ps(); R];
    for c in 0..k {
        let wv = _mm512_maskz_loadu_ps(mask, w.add(c * ld));
        for (r, a) in acc.iter_mut().enumerate() {
            *a = _mm512_fmadd_ps(wv, _mm512_set1_ps(*x.add(r * k + c)), *a);
        }
    }
    for (r, a) in acc.iter().enumerate() {
        _mm512_mask_storeu_ps(y.add(r * n), mask, *a);
    }
}

/// One column's codes of a step for 16 outputs, as f32: the nibble at
/// bit `S` of each 32-bit lane, looked up in a table of 0..16 (the
/// permute reads only the low 4 bits of each lane, so no mask).
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn column<const S: u32>(v: __m512i) -> __m512 {
    let codes = _mm512_setr_ps(
        0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0, 13.0, 14.0, 15.0,
    );
    _mm512_permutexvar_ps(_mm512_srli_epi32::<S>(v), codes)
}

/// acc[i] += codes(column c of the step) * x[i, c] for the tile's rows.
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn column_fma<const S: u32, const R: usize>(
    v: [__m512i; 2],
    x: *const f32,
    k: usize,
    c: usize,
    acc: &mut [[__m512; 2]; R],
) {
    let w = [column::<S>(v[0]), column::<S>(v[1])];
    for (i, a) in acc.iter_mut().enumerate() {
        let xb = _mm512_set1_ps(*x.add(i * k + c));
        a[0] = _mm512_fmadd_ps(w[0], xb, a[0]);
        a[1] = _mm512_fmadd_ps(w[1], xb, a[1]);
    }
}

/// `rows` f32 input rows x one block of 32 Int4 outputs into out
/// [rows, 32], in tiles of 4 rows: per group, code x input sums in f32,
/// then scale and zero-point correction.
#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn rows_f32(w: &Int4Matrix, blk: usize, x: &[f32], sums: &[f32], rows: usize, out: Out) {
    let (k, groups) = (w.k, w.groups());
    for i0 in (0..rows).step_by(TILE_ROWS) {
        let (xs, ss) = (&x[i0 * k..], &sums[i0 * groups..]);
        let out = Out {
            ptr: out.ptr.add(i0 * out.ld),
            ..out
        };
        with_rows!(rows - i0, R => tile_f32_rows::<R>(w, blk, xs, ss, out))
    }
}

#[target_feature(enable = "avx512f,avx512bw")]
unsafe fn tile_f32_rows<const R: usize>(w: &Int4Matrix, blk: usize, x: &[f32], sums: &[f32], out: Out) {
    let (k, groups, steps) = (w.k, w.groups(), w.k / STEP);
    let codes = w.codes.as_ptr().add(blk * steps * STEP_BYTES);
    let xp = x.as_ptr();
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    // Independent partial sums per column (mod SETS): with few rows one
    // chain of dependent FMAs per output vector would wait on latency.
    let sets = match R {
        1 => 4,
        2 => 2,
        _ => 1,
    };
    for g in 0..groups {
        let mut parts = [[[_mm512_setzero_ps(); 2]; R]; 4];
        for s in g * w.group / STEP..(g + 1) * w.group / STEP {
            let p = codes.add(s * STEP_BYTES);
            let v = [
                _mm512_loadu_si512(p as *const _),
                _mm512_loadu_si512(p.add(64) as *const _),
            ];
            let c = s * STEP;
            column_fma::<0, R>(v, xp, k, c, &mut parts[0]);
            column_fma::<8, R>(v, xp, k, c + 1, &mut parts[1 % sets]);
            column_fma::<16, R>(v, xp, k, c + 2, &mut parts[2 % sets]);
            column_fma::<24, R>(v, xp, k, c + 3, &mut parts[3 % sets]);
            column_fma::<4, R>(v, xp, k, c + 4, &mut parts[0]);
            column_fma::<12, R>(v, xp, k, c + 5, &mut parts[1 % sets]);
            column_fma::<20, R>(v, xp, k, c + 6, &mut parts[2 % sets]);
            column_fma::<28, R>(v, xp, k, c + 7, &mut parts[3 % sets]);
        }
        let mut part = parts[0];
        for set in parts.iter().take(sets).skip(1) {
            for i in 0..R {
                for h in 0..2 {
                    part[i][h] = _mm512_add_ps(part[i][h], set[i][h]);
                }
            }
        }
        let at = (blk * groups + g) * BLOCK;
        let (sc, mn) = scale_min(w, at);
        for i in 0..R {
            let sum = _mm512_set1_ps(sums[i * groups + g]);
            for h in 0..2 {
                acc[i][h] = _mm512_fmadd_ps(part[i][h], sc[h], acc[i][h]);
                acc[i][h] = _mm512_fnmadd_ps(mn[h], sum, acc[i][h]);
            }
        }
    }
    store(&acc, out);
}

#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn store<const R: usize>(acc: &[[__m512; 2]; R], out: Out) {
    let (m0, m1) = (lanes(out.cols, 0), lanes(out.cols.max(16), 16));
    for (i, a) in acc.iter().enumerate() {
        _mm512_mask_storeu_ps(out.ptr.add(i * out.ld), m0, a[0]);
        _mm512_mask_storeu_ps(out.ptr.add(i * out.ld + 16), m1, a[1]);
    }
}

/// `rows` int8 input rows x one block of 32 Int4 outputs into out
/// [rows, 32], in tiles of 4 rows: `vpdpbusd` of the unsigned codes with
/// 4 signed inputs at a time into int32, flushed to f32 per input block
/// with both scales and the zero-point correction.
#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
pub unsafe fn rows_int8(w: &Int4Matrix, blk: usize, q: &[i8], scale: &[f32], qsum: &[f32], rows: usize, out: Out) {
    let (k, nb) = (w.k, w.k / w.act_block());
    for i0 in (0..rows).step_by(TILE_ROWS) {
        let (qs, sc, qsum) = (&q[i0 * k..], &scale[i0 * nb..], &qsum[i0 * nb..]);
        let out = Out {
            ptr: out.ptr.add(i0 * out.ld),
            ..out
        };
        with_rows!(rows - i0, R => tile_int8_rows::<R>(w, blk, qs, sc, qsum, out))
    }
}

#[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
unsafe fn tile_int8_rows<const R: usize>(w: &Int4Matrix, blk: usize, q: &[i8], scale: &[f32], qsum: &[f32], out: Out) {
    let (k, groups, steps, ab) = (w.k, w.groups(), w.k / STEP, w.act_block());
    let nb = k / ab;
    let codes = w.codes.as_ptr().add(blk * steps * STEP_BYTES);
    let qp = q.as_ptr();
    let nib = _mm512_set1_epi8(15);
    let mut acc = [[_mm512_setzero_ps(); 2]; R];
    // With one or two rows, the high nibbles' products go to their own
    // accumulators: a single chain of dependent `vpdpbusd` per output
    // vector would wait on latency.
    let split = R <= 2;
    for b in 0..nb {
        let mut dot = [[_mm512_setzero_si512(); 2]; R];
        let mut dot_hi = [[_mm512_setzero_si512(); 2]; R];
        for s in b * ab / STEP..(b + 1) * ab / STEP {
            let p = codes.add(s * STEP_BYTES);
            let (v0, v1) = (
                _mm512_loadu_si512(p as *const _),
                _mm512_loadu_si512(p.add(64) as *const _),
            );
            let lo = [_mm512_and_si512(v0, nib), _mm512_and_si512(v1, nib)];
            let hi = [
                _mm512_and_si512(_mm512_srli_epi16::<4>(v0), nib),
                _mm512_and_si512(_mm512_srli_epi16::<4>(v1), nib),
            ];
            for (i, (d, dh)) in dot.iter_mut().zip(dot_hi.iter_mut()).enumerate() {
                let xq = qp.add(i * k + s * STEP);
                let xl = _mm512_set1_epi32(std::ptr::read_unaligned(xq as *const i32));
                let xh = _mm512_set1_epi32(std::ptr::read_unaligned(xq.add(4) as *const i32));
                for h in 0..2 {
                    d[h] = _mm512_dpbusd_epi32(d[h], lo[h], xl);
                    if split {
                        dh[h] = _mm512_dpbusd_epi32(dh[h], hi[h], xh);
                    } else {
                        d[h] = _mm512_dpbusd_epi32(d[h], hi[h], xh);
                    }
                }
            }
        }
        if split {
            for (d, dh) in dot.iter_mut().zip(&dot_hi) {
                for h in 0..2 {
                    d[h] = _mm512_add_epi32(d[h], dh[h]);
                }
            }
        }
        let at = (blk * groups + b * ab / w.group) * BLOCK;
        let (sc, mn) = scale_min(w, at);
        for i in 0..R {
            let (xs, xq) = (_mm512_set1_ps(scale[i * nb + b]), _mm512_set1_ps(qsum[i * nb + b]));
            for h in 0..2 {
                let t = _mm512_mul_ps(_mm512_cvtepi32_ps(dot[i][h]), sc[h]);
                acc[i][h] = _mm512_fmadd_ps(t, xs, acc[i][h]);
                acc[i][h] = _mm512_fnmadd_ps(mn[h], xq, acc[i][h]);
            }
        }
    }
    store(&acc, out);
}

/// exp of 16 lanes (see `exp_in_place`).
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn exp16(x: __m512) -> __m512 {
    let x = _mm512_min_ps(_mm512_max_ps(x, _mm512_set1_ps(-87.0)), _mm512_set1_ps(88.0));
    let y = _mm512_mul_ps(x, _mm512_set1_ps(std::f32::consts::LOG2_E));
    let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(y);
    let f = _mm512_sub_ps(y, n);
    let c = |v: f32| _mm512_set1_ps(v);
    let mut p = _mm512_fmadd_ps(f, c(0.000_154_035_3), c(0.001_333_355));
    p = _mm512_fmadd_ps(f, p, c(0.009_618_129));
    p = _mm512_fmadd_ps(f, p, c(0.055_504_11));
    p = _mm512_fmadd_ps(f, p, c(0.240_226_5));
    p = _mm512_fmadd_ps(f, p, c(std::f32::consts::LN_2));
    p = _mm512_fmadd_ps(f, p, c(1.0));
    let e = _mm512_slli_epi32::<23>(_mm512_add_epi32(_mm512_cvtps_epi32(n), _mm512_set1_epi32(127)));
    _mm512_mul_ps(p, _mm512_castsi512_ps(e))
}

/// The lanes of the 16 values from `at`, of `len` in all.
#[inline]
fn lanes(len: usize, at: usize) -> __mmask16 {
    let left = (len - at).min(16);
    ((1u32 << left) - 1) as __mmask16
}

/// Softmax of one row in place: max, exp(x - max) and its sum, scale.
#[target_feature(enable = "avx512f")]
pub unsafe fn softmax(row: &mut [f32]) {
    let (p, len) = (row.as_mut_ptr(), row.len());
    let mut mx = _mm512_set1_ps(f32::NEG_INFINITY);
    for at in (0..len).step_by(16) {
        let m = lanes(len, at);
        mx = _mm512_mask_max_ps(mx, m, mx, _mm512_maskz_loadu_ps(m, p.add(at)));
    }
    let mx = _mm512_set1_ps(_mm512_reduce_max_ps(mx));
    let mut sum = _mm512_setzero_ps();
    for at in (0..len).step_by(16) {
        let m = lanes(len, at);
        let e = exp16(_mm512_sub_ps(_mm512_maskz_loadu_ps(m, p.add(at)), mx));
        _mm512_mask_storeu_ps(p.add(at), m, e);
        sum = _mm512_mask_add_ps(sum, m, sum, e);
    }
    let inv = _mm512_set1_ps(1.0 / _mm512_reduce_add_ps(sum));
    for at in (0..len).step_by(16) {
        let m = lanes(len, at);
        _mm512_mask_storeu_ps(p.add(at), m, _mm512_mul_ps(_mm512_maskz_loadu_ps(m, p.add(at)), inv));
    }
}

/// out = g u / (1 + exp(-g)).
#[target_feature(enable = "avx512f")]
pub unsafe fn silu_mul(g: &[f32], u: &[f32], out: &mut [f32]) {
    let len = g.len().min(u.len()).min(out.len());
    let one = _mm512_set1_ps(1.0);
    for at in (0..len).step_by(16) {
        let m = lanes(len, at);
        let gv = _mm512_maskz_loadu_ps(m, g.as_ptr().add(at));
        let uv = _mm512_maskz_loadu_ps(m, u.as_ptr().add(at));
        let e = exp16(_mm512_sub_ps(_mm512_setzero_ps(), gv));
        let y = _mm512_div_ps(_mm512_mul_ps(gv, uv), _mm512_add_ps(one, e));
        _mm512_mask_storeu_ps(out.as_mut_ptr().add(at), m, y);
    }
}

#[target_feature(enable = "avx512f")]
pub unsafe fn exp_in_place(xs: &mut [f32]) -> f32 {
    let mut sum = _mm512_setzero_ps();
    let mut chunks = xs.chunks_exact_mut(16);
    for c in &mut chunks {
        let e = exp16(_mm512_loadu_ps(c.as_ptr()));
        _mm512_storeu_ps(c.as_mut_ptr(), e);
        sum = _mm512_add_ps(sum, e);
    }
    let rest = chunks.into_remainder();
    if !rest.is_empty() {
        let mask: __mmask16 = (1u32 << rest.len()) as u16 - 1;
        let e = exp16(_mm512_maskz_loadu_ps(mask, rest.as_ptr()));
        _mm512_mask_storeu_ps(rest.as_mut_ptr(), mask, e);
        sum = _mm512_mask_add_ps(sum, mask, sum, e);
    }
    _mm512_reduce_add_ps(sum)
}

/// One block of inputs (a multiple of 16) to int8 (see
/// `int4::quantize_block`).
#[target_feature(enable = "avx512f,avx512bw")]
pub unsafe fn quantize_block(xs: &[f32], qs: &mut [i8]) -> (f32, i32) {
    let n = xs.len().min(qs.len()) / 16 * 16;
    let mut amax = _mm512_setzero_ps();
    for c in (0..n).step_by(16) {
        amax = _mm512_max_ps(amax, _mm512_abs_ps(_mm512_loadu_ps(xs.as_ptr().add(c))));
    }
    let amax = _mm512_reduce_max_ps(amax);
    let inv = _mm512_set1_ps(if amax > 0.0 { 127.0 / amax } else { 0.0 });
    let mut sum = _mm512_setzero_si512();
    for c in (0..n).step_by(16) {
        // Round to nearest, ties to even (the default rounding mode).
        let q = _mm512_cvtps_epi32(_mm512_mul_ps(_mm512_loadu_ps(xs.as_ptr().add(c)), inv));
        _mm_storeu_si128(qs.as_mut_ptr().add(c) as *mut __m128i, _mm512_cvtsepi32_epi8(q));
        sum = _mm512_add_epi32(sum, q);
    }
    (amax / 127.0, _mm512_reduce_add_epi32(sum))
}

#[target_feature(enable = "avx512f")]
pub unsafe fn sum(xs: &[f32]) -> f32 {
    let mut acc = _mm512_setzero_ps();
    let mut chunks = xs.chunks_exact(16);
    for c in &mut chunks {
        acc = _mm512_add_ps(acc, _mm512_loadu_ps(c.as_ptr()));
    }
    _mm512_reduce_add_ps(acc) + chunks.remainder().iter().sum::<f32>()
}

#[target_feature(enable = "avx512f")]
pub unsafe fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let mut acc = _mm512_setzero_ps();
    let mut i = 0;
    while i + 16 <= n {
        acc = _mm512_fmadd_ps(
            _mm512_loadu_ps(a.as_ptr().add(i)),
            _mm512_loadu_ps(b.as_ptr().add(i)),
            acc,
        );
        i += 16;
    }
    if i < n {
        let mask: __mmask16 = (1u32 << (n - i)) as u16 - 1;
        let (x, y) = (
            _mm512_maskz_loadu_ps(mask, a.as_ptr().add(i)),
            _mm512_maskz_loadu_ps(mask, b.as_ptr().add(i)),
        );
        acc = _mm512_fmadd_ps(x, y, acc);
    }
    _mm512_reduce_add_ps(acc)
}

/// The scales and scale * zero of 32 outputs from `at` (two vectors each).
#[target_feature(enable = "avx512f")]
#[inline]
unsafe fn scale_min(w: &Int4Matrix, at: usize) -> ([__m512; 2], [__m512; 2]) {
    let (s, m) = (w.scale.as_ptr().add(at), w.min.as_ptr().add(at));
    (
        [_mm512_loadu_ps(s), _mm512_loadu_ps(s.add(16))],
        [_mm512_loadu_ps(m), _mm512_loadu_ps(m.add(16))],
    )
}
