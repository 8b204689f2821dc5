//! Dataset configuration: presets, JSON overrides (unknown keys rejected,
//! merged by `bevpilot_core::config`) and validation that names the
//! offending field.

use std::path::Path;

use serde::{Deserialize, Serialize};

use bevpilot_core::config::{check_range, check_unit, FieldError, Validate};
use bevpilot_core::Preset;

use crate::camera::{CameraConfig, Weather};
use crate::error::Result;
use crate::labels::FilterMode;
use crate::sim::scenario::{Density, ScenarioConfig, ScenarioKind};

/// Everything that determines a dataset, together with the seed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DatasetConfig {
    /// Master seed; every episode's seed derives from it and the episode index.
    pub seed: u64,
    /// Detector frames to record (`frames/`, `labels.jsonl`).
    pub frames: usize,
    /// Decisions between two detector frames of one episode.
    pub frame_stride: usize,
    /// Also record the 10 Hz driving logs (`logs/`): every decision with its image.
    pub logs: bool,
    /// Scenarios, cycled over episodes.
    pub scenarios: Vec<ScenarioKind>,
    /// Densities, cycled over episodes (after scenarios).
    pub densities: Vec<Density>,
    /// Weathers, cycled over episodes (after densities).
    pub weathers: Vec<Weather>,
    pub filter_mode: FilterMode,
    /// Episodes of each scenario held out of every training set (the
    /// detector's and the language model's), spread over densities and weathers.
    pub val_episodes_per_scenario: usize,
    /// Perturbed execution (DART) in a share of the episodes.
    pub perturb: PerturbConfig,
    pub camera: CameraConfig,
    pub sim: ScenarioConfig,
}

/// Perturbed execution (DART, Laskey et al. 2017): in a share of the
/// episodes the expert's commands are executed with Ornstein-Uhlenbeck
/// noise, while the labels stay its undisturbed decisions, so the data holds
/// the states a drifting policy reaches and how the expert recovers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PerturbConfig {
    /// Share of the episodes driven with noise.
    pub share: f64,
    /// Stationary standard deviation of the steering noise (normalised steering units).
    pub steer_sigma: f64,
    /// Stationary standard deviation of the target-speed noise [m/s].
    pub speed_sigma_mps: f64,
    /// Correlation time of both noises [s].
    pub tau_s: f64,
    /// Speed lags (off when absent, as in datasets made before they existed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lag: Option<SpeedLag>,
    /// Slow starts (off when absent, as in datasets made before they existed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub slow_start: Option<SlowStart>,
    /// Lane-change hesitations (off when absent, as in datasets made before
    /// they existed).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub hesitation: Option<Hesitation>,
}

/// Lane-change hesitations, a late start: in a perturbed episode, when the
/// expert starts a lane change, with probability `share` the executor keeps
/// its lane (the expert's lane-keeping command) for a time drawn in
/// [`min_s`, `max_s`], while every label stays the expert's decision. So the
/// data holds the states of a policy that has not yet taken a free gap, or
/// aborted a change: behind the vehicle to pass, slowing to its speed, with
/// the passing lane's traffic going by and the expert asking to change.
/// The hold ends early when the expert no longer asks for the change (the
/// gap closed); a new one can start at its next start of a change.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Hesitation {
    /// Probability that a started lane change is held back.
    pub share: f64,
    /// Shortest and longest hold [s], drawn uniformly.
    pub min_s: f64,
    pub max_s: f64,
}

impl Default for Hesitation {
    fn default() -> Self {
        Self {
            share: 1.0,
            min_s: 2.0,
            max_s: 8.0,
        }
    }
}

/// Slow starts: in a share of the episodes (drawn apart from the noise's
/// share) the ego begins at a fraction of its scenario's initial speed, so
/// the data holds the expert accelerating from far below its set speed with
/// a receding lead or none, the states of a policy that fell behind after a
/// brake. The vehicle behind is never asked to brake harder than
/// `SLOW_START_FOLLOWER_DECEL_MPS2` for it. On quick (one run, 2026-12) the
/// agent then stalled less and rear-ended far more, so no preset turns them
/// on: see dataset-gen's README.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SlowStart {
    /// Share of the episodes that start slow.
    pub share: f64,
    /// Fraction of the initial speed the ego starts at (range).
    pub speed_fraction: [f64; 2],
}

impl Default for SlowStart {
    fn default() -> Self {
        Self {
            share: 0.3,
            speed_fraction: [0.2, 0.6],
        }
    }
}

