//! Control tokens (study section 3.3). The answer to a scene is
//!
//!   <|spd_BBB|><|m_MANEUVER|><|str_BBB|> reason text<|end|>
//!
//! The speed comes first, as in the study's P = {v_control, theta_control,
//! reason}: the expert's `brake` maneuver is a function of its speed command
//! (deceleration over `BRAKE_DECEL`), so the speed token is read from the
//! scene alone and the maneuver after it. With the maneuver first, a rare
//! `brake` that lost the arg-max to `follow` left the speed token to be
//! drawn from following states, where hard braking never occurs: the agent
//! held its speed behind a slower lead. The steering comes after the
//! maneuver it carries out.
//!
//! The speed token is the target speed **relative to holding the current
//! acceleration**, dv = v_target - (v + a tau) [m/s], with `a` the ego's
//! acceleration as the prompt prints it (0.1 m/s^2) and tau the speed
//! controller's time constant (it applies (v_target - v) / tau): the bin on 0
//! carries the present acceleration on, the smooth default that copying the
//! previous action gives, and the model learns the corrections. The steering
//! token is the normalised front-wheel angle **relative to a reference that
//! follows the road and centres a lane**: the angle whose yaw rate is
//! kappa v + k_psi (psi_des - psi), atan((kappa + k_psi (psi_des - psi) / v)
//! L) / delta_max (the lane's curvature kappa, the heading psi relative to
//! the road and the speed v as the prompt prints them, wheelbase L, a yaw
//! damper of gain k_psi, and psi_des the heading that closes the offset to
//! the centre of the ego's lane, or, with
//! `SteerFeedforward::towards_maneuver_lane`, of the next lane over for
//! `change_left` / `change_right`, the maneuver token being read before the
//! steering). The bin on 0 keeps the lane (or changes to the maneuver's) as
//! the expert's steering law does, and the model learns the rest (a
//! residual on a feed-forward, as residual policy learning does). With
//! k_psi = 0 the reference is the curvature alone. Each
//! is one of an odd number of bins over a symmetric range, so one bin is
//! centred exactly on 0, and decodes to its centre:
//! - steering: bins over the 1st-99th percentile range of the training
//!   data's steering residual (as OpenVLA does; at least
//!   `MIN_STEER_RANGE`), over all decisions or per maneuver (`SteerFit`),
//!   mu-law companded so they are finest around 0 (`STEER_MU`; per
//!   maneuver, more where the range is wide, so that the bin on 0 is at
//!   most `MAX_STEER_STEP_AT_ZERO` wide);
//! - speed change: mu-law companded bins over the whole braking range, fine
//!   near 0 (smooth acceleration, low jerk) and still able to brake fully.
//!
//! The spec (bins, ranges, scale) is computed by `sft-lora data`, saved as
//! `control.json` beside the records and copied into every model directory;
//! every consumer reads it from there. The reason is the English sentence of
//! the expert's reason code.

use std::path::Path;

use bevpilot_core::config::{FieldError, Validate};
use dataset_gen::schema::{EgoState, RoadInfo};
use dataset_gen::sim::expert::{ExpertControl, Maneuver, Reason};
use serde::{Deserialize, Serialize};

use crate::adjust::ManeuverBias;
use crate::error::{Error, Result};
use crate::prompt::InputMode;

pub const END: &str = "<|end|>";
/// Where each control token stands in an answer (its token index); the
/// reason's tokens follow the three.
pub const SPEED_AT: usize = 0;
pub const MANEUVER_AT: usize = 1;
pub const STEER_AT: usize = 2;
/// How many control tokens open an answer.
pub const CONTROL_TOKENS: usize = 3;
/// The spec's file in a data or model directory.
pub const CONTROL: &str = "control.json";

/// One control's bins: `bins` (odd) over [-range, range]. `mu` 0 spaces them
/// evenly; mu > 0 spaces them evenly in y = sign(x) ln(1 + mu |x| / range) /
/// ln(1 + mu) (mu-law), fine near 0 and coarse at the ends.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Axis {
    pub bins: usize,
    pub range: f64,
    pub mu: f64,
}

impl Axis {
    /// Companded position of `x` in [-1, 1].
    fn compress(&self, x: f64) -> f64 {
        let u = (x / self.range).clamp(-1.0, 1.0);
        if self.mu == 0.0 {
            u
        } else {
            u.signum() * (self.mu * u.abs()).ln_1p() / self.mu.ln_1p()
        }
    }

    fn expand(&self, y: f64) -> f64 {
        let u = if self.mu == 0.0 {
            y
        } else {
            y.signum() * (y.abs() * self.mu.ln_1p()).exp_m1() / self.mu
        };
        u * self.range
    }

