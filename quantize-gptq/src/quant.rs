//! The min-max uniform quantizer GPTQ uses (IST-DASLab `quant.py`, per
//! channel, no MSE search): per output row, over a block of input columns,
//!   xmin = min(0, min x), xmax = max(0, max x)
//!   sym:  xmax = max(|xmin|, xmax), xmin = -xmax (when xmin < 0), zero = (maxq + 1) / 2
//!   asym: zero = round(-xmin / scale)
//!   scale = (xmax - xmin) / maxq  (a row of zeros gets [-1, 1])
//!   code = clamp(round(x / scale) + zero, 0, maxq),  value = scale * (code - zero)
//! Rounding is to nearest, ties to even, as torch.round.

use serde::{Deserialize, Serialize};

/// Bit width and symmetry.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct QuantSpec {
    pub bits: u32,
    pub sym: bool,
}

impl QuantSpec {
    pub fn maxq(&self) -> f64 {
        ((1u64 << self.bits) - 1) as f64
    }
}

/// Scale and zero point of each output row for one group of columns.
#[derive(Debug, Clone, PartialEq)]
pub struct Params {
    pub scale: Vec<f64>,
    pub zero: Vec<f64>,
}

/// Parameters from the columns `c0..c1` of the row-major [rows, cols] matrix `w`.
pub fn find_params<T: Copy + Into<f64>>(
    spec: QuantSpec,
    w: &[T],
    rows: usize,
    cols: usize,
    c0: usize,
    c1: usize,
) -> Params {
    let maxq = spec.maxq();
    let (mut scale, mut zero) = (Vec::with_capacity(rows), Vec::with_capacity(rows));
    for r in 0..rows {
        let row = &w[r * cols + c0..r * cols + c1];
        let mut xmin = row.iter().map(|&x| x.into()).fold(f64::INFINITY, f64::min).min(0.0);
        let mut xmax = row.iter().map(|&x| x.into()).fold(f64::NEG_INFINITY, f64::max).max(0.0);
        if spec.sym {
            xmax = xmax.max(xmin.abs());
            if xmin < 0.0 {
                xmin = -xmax;
            }
        }
        if xmin == 0.0 && xmax == 0.0 {
            (xmin, xmax) = (-1.0, 1.0);
        }
        let s = (xmax - xmin) / maxq;
        scale.push(s);
        zero.push(if spec.sym {
            (maxq + 1.0) / 2.0
        } else {
            (-xmin / s).round_ties_even()
        });
    }
    Params { scale, zero }
}

/// The integer code of `x` under (scale, zero).
pub fn code(x: f64, scale: f64, zero: f64, maxq: f64) -> f64 {
    ((x / scale).round_ties_even() + zero).clamp(0.0, maxq)
}

/// The value a code stands for.
pub fn value(code: f64, scale: f64, zero: f64) -> f64 {
    scale * (code - zero)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn asymmetric_4_bit_grid_covers_the_row() {
        let spec = QuantSpec { bits: 4, sym: false };
        let w = [-1.0, 0.5, 2.0, 0.0];
        let p = find_params(spec, &w, 1, 4, 0, 4);
        assert!((p.scale[0] - 0.2).abs() < 1e-12);
        assert_eq!(p.zero[0], 5.0);
        assert_eq!(code(-1.0, p.scale[0], p.zero[0], 15.0), 0.0);
        assert_eq!(code(2.0, p.scale[0], p.zero[0], 15.0), 15.0);
        // Ties go to even, as torch.round: 0.5 / 0.2 = 2.5 -> 2.
        assert_eq!(code(0.5, p.scale[0], p.zero[0], 15.0), 7.0);
    }

    #[test]
    fn symmetric_zero_is_the_middle_and_a_zero_row_gets_a_unit_range() {
        let spec = QuantSpec { bits: 4, sym: true };
        let p = find_params(spec, &[0.0, 0.0, 0.0, -3.0, 1.0, 0.0], 2, 3, 0, 3);
        assert_eq!(p.zero, vec![8.0, 8.0]);
        assert!((p.scale[0] - 2.0 / 15.0).abs() < 1e-12); // the all-zero row
        assert!((p.scale[1] - 6.0 / 15.0).abs() < 1e-12);
    }
}