/// Speed lags, a late reaction: while the expert asks for a speed change of
/// more than `trigger_mps`, a lag starts at `rate_per_s` and the executed
/// target speed freezes at the ego's speed (it brakes late when closing on a
/// lead, accelerates late after a brake). On quick (one run, 2026-12) they
/// made the closed loop far worse, so no preset turns them on: see
/// dataset-gen's README.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SpeedLag {
    /// Rate [1/s] at which a lag starts while the expert asks for a change.
    pub rate_per_s: f64,
    /// Speed change [m/s] the expert must ask for before a lag can start.
    pub trigger_mps: f64,
    /// Shortest and longest lag [s], drawn uniformly.
    pub min_s: f64,
    pub max_s: f64,
    /// A lag ends early when the time to collision with the vehicle ahead or
    /// behind falls under `release_ttc_s` [s], or the time gap to the one
    /// ahead under `release_thw_s` [s]; the expert's command then executes again.
    pub release_ttc_s: f64,
    pub release_thw_s: f64,
    /// Time after a lag before the next one may start [s].
    pub rest_s: f64,
}

impl Default for SpeedLag {
    fn default() -> Self {
        Self {
            rate_per_s: 0.5,
            trigger_mps: 1.0,
            min_s: 1.0,
            max_s: 4.0,
            release_ttc_s: 3.0,
            release_thw_s: 0.8,
            rest_s: 3.0,
        }
    }
}

impl Default for PerturbConfig {
    fn default() -> Self {
        Self {
            share: 0.4,
            steer_sigma: 0.006,
            speed_sigma_mps: 1.0,
            tau_s: 1.0,
            lag: None,
            slow_start: None,
            hesitation: None,
        }
    }
}

impl Default for DatasetConfig {
    fn default() -> Self {
        Self::preset(Preset::Quick)
    }
}

impl DatasetConfig {
    pub fn preset(p: Preset) -> Self {
        let base = Self {
            seed: 0,
            frames: 4800,
            frame_stride: 5,
            logs: true,
            scenarios: ScenarioKind::ALL.to_vec(),
            densities: Density::ALL.to_vec(),
            weathers: Weather::ALL.to_vec(),
            filter_mode: FilterMode::Center,
            val_episodes_per_scenario: 4,
            perturb: PerturbConfig::default(),
            camera: CameraConfig::default(),
            sim: ScenarioConfig::default(),
        };
        match p {
            Preset::Quick => base,
            Preset::Tiny => Self {
                frames: 36,
                frame_stride: 10,
                val_episodes_per_scenario: 1,
                camera: CameraConfig {
                    width_px: 32,
                    height_px: 152,
                    ..CameraConfig::default()
                },
                sim: ScenarioConfig {
                    duration_s: 6.0,
                    ..ScenarioConfig::default()
                },
                ..base
            },
            Preset::Paper => Self {
                frames: 20000,
                val_episodes_per_scenario: 20,
                camera: CameraConfig {
                    width_px: 160,
                    height_px: 768,
                    ..CameraConfig::default()
                },
                sim: ScenarioConfig {
                    duration_s: 40.0,
                    ..ScenarioConfig::default()
                },
                ..base
            },
        }
    }

    /// The preset with a JSON file of overrides merged in (objects merge key by
    /// key; anything else replaces), validated.
    pub fn with_overrides(self, path: &Path) -> Result<Self> {
        Ok(bevpilot_core::config::with_overrides(self, Some(path))?)
    }

    /// Merges a JSON value of overrides, then validates.
    pub fn merged(self, patch: serde_json::Value, origin: &str) -> Result<Self> {
        Ok(bevpilot_core::config::merged(&self, patch, origin)?)
    }

    /// Checks ranges; the error names `origin` and the field.
    pub fn check(&self, origin: &str) -> Result<()> {
        self.validate().map_err(|e| e.at(origin))?;
        Ok(())
    }

    /// Number of detector frames one full episode yields.
    pub fn frames_per_episode(&self) -> usize {
        self.sim.decisions().div_ceil(self.frame_stride.max(1))
    }

    /// Number of episodes needed for `frames` detector frames.
    pub fn episodes(&self) -> usize {
        self.frames.div_ceil(self.frames_per_episode().max(1))
    }
}

/// `PREFIX.min_s` and `PREFIX.max_s`, a range of durations [s]: the shortest
/// non-negative and finite, the longest finite and at least the shortest.
fn check_durations(prefix: &str, min_s: f64, max_s: f64) -> std::result::Result<(), FieldError> {
    if !(min_s >= 0.0 && min_s.is_finite()) {
        return Err(FieldError::new(
            format!("{prefix}.min_s"),
            format!("must be a non-negative finite number, got {min_s}"),
        ));
    }
    if !(max_s >= min_s && max_s.is_finite()) {
        return Err(FieldError::new(
            format!("{prefix}.max_s"),
            format!("must be finite and at least min_s ({min_s}), got {max_s}"),
        ));
    }
    Ok(())
}