    /// The bin of `x` (values beyond the range go to the end bins).
    pub fn bin(&self, x: f64) -> usize {
        let step = 2.0 / (self.bins - 1) as f64;
        (((self.compress(x) + 1.0) / step).round().max(0.0) as usize).min(self.bins - 1)
    }

    /// The centre of bin `b`.
    pub fn value(&self, b: usize) -> f64 {
        let step = 2.0 / (self.bins - 1) as f64;
        self.expand(-1.0 + b as f64 * step)
    }

    /// A discretised Gaussian over the bins around `x`, `sigma` bins wide
    /// in the companded coordinate the bins are even in, cut at 3 sigma and
    /// normalised: (bin, probability) pairs. The soft target of an ordered
    /// bin token (HL-Gauss, Imani & White 2018; Farebrother et al. 2024):
    /// a neighbouring bin is nearly right, so the loss rewards mass moved
    /// towards the value, which a one-hot target over fine bins does not.
    pub fn soft_bins(&self, x: f64, sigma: f64) -> Vec<(usize, f32)> {
        let step = 2.0 / (self.bins - 1) as f64;
        let c = ((self.compress(x) + 1.0) / step).clamp(0.0, (self.bins - 1) as f64);
        let lo = (c - 3.0 * sigma).floor().max(0.0) as usize;
        let hi = ((c + 3.0 * sigma).ceil() as usize).min(self.bins - 1);
        let w: Vec<(usize, f64)> = (lo..=hi)
            .map(|b| (b, (-0.5 * ((b as f64 - c) / sigma).powi(2)).exp()))
            .collect();
        let total: f64 = w.iter().map(|&(_, q)| q).sum();
        w.into_iter().map(|(b, q)| (b, (q / total) as f32)).collect()
    }

    /// The width of the bin centred on 0.
    pub fn step_at_zero(&self) -> f64 {
        self.value(self.bins / 2 + 1) - self.value(self.bins / 2)
    }

    /// The least mu (bisected) that makes the bin on 0 of a companded axis
    /// of `bins` over +-`range` at most `step` wide: that width,
    /// range ((1 + mu)^(2 / (bins - 1)) - 1) / mu, falls as mu grows.
    fn mu_for_step(bins: usize, range: f64, step: f64) -> f64 {
        let width = |mu: f64| Axis { bins, range, mu }.step_at_zero();
        let (mut lo, mut hi) = (0.0, 1e6);
        if width(lo) <= step {
            return 0.0;
        }
        for _ in 0..200 {
            let mid = 0.5 * (lo + hi);
            if width(mid) <= step {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        hi
    }

    fn check(&self) -> std::result::Result<(), FieldError> {
        if self.bins < 3 || self.bins.is_multiple_of(2) || self.bins > 999 {
            return Err(FieldError::new(
                "bins",
                format!("must be odd, in 3..=999 (one bin centred on 0), got {}", self.bins),
            ));
        }
        if !(self.range > 0.0 && self.range.is_finite()) {
            return Err(FieldError::new(
                "range",
                format!("must be positive, got {}", self.range),
            ));
        }
        if !(self.mu >= 0.0 && self.mu.is_finite()) {
            return Err(FieldError::new("mu", format!("must be 0 or positive, got {}", self.mu)));
        }
        Ok(())
    }
}

/// The answer's control tokens: speed change and steering.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlSpec {
    /// dv = v_target - (v + a `hold_accel_s`) [m/s].
    pub speed: Axis,
    /// How long the reference holds the ego's acceleration [s]: the speed
    /// controller's tau; 0 makes the reference the current speed (files
    /// written before it existed).
    #[serde(default)]
    pub hold_accel_s: f64,
    /// Wheelbase [m] and largest front-wheel angle [rad] of the steering's
    /// feed-forward; None: the steering token is the angle itself (files
    /// written before it existed).
    #[serde(default)]
    pub steer_feedforward: Option<SteerFeedforward>,
    /// Normalised steering (1 = the largest front-wheel angle, to the left).
    pub steer: Axis,
    /// The prompt the answers were learned from (`sft-lora data --input`):
    /// every consumer writes its scenes this way (`bev` for files written
    /// before it existed).
    #[serde(default)]
    pub input: InputMode,
    /// The maneuver tokens' logit adjustment (`adjust`): written by
    /// `sft-lora train` into the model's spec; None (the records' spec,
    /// files written before it existed): the plain argmax.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub maneuver_bias: Option<ManeuverBias>,
}

/// The car the steering feed-forward is computed for, its yaw damper and
/// its lane centring.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SteerFeedforward {
    pub wheelbase_m: f64,
    pub max_steer_rad: f64,
    /// Gain k_psi [1/s] of the yaw rate k_psi (psi_des - psi) the reference
    /// adds to the curvature's; 0 (files written before it existed): none.
    #[serde(default)]
    pub heading_gain_per_s: f64,
    /// Lane centring: the reference's heading psi_des = asin(r / v) asks for
    /// the lateral rate r = -k_d offset towards the centre of the ego's lane,
    /// capped at `lateral_rate_max_mps` and psi_des at `max_rel_heading_rad`,
    /// so the bin on 0 keeps the lane and the token carries only a move
    /// across it; 0 (files written before it existed): psi_des = 0.
    #[serde(default)]
    pub offset_gain_per_s: f64,
    #[serde(default)]
    pub lateral_rate_max_mps: f64,
    #[serde(default)]
    pub max_rel_heading_rad: f64,
    /// The lane the centring aims at: false (files written before it
    /// existed), the ego's own; true, the lane the answer's maneuver moves to
    /// (one to the left for `change_left`, to the right for `change_right`,
    /// where the road has one), so the bin on 0 carries a lane change out the
    /// way the expert steers one and the token carries only corrections.
    /// Written only when true, so specs made before it existed read back
    /// the same.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub towards_maneuver_lane: bool,
}

