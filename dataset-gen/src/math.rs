//! Small geometry helpers shared by the simulator, labels and renderer.

use std::f64::consts::{PI, TAU};

/// Wraps an angle [rad] into [-pi, pi).
pub fn wrap_pi(a: f64) -> f64 {
    let w = (a + PI).rem_euclid(TAU) - PI;
    if w >= PI {
        w - TAU
    } else {
        w
    }
}

/// Wraps an angle [deg] into [-180, 180).
pub fn wrap_deg(a: f64) -> f64 {
    let w = (a + 180.0).rem_euclid(360.0) - 180.0;
    if w >= 180.0 {
        w - 360.0
    } else {
        w
    }
}

/// Time to collision [s] at a bumper gap `gap` [m] closing at `closing`
/// [m/s]; None when it does not close.
pub fn ttc(gap: f64, closing: f64) -> Option<f64> {
    (closing > 0.0).then(|| gap.max(0.0) / closing)
}

/// Rounds to `1e-4`, the precision of every float written to a dataset.
pub fn round4(v: f64) -> f64 {
    (v * 1e4).round() / 1e4
}

/// The four corners of an oriented box centred at `(cx, cy)` with length `l`
/// along heading `psi` [rad] and width `w` across it, counter-clockwise.
pub fn box_corners(cx: f64, cy: f64, psi: f64, l: f64, w: f64) -> [(f64, f64); 4] {
    let (c, s) = (psi.cos(), psi.sin());
    let (hl, hw) = (0.5 * l, 0.5 * w);
    [(hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw)].map(|(a, b)| (cx + a * c - b * s, cy + a * s + b * c))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wraps() {
        assert_eq!(wrap_deg(180.0), -180.0);
        assert_eq!(wrap_deg(-180.0), -180.0);
        assert!((wrap_deg(350.0) + 10.0).abs() < 1e-12);
        assert!((wrap_deg(-190.0) - 170.0).abs() < 1e-12);
        assert!((wrap_pi(3.0 * PI) + PI).abs() < 1e-12);
        assert!((wrap_pi(0.5) - 0.5).abs() < 1e-15);
    }
}