impl Validate for DatasetConfig {
    /// Checks ranges; the error names the field.
    fn validate(&self) -> std::result::Result<(), FieldError> {
        let fail = |field: &str, message: String| -> std::result::Result<(), FieldError> {
            Err(FieldError::new(field, message))
        };
        let c = &self.camera;
        if !(c.height_m > 0.0 && c.height_m.is_finite()) {
            return fail(
                "camera.height_m",
                format!("must be a positive height in metres, got {}", c.height_m),
            );
        }
        for (name, fov) in [("camera.fov_x_deg", c.fov_x_deg), ("camera.fov_y_deg", c.fov_y_deg)] {
            if !(fov > 0.0 && fov < 180.0) {
                return fail(name, format!("must be in (0, 180) degrees, got {fov}"));
            }
        }
        for (name, px) in [("camera.width_px", c.width_px), ("camera.height_px", c.height_px)] {
            if !(8..=4096).contains(&px) {
                return fail(name, format!("must be in 8..=4096 pixels, got {px}"));
            }
        }
        if !(1..=8).contains(&c.supersample) {
            return fail("camera.supersample", format!("must be in 1..=8, got {}", c.supersample));
        }
        if self.frames == 0 {
            return fail("frames", "must be at least 1".into());
        }
        if self.frame_stride == 0 {
            return fail("frame_stride", "must be at least 1".into());
        }
        for (name, empty) in [
            ("scenarios", self.scenarios.is_empty()),
            ("densities", self.densities.is_empty()),
            ("weathers", self.weathers.is_empty()),
        ] {
            if empty {
                return fail(name, "must list at least one value".into());
            }
        }
        let s = &self.sim;
        if !(s.duration_s > 0.0 && s.duration_s <= 3600.0) {
            return fail(
                "sim.duration_s",
                format!("must be in (0, 3600] seconds, got {}", s.duration_s),
            );
        }
        if s.decision_hz == 0 || s.physics_hz < s.decision_hz || !s.physics_hz.is_multiple_of(s.decision_hz) {
            return fail(
                "sim.physics_hz",
                format!(
                    "must be a multiple of sim.decision_hz ({}), got {}",
                    s.decision_hz, s.physics_hz
                ),
            );
        }
        let r = &s.road;
        if !(1..=8).contains(&r.lanes) {
            return fail("sim.road.lanes", format!("must be in 1..=8, got {}", r.lanes));
        }
        if !(r.lane_width_m > 1.0 && r.lane_width_m < 10.0) {
            return fail(
                "sim.road.lane_width_m",
                format!("must be in (1, 10) metres, got {}", r.lane_width_m),
            );
        }
        let needed = s.ego.max_speed_mps * s.duration_s + 200.0;
        if r.length_m < needed.min(r.lead_in_m + 500.0) || r.lead_in_m < 2.0 * s.traffic.window_m[0] {
            return fail(
                "sim.road.length_m",
                format!(
                    "road of {} m with a {} m lead-in is too short for the traffic window",
                    r.length_m, r.lead_in_m
                ),
            );
        }
        let ranges = [
            ("sim.road.straight_m", r.straight_m),
            ("sim.road.curve_radius_m", r.curve_radius_m),
            ("sim.road.curve_angle_deg", r.curve_angle_deg),
            ("sim.traffic.desired_speed_mps", s.traffic.desired_speed_mps),
            ("sim.traffic.time_headway_s", s.traffic.time_headway_s),
            ("sim.traffic.lane_change_s", s.traffic.lane_change_s),
            ("sim.ego.desired_speed_mps", s.ego.desired_speed_mps),
            ("sim.car_following.lead_gap_m", s.car_following.lead_gap_m),
            ("sim.car_following.lead_speed_mps", s.car_following.lead_speed_mps),
            (
                "sim.car_following.hard_brake_decel_mps2",
                s.car_following.hard_brake_decel_mps2,
            ),
            ("sim.overtaking.lead_speed_mps", s.overtaking.lead_speed_mps),
            ("sim.mixed.switch_interval_s", s.mixed.switch_interval_s),
        ];
        for (name, range) in ranges {
            check_range(name, range)?;
        }
        if r.curve_radius_m[0] < 50.0 {
            return fail(
                "sim.road.curve_radius_m",
                format!("radius must be at least 50 m, got {}", r.curve_radius_m[0]),
            );
        }
        if s.car_following.hard_brake_decel_mps2[1] > 8.0 {
            return fail(
                "sim.car_following.hard_brake_decel_mps2",
                "must not exceed 8 m/s^2".into(),
            );
        }
        if s.traffic
            .vehicles_per_km_lane
            .iter()
            .any(|&v| !(0.0..=100.0).contains(&v))
        {
            return fail(
                "sim.traffic.vehicles_per_km_lane",
                "each value must be in [0, 100]".into(),
            );
        }
        let p = &self.perturb;
        check_unit("perturb.share", p.share)?;
        for (name, v) in [
            ("perturb.steer_sigma", p.steer_sigma),
            ("perturb.speed_sigma_mps", p.speed_sigma_mps),
        ] {
            if !(v >= 0.0 && v.is_finite()) {
                return fail(name, format!("must be a non-negative standard deviation, got {v}"));
            }
        }
        if !(p.tau_s > 0.0 && p.tau_s.is_finite()) {
            return fail("perturb.tau_s", format!("must be a positive time [s], got {}", p.tau_s));
        }
        if let Some(l) = &p.lag {
            for (name, v) in [
                ("perturb.lag.rate_per_s", l.rate_per_s),
                ("perturb.lag.trigger_mps", l.trigger_mps),
                ("perturb.lag.release_ttc_s", l.release_ttc_s),
                ("perturb.lag.release_thw_s", l.release_thw_s),
                ("perturb.lag.rest_s", l.rest_s),
            ] {
                if !(v >= 0.0 && v.is_finite()) {
                    return fail(name, format!("must be a non-negative finite number, got {v}"));
                }
            }
            check_durations("perturb.lag", l.min_s, l.max_s)?;
        }
        if let Some(st) = &p.slow_start {
            check_unit("perturb.slow_start.share", st.share)?;
            let [lo, hi] = st.speed_fraction;
            if !(0.0 <= lo && lo <= hi && hi <= 1.0) {
                return fail(
                    "perturb.slow_start.speed_fraction",
                    format!("must be a range within [0, 1], got [{lo}, {hi}]"),
                );
            }
        }
        if let Some(h) = &p.hesitation {
            check_unit("perturb.hesitation.share", h.share)?;
            check_durations("perturb.hesitation", h.min_s, h.max_s)?;
        }
        if !self.camera.forward_offset_m.is_finite() {
            return fail("camera.forward_offset_m", "must be finite".into());
        }
        if s.ego.speed_tau_s.is_nan() || s.ego.speed_tau_s <= 0.0 {
            return fail(
                "sim.ego.speed_tau_s",
                format!("must be positive, got {}", s.ego.speed_tau_s),
            );
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn err(patch: serde_json::Value) -> String {
        DatasetConfig::preset(Preset::Tiny)
            .merged(patch, "over.json")
            .unwrap_err()
            .to_string()
    }

    #[test]
    fn bad_overrides_name_the_field() {
        let e = err(json!({"camera": {"hieght_m": 3}}));
        assert!(e.contains("camera") && e.contains("hieght_m"), "{e}");
        let e = err(json!({"camera": {"height_m": "high"}}));
        assert!(e.contains("camera.height_m") && e.contains("invalid type"), "{e}");
        let e = err(json!({"camera": {"height_m": -2.0}}));
        assert!(e.contains("camera.height_m") && e.contains("positive"), "{e}");
        let e = err(json!({"camera": {"fov_x_deg": 180.0}}));
        assert!(e.contains("camera.fov_x_deg") && e.contains("(0, 180)"), "{e}");
        let e = err(json!({"sim": {"road": {"lanes": 0}}}));
        assert!(e.contains("sim.road.lanes"), "{e}");
        let e = err(json!({"scenarios": ["car_following", "parking"]}));
        assert!(e.contains("scenarios") && e.contains("parking"), "{e}");
        let e = err(json!({"perturb": {"hesitation": {"min_s": 3.0, "max_s": 1.0}}}));
        assert!(
            e.contains("perturb.hesitation.max_s") && e.contains("at least min_s"),
            "{e}"
        );
        let e = err(json!({"perturb": {"hesitation": {"share": 1.5}}}));
        assert!(e.contains("perturb.hesitation.share"), "{e}");
    }

    #[test]
    fn good_override_applies() {
        let cfg = DatasetConfig::preset(Preset::Tiny)
            .merged(json!({"camera": {"height_m": 25.0}, "seed": 9}), "x")
            .unwrap();
        assert_eq!(cfg.camera.height_m, 25.0);
        assert_eq!(cfg.seed, 9);
        assert_eq!(cfg.camera.width_px, 32);
        // An empty object turns a switch on with its defaults.
        let cfg = DatasetConfig::preset(Preset::Quick)
            .merged(json!({"perturb": {"hesitation": {}}}), "x")
            .unwrap();
        assert_eq!(cfg.perturb.hesitation, Some(Hesitation::default()));
    }

    #[test]
    fn presets_validate() {
        for p in Preset::ALL {
            DatasetConfig::preset(p).check(p.name()).unwrap();
        }
    }
}