impl SteerFeedforward {
    /// The heading relative to the road [rad] that closes a lateral error
    /// `d_err` [m] (target less position) at speed `v` [m/s].
    fn centring_heading(&self, d_err: f64, v: f64) -> f64 {
        dataset_gen::sim::expert::closing_heading(
            d_err,
            v,
            self.offset_gain_per_s,
            self.lateral_rate_max_mps,
            self.max_rel_heading_rad,
        )
    }
}

/// Bins of each control.
pub const BINS: usize = 127;
/// The fitted steering axis spans the residuals from this quantile's
/// complement to this quantile.
pub const STEER_FIT_QUANTILE: f64 = 0.99;

/// Which residuals span the fitted steering axis (`sft-lora data
/// --steer-fit`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SteerFit {
    /// All decisions' at once. Lane keeping is most of them, so with the
    /// own-lane reference the range clips the largest lane-change
    /// residuals (22 % of the quick data's `change_left` labels).
    #[default]
    Pooled,
    /// Each maneuver's: the maneuver that spreads widest sets the range
    /// (lane changes, with the own-lane reference; 0.6 % clipped on quick),
    /// and the companding grows so the bin on 0 stays as fine. One SFT seed
    /// on quick drove worse with it (deploy's README), so it is not the
    /// default.
    PerManeuver,
}

/// The least companding of the fitted steering axis: bins 2.5 times finer
/// than even spacing around 0 and 2 times coarser at the ends.
pub const STEER_MU: f64 = 4.0;
/// The widest the fitted steering axis's bin on 0 may be (normalised wheel
/// angle; 0.00024 rad, a lateral acceleration of 0.077 m/s^2 at 30 m/s for
/// the ego car): the fit compands more where its range is wide.
pub const MAX_STEER_STEP_AT_ZERO: f64 = 0.0004;
/// The narrowest fitted steering range (normalised wheel angle, 0.012 rad):
/// where the reference carries lane changes out, the expert's residuals are
/// little more than the prompt's rounding, and the token keeps room to
/// correct with.
pub const MIN_STEER_RANGE: f64 = 0.02;
/// The speed axis covers the ego's whole braking range [m/s]: 9 m/s^2 for tau = 1 s.
pub const SPEED_RANGE_MPS: f64 = 9.0;
const SPEED_MU: f64 = 50.0;
/// The ego's speed time constant [s] (dataset-gen's `EgoConfig::speed_tau_s`).
pub const HOLD_ACCEL_S: f64 = 1.0;

impl Default for ControlSpec {
    /// The spec for a steering range of 0.02 (about the training data's).
    fn default() -> Self {
        Self::with_steer_range(0.02)
    }
}

impl Validate for ControlSpec {
    fn validate(&self) -> std::result::Result<(), FieldError> {
        self.speed.check().map_err(|e| e.within("speed"))?;
        if !(0.0..=10.0).contains(&self.hold_accel_s) {
            return Err(FieldError::new(
                "hold_accel_s",
                format!("must be in [0, 10] s, got {}", self.hold_accel_s),
            ));
        }
        if let Some(f) = self.steer_feedforward {
            if !(f.wheelbase_m > 0.0
                && f.max_steer_rad > 0.0
                && f.wheelbase_m.is_finite()
                && f.max_steer_rad.is_finite())
            {
                return Err(FieldError::new(
                    "steer_feedforward",
                    format!("wheelbase_m and max_steer_rad must be positive, got {f:?}"),
                ));
            }
        }
        if let Some(b) = &self.maneuver_bias {
            b.check()?;
        }
        self.steer.check().map_err(|e| e.within("steer"))
    }
}

