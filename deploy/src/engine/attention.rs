//! The KV cache and causal grouped-query attention over it.
//!
//! Per layer and key/value head the cache holds the keys transposed,
//! [head_dim, cap] (position j in column j), and the values [cap, head_dim],
//! zero past the filled positions. Both products of attention are then the
//! broadcast kernel over the cache as it lies: S = Q K^T reads K^T row by
//! row, O = P V reads V row by row, with no copies or transposes per call.

use rayon::prelude::*;

use super::kernels::{self, Isa};

/// Positions are allocated in multiples of this (the kernels' tile width).
const ALIGN: usize = 32;

/// Query rows per score tile.
const ROWS: usize = 16;

/// Cached keys and values of every layer.
#[derive(Debug, Clone, Default)]
pub struct Kv {
    /// [layer * kv_heads + g]: keys transposed [head_dim, cap].
    kt: Vec<Vec<f32>>,
    /// [layer * kv_heads + g]: values [cap, head_dim].
    v: Vec<Vec<f32>>,
    kv_heads: usize,
    head_dim: usize,
    cap: usize,
    /// Filled positions.
    pub len: usize,
}

impl Kv {
    pub fn new(layers: usize, kv_heads: usize, head_dim: usize) -> Self {
        Self {
            kt: vec![Vec::new(); layers * kv_heads],
            v: vec![Vec::new(); layers * kv_heads],
            kv_heads,
            head_dim,
            cap: 0,
            len: 0,
        }
    }

    /// Makes room for `positions` in all (the filled ones kept).
    pub fn reserve(&mut self, positions: usize) {
        if positions <= self.cap {
            return;
        }
        let cap = positions.max(2 * self.cap).div_ceil(ALIGN) * ALIGN;
        *self = self.copy_with_cap(cap);
    }

    /// A copy of the filled positions with room for `extra` more.
    pub fn fork(&self, extra: usize) -> Self {
        self.copy_with_cap((self.len + extra).div_ceil(ALIGN) * ALIGN)
    }

    fn copy_with_cap(&self, cap: usize) -> Self {
        let (hd, len) = (self.head_dim, self.len);
        let kt = self
            .kt
            .iter()
            .map(|old| {
                let mut kt = vec![0.0f32; hd * cap];
                for c in 0..hd {
                    kt[c * cap..c * cap + len].copy_from_slice(&old[c * self.cap..c * self.cap + len]);
                }
                kt
            })
            .collect();
        let v = self
            .v
            .iter()
            .map(|old| {
                let mut v = vec![0.0f32; cap * hd];
                v[..len * hd].copy_from_slice(&old[..len * hd]);
                v
            })
            .collect();
        Self { kt, v, cap, ..*self }
    }

    /// Writes layer l's keys and values [t, kv_heads * head_dim] of the
    /// positions len..len + t (room reserved first).
    pub fn write(&mut self, l: usize, k: &[f32], v: &[f32], t: usize) {
        let (nkv, hd, cap, p0) = (self.kv_heads, self.head_dim, self.cap, self.len);
        for g in 0..nkv {
            let (kt, vs) = (&mut self.kt[l * nkv + g], &mut self.v[l * nkv + g]);
            for i in 0..t {
                let src = (i * nkv + g) * hd;
                for c in 0..hd {
                    kt[c * cap + p0 + i] = k[src + c];
                }
                vs[(p0 + i) * hd..(p0 + i + 1) * hd].copy_from_slice(&v[src..src + hd]);
            }
        }
    }
}

/// Causal grouped-query attention of t new queries q [t, h * hd] at
/// positions p0..p0 + t over layer l's cache (filled up to p0 + t);
/// returns [t, h * hd]. Per key/value head, the queries of the heads that
/// share it are stacked (rows (position, head)), so each cached row is read
/// once for all of them; scores are computed only up to each tile's last
/// visible position.
pub fn attention(isa: Isa, q: &[f32], kv: &Kv, l: usize, t: usize, p0: usize, h: usize) -> Vec<f32> {
    let (nkv, hd, cap) = (kv.kv_heads, kv.head_dim, kv.cap);
    let rep = h / nkv;
    let scale = 1.0 / (hd as f32).sqrt();
    let group = |g: usize| {
        let (kt, vs) = (&kv.kt[l * nkv + g], &kv.v[l * nkv + g]);
        // Queries of heads g * rep.. (g + 1) * rep, rows (position, head), scaled.
        let mut qg = vec![0.0f32; t * rep * hd];
        for i in 0..t {
            for (c, &x) in q[(i * h + g * rep) * hd..(i * h + (g + 1) * rep) * hd]
                .iter()
                .enumerate()
            {
                qg[i * rep * hd + c] = x * scale;
            }
        }
        let mut out = vec![0.0f32; t * rep * hd];
        let mut s = Vec::new();
        for r0 in (0..t * rep).step_by(ROWS) {
            let rows = ROWS.min(t * rep - r0);
            let n = (p0 + (r0 + rows - 1) / rep + 1).div_ceil(ALIGN) * ALIGN;
            s.clear();
            s.resize(rows * n, 0.0);
            kernels::kmajor_strided(isa, kt, cap, n, hd, &qg[r0 * hd..(r0 + rows) * hd], rows, &mut s); // [rows, n]
            for (row, sr) in s.chunks_mut(n).enumerate() {
                let seen = p0 + (r0 + row) / rep + 1;
                kernels::softmax(isa, &mut sr[..seen]);
                sr[seen..].iter_mut().for_each(|x| *x = 0.0);
            }
            kernels::kmajor_strided(isa, vs, hd, hd, n, &s, rows, &mut out[r0 * hd..(r0 + rows) * hd]);
            // [rows, hd]
        }
        out
    };
    let per_group: Vec<Vec<f32>> = if t * (p0 + t) * hd * h < 1 << 16 {
        (0..nkv).map(group).collect()
    } else {
        (0..nkv).into_par_iter().map(group).collect()
    };
    // Rows (position, head) of each group into [t, h * hd].
    let mut out = vec![0.0f32; t * h * hd];
    let width = rep * hd;
    for (g, og) in per_group.iter().enumerate() {
        for i in 0..t {
            out[i * h * hd + g * width..i * h * hd + (g + 1) * width].copy_from_slice(&og[i * width..(i + 1) * width]);
        }
    }
    out
}
