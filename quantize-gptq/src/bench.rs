//! `bevpilot bench gptq`: the Hessian and the solver at real-model widths,
//! and the time to quantize a 7B Llama-shaped model projected from them.
//!
//! Per shape (rows x cols, PyTorch layout [out, in]): a random weight and
//! random calibration sequences of `seq` tokens, fed one at a time as the
//! stage feeds them; the Hessian's time per 1k tokens, the solve (4-bit,
//! asymmetric, groups of 128, the stage's default) and the peak resident
//! memory of the shape's run (the peak is reset before each shape).

use std::time::Instant;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::Result;
use crate::gptq::{gptq, GptqConfig, Hessian};

/// One shape's measurement.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShapeTiming {
    pub rows: usize,
    pub cols: usize,
    pub tokens: usize,
    pub hessian_s_per_1k_tokens: f64,
    pub solve_s: f64,
    /// Peak resident memory while the shape ran [MB] (0 where unknown).
    pub peak_mb: f64,
}

/// Measures one shape on `tokens` calibration tokens in sequences of `seq`.
pub fn shape(rows: usize, cols: usize, tokens: usize, seq: usize, seed: u64) -> Result<ShapeTiming> {
    bevpilot_core::memory::reset_peak();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let w: Vec<f32> = (0..rows * cols).map(|_| rng.random_range(-0.05f32..0.05)).collect();
    let seq = seq.clamp(1, tokens.max(1));
    let sequences = tokens.div_ceil(seq);
    let mut h = Hessian::new(cols);
    let mut x = vec![0.0f32; seq * cols];
    let mut hessian_s = 0.0;
    for _ in 0..sequences {
        x.iter_mut().for_each(|v| *v = rng.random_range(-1.0f32..1.0));
        let t0 = Instant::now();
        h.add_sequence(&x);
        hessian_s += t0.elapsed().as_secs_f64();
    }
    drop(x);
    let cfg = GptqConfig::default();
    let t0 = Instant::now();
    let q = gptq(&w, rows, cols, &h, &cfg)?;
    let solve_s = t0.elapsed().as_secs_f64();
    std::hint::black_box(&q);
    Ok(ShapeTiming {
        rows,
        cols,
        tokens: sequences * seq,
        hessian_s_per_1k_tokens: hessian_s / (sequences * seq) as f64 * 1e3,
        solve_s,
        peak_mb: bevpilot_core::memory::peak_rss() / 1e6,
    })
}

/// A Llama-7B-shaped model: 32 layers, hidden 4096, MLP 11008, calibrated on
/// 128 x 2048 tokens.
pub const LLAMA7B_LAYERS: usize = 32;
pub const LLAMA7B_HIDDEN: usize = 4096;
pub const LLAMA7B_MLP: usize = 11008;
pub const LLAMA7B_CALIBRATION_TOKENS: usize = 128 * 2048;

/// The projected time [s] to quantize the 7B model from per-shape timings
/// (Hessians, solves), the calibration forward passes not counted: per layer,
/// as the stage runs it (one Hessian per distinct input): Hessians of width
/// 4096 for q/k/v, o and gate/up, one of width 11008 for down; solves of
/// q, k, v, o (4096 x 4096), gate and up (11008 x 4096) and down (4096 x 11008).
/// `None` unless the timings hold the four shapes.
pub fn projection_7b(t: &[ShapeTiming]) -> Option<(f64, f64)> {
    let (d, f) = (LLAMA7B_HIDDEN, LLAMA7B_MLP);
    let find = |r: usize, c: usize| t.iter().find(|x| x.rows == r && x.cols == c);
    let (sq, up, down) = (find(d, d)?, find(f, d)?, find(d, f)?);
    let k = LLAMA7B_CALIBRATION_TOKENS as f64 / 1e3;
    let hessians = 3.0 * sq.hessian_s_per_1k_tokens * k + down.hessian_s_per_1k_tokens * k;
    let solves = 4.0 * sq.solve_s + 2.0 * up.solve_s + down.solve_s;
    Some((LLAMA7B_LAYERS as f64 * hessians, LLAMA7B_LAYERS as f64 * solves))
}

/// Parses `256`, `4096x11008`: a square or rows x cols.
pub fn parse_shape(s: &str) -> std::result::Result<(usize, usize), String> {
    let bad = || format!("shape `{s}`: expected N or ROWSxCOLS, e.g. 4096x11008");
    let mut it = s.split('x').map(|p| p.trim().parse::<usize>().map_err(|_| bad()));
    let r = it.next().ok_or_else(bad)??;
    let c = it.next().transpose()?.unwrap_or(r);
    if it.next().is_some() || r == 0 || c == 0 {
        return Err(bad());
    }
    Ok((r, c))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shapes_parse_and_the_projection_needs_the_four_7b_shapes() {
        assert_eq!(parse_shape("256"), Ok((256, 256)));
        assert_eq!(parse_shape("4096x11008"), Ok((4096, 11008)));
        assert!(parse_shape("4096x").is_err() && parse_shape("0").is_err() && parse_shape("1x2x3").is_err());
        let t = |rows, cols| ShapeTiming {
            rows,
            cols,
            tokens: 1,
            hessian_s_per_1k_tokens: 1.0,
            solve_s: 1.0,
            peak_mb: 0.0,
        };
        assert_eq!(projection_7b(&[t(4096, 4096), t(11008, 4096)]), None);
        let (h, s) = projection_7b(&[t(4096, 4096), t(11008, 4096), t(4096, 11008)]).unwrap();
        assert!((h - 32.0 * 4.0 * 262.144).abs() < 1e-9 && (s - 32.0 * 7.0).abs() < 1e-9);
    }

    #[test]
    fn a_small_shape_measures() {
        let t = shape(64, 128, 256, 64, 1).unwrap();
        assert_eq!((t.rows, t.cols, t.tokens), (64, 128, 256));
        assert!(t.hessian_s_per_1k_tokens > 0.0 && t.solve_s > 0.0);
    }
}