impl ControlSpec {
    pub fn with_steer_range(range: f64) -> Self {
        Self {
            speed: Axis {
                bins: BINS,
                range: SPEED_RANGE_MPS,
                mu: SPEED_MU,
            },
            hold_accel_s: HOLD_ACCEL_S,
            steer_feedforward: None,
            steer: Axis {
                bins: BINS,
                range,
                mu: 0.0,
            },
            input: InputMode::Bev,
            maneuver_bias: None,
        }
    }

    /// The spec for training decisions' steering residuals, each with the
    /// maneuver of its answer, spanned as `how` says: bins over
    /// +-max(|p1|, |p99|) of all residuals (`Pooled`, mu-law companded with
    /// `STEER_MU`) or of the maneuver whose residuals spread widest
    /// (`PerManeuver`, companded with `STEER_MU` or the least mu that makes
    /// the bin on 0 at most `MAX_STEER_STEP_AT_ZERO` wide); at least
    /// `MIN_STEER_RANGE`.
    pub fn fit(steers: &[(Maneuver, f64)], how: SteerFit) -> Self {
        let p = |v: &[f64], q| bevpilot_core::stats::quantile(v, q);
        let spread = |v: &[f64]| p(v, 1.0 - STEER_FIT_QUANTILE).abs().max(p(v, STEER_FIT_QUANTILE).abs());
        // One group of all residuals, or one per maneuver.
        let mut groups: Vec<(Option<Maneuver>, Vec<f64>)> = Vec::new();
        for &(m, r) in steers {
            let key = (how == SteerFit::PerManeuver).then_some(m);
            match groups.iter_mut().find(|(k, _)| *k == key) {
                Some((_, v)) => v.push(r),
                None => groups.push((key, vec![r])),
            }
        }
        let range = groups.iter().map(|(_, v)| spread(v)).fold(MIN_STEER_RANGE, f64::max);
        let mut spec = Self::with_steer_range(range);
        spec.steer.mu = match how {
            SteerFit::Pooled => STEER_MU,
            SteerFit::PerManeuver => Axis::mu_for_step(spec.steer.bins, range, MAX_STEER_STEP_AT_ZERO).max(STEER_MU),
        };
        spec
    }

