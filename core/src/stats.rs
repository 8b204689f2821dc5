//! Summary statistics with one definition each, used by every report.
//!
//! - **Quantile** `q` of n values: sort them and interpolate linearly between
//!   the order statistics around position (n - 1) q (0-based; Hyndman and
//!   Fan's type 7, numpy's and R's default). So p50 of an even count is the
//!   mean of the two middle values, and p99 of 100 values lies between the
//!   two largest.
//! - **SD**: the sample standard deviation (divisor n - 1).
//! - **95 % CI** of a mean: mean +- t(0.975, n - 1) SD / sqrt(n), Student's t
//!   from `statrs`.
//! - **Welch's t-test** of two means with unequal variances, the
//!   Welch-Satterthwaite degrees of freedom and a two-sided p-value.

use serde::{Deserialize, Serialize};
use statrs::distribution::{ContinuousCDF, StudentsT};

/// The `q` quantile (type 7, see the module docs); 0 for no values.
pub fn quantile(values: &[f64], q: f64) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    let mut s = values.to_vec();
    s.sort_by(f64::total_cmp);
    let pos = q.clamp(0.0, 1.0) * (s.len() - 1) as f64;
    let (lo, frac) = (pos.floor() as usize, pos - pos.floor());
    if lo + 1 < s.len() {
        s[lo] + frac * (s[lo + 1] - s[lo])
    } else {
        s[lo]
    }
}

pub fn mean(values: &[f64]) -> f64 {
    if values.is_empty() {
        return 0.0;
    }
    values.iter().sum::<f64>() / values.len() as f64
}

/// Sample standard deviation; 0 for fewer than two values.
pub fn sd(values: &[f64]) -> f64 {
    let n = values.len();
    if n < 2 {
        return 0.0;
    }
    let m = mean(values);
    (values.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / (n - 1) as f64).sqrt()
}

/// Mean, SD and the 95 % confidence interval of the mean.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub n: usize,
    pub mean: f64,
    pub sd: f64,
    pub ci95: [f64; 2],
}

pub fn summary(values: &[f64]) -> Summary {
    let (n, m, s) = (values.len(), mean(values), sd(values));
    let half = if n >= 2 {
        let t = StudentsT::new(0.0, 1.0, (n - 1) as f64).expect("n - 1 >= 1 degrees of freedom");
        t.inverse_cdf(0.975) * s / (n as f64).sqrt()
    } else {
        0.0
    };
    Summary {
        n,
        mean: m,
        sd: s,
        ci95: [m - half, m + half],
    }
}

/// Welch's two-sample t-test.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TTest {
    pub t: f64,
    pub df: f64,
    /// Two-sided; 1 when the test is undefined (fewer than two values on a
    /// side, or no variance on either).
    pub p: f64,
}

pub fn welch(a: &[f64], b: &[f64]) -> TTest {
    let undefined = TTest {
        t: 0.0,
        df: 0.0,
        p: 1.0,
    };
    if a.len() < 2 || b.len() < 2 {
        return undefined;
    }
    let (na, nb) = (a.len() as f64, b.len() as f64);
    let (va, vb) = (sd(a).powi(2) / na, sd(b).powi(2) / nb);
    let se2 = va + vb;
    let diff = mean(a) - mean(b);
    if se2 <= 0.0 {
        // Both constant: equal means are no evidence, different ones are certain.
        return if diff == 0.0 {
            undefined
        } else {
            TTest {
                t: diff.signum() * f64::INFINITY,
                df: na + nb - 2.0,
                p: 0.0,
            }
        };
    }
    let t = diff / se2.sqrt();
    let df = se2 * se2 / (va * va / (na - 1.0) + vb * vb / (nb - 1.0));
    let dist = StudentsT::new(0.0, 1.0, df).expect("positive degrees of freedom");
    TTest {
        t,
        df,
        p: (2.0 * (1.0 - dist.cdf(t.abs()))).clamp(0.0, 1.0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_interpolate_between_order_statistics() {
        let v: Vec<f64> = (1..=100).map(f64::from).collect();
        assert_eq!(quantile(&v, 0.5), 50.5);
        assert!((quantile(&v, 0.99) - 99.01).abs() < 1e-9);
        assert_eq!(quantile(&v, 0.0), 1.0);
        assert_eq!(quantile(&v, 1.0), 100.0);
        assert_eq!(quantile(&[3.0, 1.0, 2.0], 0.5), 2.0);
        assert_eq!(quantile(&[], 0.5), 0.0);
    }

    #[test]
    fn summary_matches_a_hand_computation() {
        // Mean 5, SD sqrt(32/7); t(0.975, 7) = 2.364624.
        let v = [2.0, 4.0, 4.0, 4.0, 5.0, 5.0, 7.0, 9.0];
        let s = summary(&v);
        assert_eq!(s.mean, 5.0);
        assert!((s.sd - (32.0f64 / 7.0).sqrt()).abs() < 1e-12);
        let half = 2.364624 * s.sd / 8f64.sqrt();
        assert!((s.ci95[1] - 5.0 - half).abs() < 1e-5, "{:?}", s.ci95);
    }

    #[test]
    fn welch_matches_a_known_case() {
        // scipy.stats.ttest_ind(a, b, equal_var=False) gives
        // t = -2.455356, df = 24.98853, p = 0.021378.
        let a = [
            27.5, 21.0, 19.0, 23.6, 17.0, 17.9, 16.9, 20.1, 21.9, 22.6, 23.1, 19.6, 19.0, 21.7, 21.4,
        ];
        let b = [
            27.1, 22.0, 20.8, 23.4, 23.4, 23.5, 25.8, 22.0, 24.8, 20.2, 21.9, 22.1, 22.9, 20.5, 24.4,
        ];
        let r = welch(&a, &b);
        assert!((r.t + 2.455356).abs() < 1e-5, "{r:?}");
        assert!((r.df - 24.98853).abs() < 1e-4, "{r:?}");
        assert!((r.p - 0.021378).abs() < 1e-5, "{r:?}");
        assert_eq!(welch(&[1.0], &[2.0, 3.0]).p, 1.0);
        assert_eq!(welch(&[1.0, 1.0], &[1.0, 1.0]).p, 1.0);
        assert_eq!(welch(&[1.0, 1.0], &[2.0, 2.0]).p, 0.0);
    }
}
