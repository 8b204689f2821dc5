//! Maneuver logit adjustment (Menon et al. 2021, "Long-tail learning via
//! logit adjustment"): the maneuver token is decoded as
//!
//!   argmax_m  logit_m - tau ln pi_m
//!
//! with pi the maneuvers' share of what the model was trained on (each
//! epoch's records, repeat factors included) and tau the strength. A
//! model trained by cross-entropy learns p(m | x) under that prior, whose
//! argmax favours the frequent maneuvers (`follow` is 58 % of quick's
//! training records, `brake` 10 %, `change_right` 2 %); subtracting tau ln pi
//! with tau = 1 turns it into the decision that maximises the mean of the
//! per-maneuver accuracies (the macro accuracy `sft-lora eval` reports)
//! for a calibrated model. The bias is computed by `sft-lora train` and
//! saved in the model's `control.json` (`maneuver_bias`), so every
//! consumer (evaluation, the engine, the agent) decodes the same way; a
//! spec without it decodes the plain argmax.

use std::collections::BTreeMap;

use bevpilot_core::config::FieldError;
use dataset_gen::sim::expert::Maneuver;
use serde::{Deserialize, Serialize};

/// The additive bias on each maneuver token's logit at decode time.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ManeuverBias {
    pub keep_lane: f64,
    pub follow: f64,
    pub change_left: f64,
    pub change_right: f64,
    pub brake: f64,
}

impl ManeuverBias {
    /// The bias of `m`.
    pub fn get(&self, m: Maneuver) -> f64 {
        match m {
            Maneuver::KeepLane => self.keep_lane,
            Maneuver::Follow => self.follow,
            Maneuver::ChangeLeft => self.change_left,
            Maneuver::ChangeRight => self.change_right,
            Maneuver::Brake => self.brake,
        }
    }

    fn set(&mut self, m: Maneuver, v: f64) {
        match m {
            Maneuver::KeepLane => self.keep_lane = v,
            Maneuver::Follow => self.follow = v,
            Maneuver::ChangeLeft => self.change_left = v,
            Maneuver::ChangeRight => self.change_right = v,
            Maneuver::Brake => self.brake = v,
        }
    }

    /// -tau ln pi_m for the maneuvers' counts `counts` (any scale), shifted
    /// so that the most frequent maneuver's bias is 0 (a shift common to
    /// every maneuver changes no decision). A maneuver never trained on
    /// gets the rarest trained one's bias. None when tau is 0 or nothing
    /// was counted: the plain argmax.
    pub fn logit_adjustment(counts: &BTreeMap<Maneuver, f64>, tau: f64) -> Option<Self> {
        let total: f64 = counts.values().sum();
        if tau == 0.0 || total <= 0.0 {
            return None;
        }
        let log_share = |m: Maneuver| counts.get(&m).filter(|&&c| c > 0.0).map(|c| (c / total).ln());
        let rarest = Maneuver::ALL.iter().filter_map(|&m| log_share(m)).fold(0.0, f64::min);
        let most = Maneuver::ALL
            .iter()
            .filter_map(|&m| log_share(m))
            .fold(f64::NEG_INFINITY, f64::max);
        let mut bias = Self::default();
        for m in Maneuver::ALL {
            bias.set(m, -tau * (log_share(m).unwrap_or(rarest) - most));
        }
        Some(bias)
    }

    /// Every bias finite.
    pub fn check(&self) -> std::result::Result<(), FieldError> {
        for m in Maneuver::ALL {
            if !self.get(m).is_finite() {
                let name = serde_json::to_value(m).expect("maneuvers serialize");
                return Err(FieldError::new(
                    format!("maneuver_bias.{}", name.as_str().unwrap_or("?")),
                    format!("must be a finite number, got {}", self.get(m)),
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_adjustment_is_minus_tau_log_share_relative_to_the_most_frequent() {
        let counts = BTreeMap::from([
            (Maneuver::Follow, 60.0),
            (Maneuver::KeepLane, 30.0),
            (Maneuver::Brake, 6.0),
            (Maneuver::ChangeLeft, 3.0),
            (Maneuver::ChangeRight, 1.0),
        ]);
        let b = ManeuverBias::logit_adjustment(&counts, 1.0).unwrap();
        assert_eq!(b.follow, 0.0);
        assert!((b.keep_lane - 2f64.ln()).abs() < 1e-12);
        assert!((b.brake - 10f64.ln()).abs() < 1e-12);
        assert!((b.change_right - 60f64.ln()).abs() < 1e-12);
        let half = ManeuverBias::logit_adjustment(&counts, 0.5).unwrap();
        assert!((half.brake - 0.5 * b.brake).abs() < 1e-12);
        assert_eq!(ManeuverBias::logit_adjustment(&counts, 0.0), None);
        assert_eq!(ManeuverBias::logit_adjustment(&BTreeMap::new(), 1.0), None);
    }

    #[test]
    fn a_maneuver_never_trained_on_gets_the_rarest_bias() {
        let counts = BTreeMap::from([(Maneuver::Follow, 90.0), (Maneuver::KeepLane, 10.0)]);
        let b = ManeuverBias::logit_adjustment(&counts, 1.0).unwrap();
        assert_eq!(b.brake, b.keep_lane);
        assert!(b.check().is_ok());
        let bad = ManeuverBias { brake: f64::NAN, ..b };
        assert!(bad.check().unwrap_err().to_string().contains("maneuver_bias.brake"));
    }
}