    /// Reads `dir/control.json`, naming the file and the field on errors.
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join(CONTROL);
        if !path.exists() {
            return Err(Error::Invalid(format!(
                "{}: missing (the control-token spec `bevpilot sft-lora data` writes, copied into every model directory)",
                path.display()
            )));
        }
        let spec: Self = bevpilot_core::config::load(&path)?;
        spec.validate().map_err(|e| e.at(&path.display().to_string()))?;
        Ok(spec)
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        Ok(bevpilot_core::io::write_json(&dir.join(CONTROL), self)?)
    }

    /// Copies `from/control.json` to `to`.
    pub fn copy(from: &Path, to: &Path) -> Result<()> {
        Self::load(from)?.save(to)
    }

    /// Lateral acceleration [m/s^2] one steering bin near 0 stands for at
    /// speed `v` [m/s] for a car of `wheelbase` [m] steering `max_steer` [rad]
    /// at full lock: v^2 tan(delta) / L.
    pub fn steer_lat_accel_step(&self, v: f64, wheelbase: f64, max_steer: f64) -> f64 {
        v * v * (self.steer.step_at_zero() * max_steer).tan() / wheelbase
    }

    /// The speed bin of a target speed at current speed `v`.
    /// The speed the bin on 0 stands for: v + a hold_accel_s, with `a` as
    /// the prompt prints it.
    pub fn speed_reference(&self, ego: &EgoState) -> f64 {
        ego.speed + (10.0 * ego.accel).round() / 10.0 * self.hold_accel_s
    }

    pub fn speed_bin(&self, target: f64, ego: &EgoState) -> usize {
        self.speed.bin(self.speed_residual(target, ego))
    }

    /// What the speed token carries: `target` less the reference.
    pub fn speed_residual(&self, target: f64, ego: &EgoState) -> f64 {
        target - self.speed_reference(ego)
    }

    /// What the steering token carries: `s` less the reference under `m`.
    fn steer_residual(&self, s: f64, m: Maneuver, road: &RoadInfo, ego: &EgoState) -> f64 {
        s - self.steer_reference(m, road, ego)
    }

    pub fn target_speed(&self, b: usize, ego: &EgoState) -> f64 {
        (self.speed_reference(ego) + self.speed.value(b)).max(0.0)
    }

    /// The steering the bin on 0 stands for under maneuver `m`: the road's
    /// curvature followed and the heading brought to the one that centres
    /// the lane aimed at (`SteerFeedforward::towards_maneuver_lane`),
    /// atan((kappa + k_psi (psi_des - psi) / v) L) / delta_max, with kappa
    /// (0.01 per km), psi (0.1 deg), the offset (0.01 m), the lane width
    /// (0.1 m) and v (0.1 m/s) as the prompt prints them.
    pub fn steer_reference(&self, m: Maneuver, road: &RoadInfo, ego: &EgoState) -> f64 {
        let towards = self.steer_feedforward.is_some_and(|f| f.towards_maneuver_lane);
        self.feedforward(m, road, ego, towards)
    }

    /// The reference of [`Self::steer_reference`] aimed at the maneuver's
    /// lane whatever the spec's own aim: the expert's lateral law, the
    /// steering of a lane change carried out as the expert does (0 without
    /// a feed-forward).
    pub fn steer_towards_maneuver_lane(&self, m: Maneuver, road: &RoadInfo, ego: &EgoState) -> f64 {
        self.feedforward(m, road, ego, true)
    }

    fn feedforward(&self, m: Maneuver, road: &RoadInfo, ego: &EgoState, towards: bool) -> f64 {
        match self.steer_feedforward {
            Some(f) => {
                let kappa = (1e5 * road.curvature).round() / 1e5;
                let psi = ((10.0 * ego.heading).round() / 10.0).to_radians();
                let v = ((10.0 * ego.speed).round() / 10.0).max(1.0);
                let offset = (100.0 * ego.lateral_offset).round() / 100.0;
                let lanes_over = match m {
                    _ if !towards => 0.0,
                    Maneuver::ChangeLeft if ego.lane + 1 < road.lanes => 1.0,
                    Maneuver::ChangeRight if ego.lane > 0 => -1.0,
                    _ => 0.0,
                };
                let width = (10.0 * road.lane_width).round() / 10.0;
                let psi_des = f.centring_heading(lanes_over * width - offset, v);
                ((kappa + f.heading_gain_per_s * (psi_des - psi) / v) * f.wheelbase_m).atan() / f.max_steer_rad
            }
            None => 0.0,
        }
    }

    /// Soft targets (`Axis::soft_bins`) of a decision's speed and steering
    /// tokens, `sigma` bins wide.
    pub fn soft_targets(
        &self,
        c: &ExpertControl,
        ego: &EgoState,
        road: &RoadInfo,
        sigma: f64,
    ) -> [Vec<(usize, f32)>; 2] {
        [
            self.speed.soft_bins(self.speed_residual(c.target_speed, ego), sigma),
            self.steer
                .soft_bins(self.steer_residual(c.steer, c.maneuver, road, ego), sigma),
        ]
    }

    /// The steering bin of `s` in an answer whose maneuver is `m`.
    pub fn steer_bin(&self, s: f64, m: Maneuver, road: &RoadInfo, ego: &EgoState) -> usize {
        self.steer.bin(self.steer_residual(s, m, road, ego))
    }

    /// Whether the steering `s` under maneuver `m` lies beyond the axis,
    /// so its bin (an end) stands for less than it.
    pub fn steer_clipped(&self, s: f64, m: Maneuver, road: &RoadInfo, ego: &EgoState) -> bool {
        self.steer_residual(s, m, road, ego).abs() > self.steer.range
    }

    /// The steering bin `b` stands for in an answer whose maneuver is `m`.
    pub fn steer_value(&self, b: usize, m: Maneuver, road: &RoadInfo, ego: &EgoState) -> f64 {
        (self.steer_reference(m, road, ego) + self.steer.value(b)).clamp(-1.0, 1.0)
    }

    /// Every special token the answers use, in a fixed order.
    pub fn special_tokens(&self) -> Vec<String> {
        let mut v: Vec<String> = Maneuver::ALL.iter().map(|&m| maneuver_token(m)).collect();
        v.extend((0..self.speed.bins).map(speed_token));
        v.extend((0..self.steer.bins).map(steer_token));
        v.push(END.into());
        v
    }

    /// The answer text of an expert decision made at speed `v`.
    pub fn encode(&self, c: &ExpertControl, ego: &EgoState, road: &RoadInfo) -> String {
        format!(
            "{}{}{} {}{END}",
            speed_token(self.speed_bin(c.target_speed, ego)),
            maneuver_token(c.maneuver),
            steer_token(self.steer_bin(c.steer, c.maneuver, road, ego)),
            c.reason.text()
        )
    }

    /// Parses an answer text; the error says which part does not fit.
    pub fn parse(&self, text: &str) -> Result<Answer> {
        let bad = |what: &str| Error::Invalid(format!("answer `{text}`: {what}"));
        let number = |rest: &str, prefix: &str, bins: usize| -> Option<usize> {
            let body = rest.strip_prefix(prefix)?;
            let n: usize = body.get(..3)?.parse().ok()?;
            body[3..].starts_with("|>").then_some(n).filter(|&n| n < bins)
        };
        let rest = text.trim_start();
        let speed_bin = number(rest, "<|spd_", self.speed.bins).ok_or_else(|| bad("expected a speed token first"))?;
        let rest = &rest[speed_token(speed_bin).len()..];
        let maneuver = Maneuver::ALL
            .iter()
            .copied()
            .find(|&m| rest.starts_with(&maneuver_token(m)))
            .ok_or_else(|| bad("expected a maneuver token second"))?;
        let rest = &rest[maneuver_token(maneuver).len()..];
        let steer_bin =
            number(rest, "<|str_", self.steer.bins).ok_or_else(|| bad("expected a steering token third"))?;
        let rest = &rest[steer_token(steer_bin).len()..];
        let reason_text = rest
            .strip_suffix(END)
            .ok_or_else(|| bad("expected the end token last"))?
            .trim();
        let reason = Reason::ALL
            .iter()
            .copied()
            .find(|r| r.text() == reason_text)
            .ok_or_else(|| bad("unknown reason text"))?;
        Ok(Answer {
            maneuver,
            speed_bin,
            steer_bin,
            reason,
        })
    }
}

