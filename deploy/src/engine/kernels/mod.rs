//! Matrix kernels of the CPU engine: y [m, n] = x [m, k] W^T for W [n, k]
//! held in f32 or in 4-bit codes (see `int4`), plus the vector maths the
//! decoder needs (exp, SiLU, dot products). Runtime CPU-feature dispatch
//! (AVX-512 with or without VNNI, AVX2 + FMA, else portable); rayon splits
//! the work when it is large enough to pay for the hand-off.
//!
//! f32 weights are held k-major ([k, n]): each input value is broadcast
//! against a row of W^T into tiles of 4 inputs x 32 (or 16) outputs, with no
//! horizontal sums.

mod int4;
#[cfg(target_arch = "x86_64")]
mod x86;

pub use int4::{matmul_int4, Int4Matrix, QuantRows, TILE_ROWS};

use rayon::prelude::*;

/// Which instruction set the kernels use, detected once.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// AVX-512 F + BW with VNNI: int8 dot products for W4A8.
    Avx512Vnni,
    /// AVX-512 F + BW (with AVX2 + FMA for the kernels that have no 512-bit form).
    Avx512,
    Avx2Fma,
    Portable,
}

impl Isa {
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            let avx2 = has!("avx2") && has!("fma");
            if avx2 && has!("avx512f") && has!("avx512bw") {
                return if has!("avx512vnni") {
                    Self::Avx512Vnni
                } else {
                    Self::Avx512
                };
            }
            if avx2 {
                return Self::Avx2Fma;
            }
        }
        Self::Portable
    }

    /// Every instruction set this CPU can run, the portable one first.
    pub fn available() -> Vec<Self> {
        let best = Self::detect();
        [Self::Portable, Self::Avx2Fma, Self::Avx512, Self::Avx512Vnni]
            .into_iter()
            .filter(|i| i.rank() <= best.rank())
            .collect()
    }

    fn rank(self) -> u8 {
        match self {
            Self::Portable => 0,
            Self::Avx2Fma => 1,
            Self::Avx512 => 2,
            Self::Avx512Vnni => 3,
        }
    }

    /// The instruction set called `name` (as `name()` spells it), if this
    /// CPU can run it.
    pub fn from_name(name: &str) -> crate::Result<Self> {
        let all = Self::available();
        all.iter().copied().find(|i| i.name() == name).ok_or_else(|| {
            let names: Vec<&str> = all.iter().map(|i| i.name()).collect();
            crate::Error::Invalid(format!("instruction set `{name}`: this CPU runs {}", names.join(", ")))
        })
    }

    pub fn avx512(self) -> bool {
        matches!(self, Self::Avx512 | Self::Avx512Vnni)
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Avx512Vnni => "avx512+vnni",
            Self::Avx512 => "avx512",
            Self::Avx2Fma => "avx2+fma",
            Self::Portable => "portable",
        }
    }
}

/// What the Int4 kernels multiply the 4-bit codes with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Activations {
    /// The f32 inputs as they are (the exact path: the dequantized weight's
    /// product up to f32 rounding).
    F32,
    /// Inputs quantized to int8 per row and block of 64 columns (32 when
    /// the group size is not a multiple of 64), integer dot products
    /// (AVX-512 VNNI `vpdpbusd`, else AVX2 `vpmaddubsw`), as llama.cpp's
    /// Q4_0 x Q8_0.
    Int8,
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
    pub fn matmul(&self, isa: Isa, act: Activations, x: &[f32], m: usize, y: &mut [f32]) {
        match self {
            Self::F32(w) => matmul_kmajor(isa, &w.wt, w.n, w.k, x, m, y),
            Self::Int4(w) => matmul_int4(isa, act, w, x, m, y),
        }
    }
}

/// Below this many multiply-adds a product runs on the calling thread:
/// handing tiny products to the pool costs more than it saves.
const PARALLEL_MACS: usize = 1 << 18;