use bevpilot_core::config::variant_name as name;

pub fn maneuver_token(m: Maneuver) -> String {
    format!("<|m_{}|>", name(&m))
}

pub fn speed_token(bin: usize) -> String {
    format!("<|spd_{bin:03}|>")
}

pub fn steer_token(bin: usize) -> String {
    format!("<|str_{bin:03}|>")
}

/// A decoded answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Answer {
    pub maneuver: Maneuver,
    pub speed_bin: usize,
    pub steer_bin: usize,
    pub reason: Reason,
}

#[cfg(test)]
mod tests {
    use super::*;

    const STRAIGHT: RoadInfo = RoadInfo {
        lanes: 3,
        lane_width: 3.5,
        curvature: 0.0,
    };

    fn ego(speed: f64, accel: f64) -> EgoState {
        EgoState {
            speed,
            set_speed: 25.0,
            accel,
            lateral_offset: 0.0,
            lane: 1,
            heading: 0.0,
            x: 0.0,
            y: 0.0,
            psi: 0.0,
            s: 0.0,
            d: 0.0,
        }
    }

    #[test]
    fn a_bin_is_centred_on_zero_and_round_trips_stay_within_half_a_bin() {
        let s = ControlSpec::default();
        for axis in [s.speed, s.steer] {
            assert_eq!(axis.value(axis.bins / 2), 0.0);
            assert_eq!(axis.bin(0.0), axis.bins / 2);
            assert!((axis.value(0) + axis.range).abs() < 1e-9 && (axis.value(axis.bins - 1) - axis.range).abs() < 1e-9);
            // The bin is the nearest in the companded scale (half a step at most).
            let half_step = 1.0 / (axis.bins - 1) as f64;
            for i in 0..=4000 {
                let x = axis.range * (-1.0 + 2.0 * i as f64 / 4000.0);
                let b = axis.bin(x);
                let err = (axis.compress(axis.value(b)) - axis.compress(x)).abs();
                assert!(err <= half_step + 1e-12, "{x} -> bin {b}");
            }
            // Out-of-range values clamp to the end bins.
            assert_eq!(axis.bin(-3.0 * axis.range), 0);
            assert_eq!(axis.bin(3.0 * axis.range), axis.bins - 1);
        }
        // The companded speed axis is fine near 0 and still reaches full braking.
        assert!(s.speed.step_at_zero() < 0.02, "{}", s.speed.step_at_zero());
        assert_eq!(s.target_speed(0, &ego(20.0, 0.0)), 20.0 - SPEED_RANGE_MPS);
        // The bin on 0 holds the acceleration as the prompt prints it.
        let braking = ego(20.0, -1.04);
        assert!((s.target_speed(s.speed.bins / 2, &braking) - 19.0).abs() < 1e-12);
        assert_eq!(s.speed_bin(19.0, &braking), s.speed.bins / 2);
        let old = ControlSpec { hold_accel_s: 0.0, ..s };
        assert_eq!(old.target_speed(old.speed.bins / 2, &braking), 20.0);
    }

    #[test]
    fn soft_targets_are_a_normalised_bump_on_the_value_s_bin() {
        let axis = ControlSpec::default().speed;
        for x in [-8.7, -1.3, -0.05, 0.0, 0.2, 2.5, 9.0, 20.0] {
            let soft = axis.soft_bins(x, 4.0);
            let total: f32 = soft.iter().map(|&(_, q)| q).sum();
            assert!((total - 1.0).abs() < 1e-5, "{x}: {total}");
            let peak = soft.iter().max_by(|a, b| a.1.total_cmp(&b.1)).unwrap().0;
            assert_eq!(peak, axis.bin(x), "{x}");
            assert!(
                soft.iter().all(|&(b, _)| b.abs_diff(axis.bin(x)) <= 13),
                "{x}: cut at 3 sigma"
            );
        }
        // On a bin centre the bump is symmetric; at the ends it is cut.
        let mid = axis.soft_bins(0.0, 2.0);
        let q = |b: usize| mid.iter().find(|&&(k, _)| k == b).unwrap().1;
        assert_eq!(q(axis.bins / 2 - 3), q(axis.bins / 2 + 3));
        assert!(q(axis.bins / 2) > q(axis.bins / 2 + 1) && q(axis.bins / 2 + 1) > q(axis.bins / 2 + 2));
        assert_eq!(axis.soft_bins(30.0, 2.0).last().unwrap().0, axis.bins - 1);
    }

    #[test]
    fn the_fitted_steering_bin_is_fine_enough_to_hold_a_lane() {
        // Lane keeping's residuals are rounding errors; 5 % of the decisions
        // change lanes, with residuals up to 0.135 at their 99th percentile
        // (the quick data's with the own-lane reference).
        let keep = (0..950).map(|i| (Maneuver::KeepLane, 0.001 * ((i as f64) / 475.0 - 1.0)));
        let change = (0..50).map(|i| (Maneuver::ChangeLeft, 0.136 * i as f64 / 49.0));
        let steers: Vec<(Maneuver, f64)> = keep.chain(change).collect();
        let s = ControlSpec::fit(&steers, SteerFit::PerManeuver);
        assert!((s.steer.range - 0.1346).abs() < 1e-4, "{:?}", s.steer);
        // Pooled, the 99th percentile falls inside the lane changes: their
        // top fifth clips.
        let pooled = ControlSpec::fit(&steers, SteerFit::Pooled);
        assert!(
            (pooled.steer.range - 0.136 * 39.01 / 49.0).abs() < 1e-4,
            "{:?}",
            pooled.steer
        );
        assert_eq!(pooled.steer.mu, STEER_MU);
        // A range that wide compands more to keep the bin on 0 fine.
        assert!(s.steer.mu > STEER_MU, "{:?}", s.steer);
        assert!(s.steer.step_at_zero() <= MAX_STEER_STEP_AT_ZERO);
        assert!(s.steer.step_at_zero() > 0.99 * MAX_STEER_STEP_AT_ZERO);
        // At 30 m/s, the ego car (wheelbase 2.8 m, 0.6 rad at full lock).
        let step = s.steer_lat_accel_step(30.0, 2.8, 0.6);
        assert!(step <= 0.1, "one bin is {step} m/s^2");
        // Residuals of a few rounding errors get the narrowest range, and
        // the least companding.
        let tiny: Vec<(Maneuver, f64)> = steers.iter().map(|&(m, x)| (m, x / 100.0)).collect();
        for how in [SteerFit::Pooled, SteerFit::PerManeuver] {
            let t = ControlSpec::fit(&tiny, how);
            assert_eq!((t.steer.range, t.steer.mu), (MIN_STEER_RANGE, STEER_MU));
        }
    }