thread_local! {
    /// Set while the caller has split the work over the threads itself.
    static ON_THIS_THREAD: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` with every product on the calling thread: for callers that
/// split the work over the threads themselves.
pub fn on_this_thread<R>(f: impl FnOnce() -> R) -> R {
    let before = ON_THIS_THREAD.replace(true);
    let r = f();
    ON_THIS_THREAD.set(before);
    r
}

/// Whether a product of `macs` multiply-adds should be split over threads.
fn parallel(macs: usize) -> bool {
    macs >= PARALLEL_MACS && !ON_THIS_THREAD.get()
}

/// y's pointer, shared by tasks that write disjoint parts of it.
#[derive(Clone, Copy)]
pub(super) struct SharedOut(pub(super) *mut f32);
impl SharedOut {
    /// The pointer to element i (a method, so closures capture the whole
    /// wrapper rather than the raw pointer field).
    ///
    /// # Safety
    /// i must lie inside the slice the pointer came from.
    pub(super) unsafe fn at(&self, i: usize) -> *mut f32 {
        self.0.add(i)
    }
}

// SAFETY: the tasks holding it write disjoint elements (see `matmul_int4` and `matmul_kmajor`).
unsafe impl Send for SharedOut {}
// SAFETY: as above.
unsafe impl Sync for SharedOut {}

/// Runs `f` on every task's block, in parallel only when the work is large.
fn for_blocks(out: &mut [f32], block: usize, macs: usize, f: impl Fn(usize, &mut [f32]) + Sync + Send) {
    if !parallel(macs) {
        out.chunks_mut(block).enumerate().for_each(|(t, b)| f(t, b));
    } else {
        out.par_chunks_mut(block).enumerate().for_each(|(t, b)| f(t, b));
    }
}

/// Runs `f(task)` for every task, in parallel only when the work is large.
fn for_tasks(tasks: usize, macs: usize, f: impl Fn(usize) + Sync + Send) {
    if !parallel(macs) || tasks == 1 {
        (0..tasks).for_each(f);
    } else {
        (0..tasks).into_par_iter().for_each(f);
    }
}

/// Input rows per parallel task of the broadcast kernel.
const INPUT_ROWS_PER_TASK: usize = 16;

/// Outputs per parallel task of the broadcast kernel when it splits by
/// outputs.
const STRIP: usize = 64;

/// A weight larger than this [bytes] does not stay in one core's cache.
const CACHE_BYTES: usize = 1 << 20;

/// y [m, n] = x [m, k] W^T with W held k-major, wt [k, n]: each input row's
/// values broadcast against rows of wt (no horizontal sums, no transpose).
/// Tasks take blocks of input rows; or strips of outputs when there are few
/// rows, or when the weight is larger than a core's cache (each block of
/// rows would stream all of it, while a strip stays in cache for every row).
pub fn matmul_kmajor(isa: Isa, wt: &[f32], n: usize, k: usize, x: &[f32], m: usize, y: &mut [f32]) {
    let few_rows = m < 2 * INPUT_ROWS_PER_TASK;
    if (few_rows || 4 * n * k > CACHE_BYTES) && n >= 2 * STRIP && parallel(n * k * m) {
        let out = SharedOut(y.as_mut_ptr());
        for_tasks(n.div_ceil(STRIP), n * k * m, |s| {
            let (j0, cols) = (s * STRIP, STRIP.min(n - s * STRIP));
            let mut strip = vec![0.0f32; m * cols];
            kmajor_strided(isa, &wt[j0..], n, cols, k, x, m, &mut strip);
            for i in 0..m {
                // SAFETY: each task writes only its own strip's columns of y [m, n].
                unsafe { std::ptr::copy_nonoverlapping(strip.as_ptr().add(i * cols), out.at(i * n + j0), cols) };
            }
        });
        return;
    }
    for_blocks(y, INPUT_ROWS_PER_TASK * n, n * k * m, |t, block| {
        let i0 = t * INPUT_ROWS_PER_TASK;
        let rows = block.len() / n;
        kmajor_strided(isa, wt, n, n, k, &x[i0 * k..(i0 + rows) * k], rows, block);
    });
}

/// The broadcast kernel on the calling thread, over the first n columns of
/// wt [k, ld]: y [m, n] = x [m, k] wt[.., ..n].
#[allow(clippy::too_many_arguments)]
pub fn kmajor_strided(isa: Isa, wt: &[f32], ld: usize, n: usize, k: usize, x: &[f32], m: usize, y: &mut [f32]) {
    assert!(n <= ld && wt.len() >= (k.max(1) - 1) * ld + n && x.len() >= m * k && y.len() >= m * n);
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: each Isa is only detected when the CPU has its features;
        // the slices are as long as the kernel reads (checked above).
        Isa::Avx512 | Isa::Avx512Vnni => unsafe { x86::avx512::kmajor(wt, ld, n, k, x, m, y) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as above.
        Isa::Avx2Fma => unsafe { x86::avx2::kmajor(wt, ld, n, k, x, m, y) },
        _ => portable_kmajor(wt, ld, n, k, x, m, y),
    }
}

fn portable_kmajor(wt: &[f32], ld: usize, n: usize, k: usize, x: &[f32], m: usize, y: &mut [f32]) {
    for i in 0..m {
        let out = &mut y[i * n..(i + 1) * n];
        out.iter_mut().for_each(|v| *v = 0.0);
        for c in 0..k {
            let xv = x[i * k + c];
            out.iter_mut()
                .zip(&wt[c * ld..c * ld + n])
                .for_each(|(o, w)| *o += xv * w);
        }
    }
}

/// exp of every value in place (inputs clamped to [-87, 88]); returns their
/// sum. 2^(x log2 e) with the exponent's integer part put into the float's
/// bits and a degree-6 polynomial for the fraction (relative error about
/// 2e-7).
pub fn exp_in_place(isa: Isa, xs: &mut [f32]) -> f32 {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: each Isa is only detected when the CPU has its features.
        Isa::Avx512 | Isa::Avx512Vnni => unsafe { x86::avx512::exp_in_place(xs) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Avx2Fma is only detected with AVX2 and FMA.
        Isa::Avx2Fma => unsafe { x86::avx2::exp_in_place(xs) },
        _ => xs
            .iter_mut()
            .map(|x| {
                *x = exp_scalar(*x);
                *x
            })
            .sum(),
    }
}

/// The scalar form of `exp_in_place`'s approximation.
#[inline(always)]
fn exp_scalar(x: f32) -> f32 {
    let y = x.clamp(-87.0, 88.0) * std::f32::consts::LOG2_E;
    let n = y.round();
    let f = y - n; // [-0.5, 0.5]
    f32::from_bits(((n as i32 + 127) as u32) << 23) * exp2_fraction(f)
}

/// 2^f for f in [-0.5, 0.5]: Taylor coefficients of e^(f ln 2) to degree 6.
#[inline(always)]
fn exp2_fraction(f: f32) -> f32 {
    1.0 + f
        * (std::f32::consts::LN_2
            + f * (0.240_226_5 + f * (0.055_504_11 + f * (0.009_618_129 + f * (0.001_333_355 + f * 0.000_154_035_3)))))
}

/// out = silu(g) * u = g u / (1 + exp(-g)), elementwise.
pub fn silu_mul(isa: Isa, g: &[f32], u: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if isa.avx512() {
        // SAFETY: both Avx512 kinds are only detected with AVX-512 F.
        return unsafe { x86::avx512::silu_mul(g, u, out) };
    }
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx2Fma {
        // SAFETY: Avx2Fma is only detected with AVX2 and FMA.
        return unsafe { x86::avx2::silu_mul(g, u, out) };
    }
    out.iter_mut().zip(g).for_each(|(o, &g)| *o = -g);
    exp_in_place(isa, out);
    for ((o, &g), &u) in out.iter_mut().zip(g).zip(u) {
        *o = g * u / (1.0 + *o);
    }
}

/// Softmax of one row in place.
pub fn softmax(isa: Isa, row: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if isa.avx512() {
        // SAFETY: both Avx512 kinds are only detected with AVX-512 F.
        return unsafe { x86::avx512::softmax(row) };
    }
    #[cfg(target_arch = "x86_64")]
    if isa == Isa::Avx2Fma {
        // SAFETY: Avx2Fma is only detected with AVX2 and FMA.
        return unsafe { x86::avx2::softmax(row) };
    }
    let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
    row.iter_mut().for_each(|x| *x -= max);
    let inv = 1.0 / exp_in_place(isa, row);
    row.iter_mut().for_each(|x| *x *= inv);
}

/// Sum of the values.
pub fn sum(isa: Isa, xs: &[f32]) -> f32 {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: each Isa is only detected when the CPU has its features.
        Isa::Avx512 | Isa::Avx512Vnni => unsafe { x86::avx512::sum(xs) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Avx2Fma is only detected with AVX2 and FMA.
        Isa::Avx2Fma => unsafe { x86::avx2::sum(xs) },
        _ => xs.iter().sum(),
    }
}

/// Dot product of two equally long vectors.
pub fn dot(isa: Isa, a: &[f32], b: &[f32]) -> f32 {
    match isa {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: each Isa is only detected when the CPU has its features.
        Isa::Avx512 | Isa::Avx512Vnni => unsafe { x86::avx512::dot(a, b) },
        #[cfg(target_arch = "x86_64")]
        // SAFETY: Avx2Fma is only detected with AVX2 and FMA.
        Isa::Avx2Fma => unsafe { x86::avx2::dot(a, b) },
        _ => dot_portable(a, b),
    }
}

/// Dot product with four partial sums.
fn dot_portable(a: &[f32], b: &[f32]) -> f32 {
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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    pub(crate) fn reference(w: &[f32], n: usize, k: usize, x: &[f32], m: usize) -> Vec<f32> {
        let mut y = vec![0.0f32; m * n];
        for i in 0..m {
            for r in 0..n {
                y[i * n + r] = (0..k).map(|c| w[r * k + c] as f64 * x[i * k + c] as f64).sum::<f64>() as f32;
            }
        }
        y
    }

    pub(crate) fn close(a: &[f32], b: &[f32], tol: f32) -> f32 {
        let d = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max);
        assert!(d < tol, "max difference {d}");
        d
    }

    #[test]
    fn fast_exp_and_silu_match_the_library() {
        let mut xs: Vec<f32> = (0..2000).map(|i| -(i as f32) * 0.04 + 8.0).collect(); // 8 down to -72
        xs.extend([-200.0, 150.0, 0.0]);
        let want: Vec<f32> = xs.iter().map(|x| x.clamp(-87.0, 88.0).exp()).collect();
        for isa in Isa::available() {
            let mut v = xs.clone();
            let sum = exp_in_place(isa, &mut v);
            // The range reduction x log2 e rounds in f32: relative error grows with |x|.
            for ((a, b), x) in v.iter().zip(&want).zip(&xs) {
                assert!(
                    (a - b).abs() <= 1e-6 * (1.0 + x.abs().min(88.0)) * b + 1e-38,
                    "{isa:?} exp({x}): {a} vs {b}"
                );
            }
            let total: f32 = want.iter().sum();
            assert!((sum - total).abs() <= 1e-5 * total, "{isa:?}: {sum} vs {total}");
            let u: Vec<f32> = xs.iter().map(|x| x * 0.5 - 1.0).collect();
            let mut out = vec![0.0; xs.len()];
            silu_mul(isa, &xs, &u, &mut out);
            for ((o, g), u) in out.iter().zip(&xs).zip(&u) {
                let want = g / (1.0 + (-g).exp()) * u;
                assert!(
                    (o - want).abs() <= 1e-5 * (1.0 + want.abs()),
                    "silu({g}) {u}: {o} vs {want}"
                );
            }
        }
        xs.clear();
        assert_eq!(exp_in_place(Isa::Portable, &mut xs), 0.0);
        let row: Vec<f32> = (0..37).map(|i| (i as f32 * 0.7).sin() * 5.0).collect();
        let max = row.iter().fold(f32::NEG_INFINITY, |m, &x| m.max(x));
        let total: f32 = row.iter().map(|x| (x - max).exp()).sum();
        for isa in Isa::available() {
            let mut r = row.clone();
            softmax(isa, &mut r);
            for (p, x) in r.iter().zip(&row) {
                assert!((p - (x - max).exp() / total).abs() < 1e-6, "{isa:?} softmax");
            }
        }
    }

    #[test]
    fn f32_kernels_match_the_scalar_reference_on_odd_shapes() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        // The last shape is split by output strips (few rows, large enough to
        // run in parallel), 300 outputs not a multiple of the strip. 16 and
        // 24 outputs over 19 rows: a convolution's narrow products (full and
        // masked 16-wide strips, full and partial tiles of rows). 120 keys
        // of 16 values over 13 queries: attention's scores (a tail of 8
        // outputs); 13, 27 and 8 outputs: masked and full 8-wide tails.
        for (n, k, m) in [
            (16, 27, 19),
            (24, 144, 19),
            (7, 13, 1),
            (33, 100, 5),
            (17, 129, 3),
            (64, 64, 9),
            (40, 96, 37),
            (300, 1000, 3),
            (120, 16, 13),
            (13, 5, 7),
            (27, 50, 12),
            (8, 33, 6),
        ] {
            let w: Vec<f32> = (0..n * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let x: Vec<f32> = (0..m * k).map(|_| rng.random_range(-1.0..1.0)).collect();
            let want = reference(&w, n, k, &x, m);
            let f = F32Matrix::new(n, k, &w);
            for isa in Isa::available() {
                let mut y = vec![0.0; m * n];
                matmul_kmajor(isa, &f.wt, n, k, &x, m, &mut y);
                close(&y, &want, 1e-4);
                let d = dot(isa, &w[..k], &x[..k]) - reference(&w[..k], 1, k, &x[..k], 1)[0];
                assert!(d.abs() < 1e-4, "{isa:?} dot off by {d}");
            }
        }
    }
}