    #[test]
    fn answers_encode_and_parse_back() {
        let s = ControlSpec::default();
        let c = ExpertControl {
            target_speed: 21.3,
            steer: -0.012,
            throttle: 0.0,
            brake: 0.0,
            maneuver: Maneuver::ChangeLeft,
            reason: Reason::LeftLaneFree,
        };
        let text = s.encode(&c, &ego(21.0, 0.0), &STRAIGHT);
        let a = s.parse(&text).unwrap();
        assert_eq!((a.maneuver, a.reason), (c.maneuver, c.reason));
        assert!((s.target_speed(a.speed_bin, &ego(21.0, 0.0)) - 21.3).abs() < 0.02);
        let e = ego(21.0, 0.0);
        assert!(
            (s.steer_value(a.steer_bin, a.maneuver, &STRAIGHT, &e) + 0.012).abs()
                <= 0.5 * 2.0 * s.steer.range / 126.0 + 1e-12
        );
        // With the feed-forward, the bin on 0 follows the road's curve.
        let ff = ControlSpec {
            steer_feedforward: Some(SteerFeedforward {
                wheelbase_m: 2.8,
                max_steer_rad: 0.6,
                heading_gain_per_s: 0.0,
                offset_gain_per_s: 0.0,
                lateral_rate_max_mps: 0.0,
                max_rel_heading_rad: 0.0,
                towards_maneuver_lane: false,
            }),
            ..s
        };
        let bend = RoadInfo {
            curvature: 0.002,
            ..STRAIGHT
        };
        let follow = (0.002f64 * 2.8).atan() / 0.6;
        assert!((ff.steer_value(ff.steer.bins / 2, Maneuver::Follow, &bend, &e) - follow).abs() < 1e-12);
        assert_eq!(ff.steer_bin(follow, Maneuver::Follow, &bend, &e), ff.steer.bins / 2);
        assert_eq!(ff.steer_value(ff.steer.bins / 2, Maneuver::Follow, &STRAIGHT, &e), 0.0);
        // Without a yaw damper the heading does not matter; with one, the bin
        // on 0 turns back towards the road's direction: yaw rate -k psi.
        let turned = EgoState { heading: 2.0, ..e };
        assert_eq!(
            ff.steer_reference(Maneuver::Follow, &bend, &turned),
            ff.steer_reference(Maneuver::Follow, &bend, &e)
        );
        let damped = ControlSpec {
            steer_feedforward: Some(SteerFeedforward {
                heading_gain_per_s: 2.0,
                ..ff.steer_feedforward.unwrap()
            }),
            ..ff
        };
        assert_eq!(
            damped.steer_reference(Maneuver::Follow, &bend, &e),
            ff.steer_reference(Maneuver::Follow, &bend, &e)
        );
        let want = ((0.002 - 2.0 * 2.0f64.to_radians() / 21.0) * 2.8).atan() / 0.6;
        assert!((damped.steer_reference(Maneuver::Follow, &bend, &turned) - want).abs() < 1e-12);
        assert!(
            damped.steer_reference(Maneuver::Follow, &STRAIGHT, &turned) < 0.0,
            "a heading to the left is steered right"
        );
        // Aimed at the maneuver's lane whatever the spec's aim: a change left
        // from the centre of lane 1 of 3 steers left, as the spec aimed there does.
        let centring = SteerFeedforward {
            offset_gain_per_s: 0.5,
            lateral_rate_max_mps: 1.0,
            max_rel_heading_rad: 0.1,
            ..damped.steer_feedforward.unwrap()
        };
        let own = ControlSpec {
            steer_feedforward: Some(centring),
            ..damped
        };
        let aimed = ControlSpec {
            steer_feedforward: Some(SteerFeedforward {
                towards_maneuver_lane: true,
                ..centring
            }),
            ..own
        };
        let lane1 = EgoState { lane: 1, ..e };
        let left = own.steer_towards_maneuver_lane(Maneuver::ChangeLeft, &STRAIGHT, &lane1);
        assert!(left > 0.0 && own.steer_reference(Maneuver::ChangeLeft, &STRAIGHT, &lane1) == 0.0);
        assert_eq!(left, aimed.steer_reference(Maneuver::ChangeLeft, &STRAIGHT, &lane1));
        assert!(text.starts_with("<|spd_0") && text.ends_with(" left lane is free<|end|>"));
        assert!(text[speed_token(0).len()..].starts_with("<|m_change_left|>"), "{text}");
        for bad in [
            "<|spd_068|>",
            "<|m_follow|><|spd_001|><|str_001|> following the lead vehicle<|end|>",
            "<|spd_999|><|m_follow|><|str_001|> x<|end|>",
            "<|spd_001|><|m_follow|><|str_001|> nonsense<|end|>",
        ] {
            assert!(s.parse(bad).is_err(), "{bad}");
        }
        assert_eq!(s.special_tokens().len(), 5 + 2 * BINS + 1);
    }

    #[test]
    fn a_spec_saves_loads_and_refuses_even_bins() {
        let tmp = tempfile::tempdir().unwrap();
        let s = ControlSpec {
            input: InputMode::BevGaps,
            ..ControlSpec::default()
        };
        s.save(tmp.path()).unwrap();
        assert_eq!(ControlSpec::load(tmp.path()).unwrap(), s);
        // A spec written before the input mode was saved reads as the BEV prompt.
        let mut old = serde_json::to_value(s).unwrap();
        old.as_object_mut().unwrap().remove("input");
        std::fs::write(tmp.path().join(CONTROL), old.to_string()).unwrap();
        assert_eq!(ControlSpec::load(tmp.path()).unwrap().input, InputMode::Bev);
        let mut bad = s;
        bad.steer.bins = 128;
        bad.save(tmp.path()).unwrap();
        let e = ControlSpec::load(tmp.path()).unwrap_err().to_string();
        assert!(
            e.contains("control.json") && e.contains("steer.bins") && e.contains("odd"),
            "{e}"
        );
        let e = ControlSpec::load(&tmp.path().join("none")).unwrap_err().to_string();
        assert!(e.contains("control.json") && e.contains("sft-lora data"), "{e}");
    }
}
