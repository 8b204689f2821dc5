//! Per-episode metrics and the success criteria, from an [`EpisodeLog`]'s
//! 10 Hz samples of the ground truth.
//!
//! - **Average jerk** [m/s^3]: the mean of |a_k - a_{k-1}| / 0.1 s over the
//!   ego's longitudinal acceleration sampled at 10 Hz, unsmoothed (as the
//!   study reports it).
//! - **Comfort**: the share of samples within nuPlan's bounds: longitudinal
//!   jerk <= 4.13 m/s^3, longitudinal acceleration in [-4.05, 2.40] m/s^2,
//!   lateral acceleration <= 4.89 m/s^2, yaw rate <= 0.95 rad/s.
//! - **Minimum TTC** [s]: the smallest bumper gap / closing speed to the
//!   nearest vehicle ahead in the ego's lane, over samples where it closes.
//! - **Lane keeping** [m]: the RMS offset from the lane centre over samples
//!   without a lane change under way or in the last 4 s.
//! - **Progress** [m]: arc length driven.
//!
//! Success (deploy's README states the same):
//! - `car_following`: no collision or off-road, the time gap to the lead
//!   never under 0.5 s, and a gap under 80 m for at least 90 % of the time
//!   (it keeps up);
//! - `overtaking`: no collision or off-road, and the ego is back in its
//!   original lane ahead of the slow vehicle at some point and still ahead of
//!   it at the end;
//! - `mixed`: no collision or off-road, and every lane-change instruction
//!   reaches its target lane within its window (until the next
//!   instruction, or the end), unless the expert's gap test never found a
//!   safe gap during that window.

use dataset_gen::sim::{ScenarioKind, Task};
use serde::{Deserialize, Serialize};

use crate::closed_loop::{CollisionKind, EpisodeLog};

pub const JERK_MAX: f64 = 4.13;
pub const ACCEL_RANGE: [f64; 2] = [-4.05, 2.40];
pub const LAT_ACCEL_MAX: f64 = 4.89;
pub const YAW_RATE_MAX: f64 = 0.95;

/// Why an episode failed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Failure {
    RearEnd,
    FromBehind,
    Side,
    OffRoad,
    /// No crash, but the task's criterion was not met.
    Unfinished,
}

/// One episode's metrics.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMetrics {
    pub success: bool,
    pub failure: Option<Failure>,
    pub collision: bool,
    pub off_road: bool,
    pub progress_m: f64,
    pub avg_jerk_mps3: f64,
    pub comfort_share: f64,
    pub min_ttc_s: Option<f64>,
    pub lane_rms_m: f64,
    pub decisions: usize,
    /// Decisions per simulated second.
    pub decision_hz: f64,
    pub interventions: usize,
}

/// Mean |da/dt| of samples `dt` apart, and each step's |da/dt|.
pub fn jerks(accel: &[f64], dt: f64) -> Vec<f64> {
    accel.windows(2).map(|w| ((w[1] - w[0]) / dt).abs()).collect()
}

pub fn avg_jerk(accel: &[f64], dt: f64) -> f64 {
    let j = jerks(accel, dt);
    j.iter().sum::<f64>() / j.len().max(1) as f64
}

/// Time to collision [s] at a bumper gap closing at `closing` [m/s].
pub fn ttc(gap: f64, closing: f64) -> Option<f64> {
    (closing > 0.0).then(|| gap.max(0.0) / closing)
}

fn criterion(kind: ScenarioKind, log: &EpisodeLog) -> bool {
    let s = &log.samples;
    match kind {
        ScenarioKind::CarFollowing => {
            let mut near = 0usize;
            let mut with_target = 0usize;
            for x in s {
                let Some(ts) = x.target_s else { continue };
                with_target += 1;
                let gap = ts - x.s - 0.5 * (log.ego_length + log.target_length);
                if x.speed > 2.0 && gap / x.speed < 0.5 {
                    return false;
                }
                near += usize::from(gap < 80.0);
            }
            with_target == 0 || near as f64 >= 0.9 * with_target as f64
        }
        ScenarioKind::Overtaking => {
            let Some(Task::Overtake { back_to }) = s.first().map(|x| x.task) else {
                return false;
            };
            let ahead = |x: &crate::closed_loop::Sample| {
                x.target_s
                    .is_some_and(|ts| x.s - ts > 0.5 * (log.ego_length + log.target_length))
            };
            s.iter().any(|x| ahead(x) && x.lane == back_to) && s.last().is_some_and(ahead)
        }
        ScenarioKind::Mixed => {
            let mut i = 0;
            while i < s.len() {
                let task = s[i].task;
                let j = (i..s.len()).find(|&j| s[j].task != task).unwrap_or(s.len());
                if let Task::ChangeLane { to } = task {
                    let window = &s[i..j];
                    let reached = window.iter().any(|x| x.lane == to);
                    let possible = window.iter().any(|x| x.gap_available);
                    if !reached && possible && j < s.len() {
                        return false;
                    }
                    if !reached && possible && j == s.len() {
                        // The window ran to the end of the episode: count it only if
                        // it was long enough for a change (8 s).
                        if window.len() as f64 * 0.1 >= 8.0 {
                            return false;
                        }
                    }
                }
                i = j;
            }
            true
        }
    }
}

/// The metrics of a driven episode of `kind`, its samples `period` apart.
pub fn episode_metrics(kind: ScenarioKind, log: &EpisodeLog, period: f64) -> EpisodeMetrics {
    let s = &log.samples;
    let accel: Vec<f64> = s.iter().map(|x| x.accel).collect();
    let j = jerks(&accel, period);
    let comfortable = s
        .iter()
        .enumerate()
        .filter(|(k, x)| {
            let jerk_ok = *k == 0 || j[k - 1] <= JERK_MAX;
            jerk_ok
                && (ACCEL_RANGE[0]..=ACCEL_RANGE[1]).contains(&x.accel)
                && x.lat_accel.abs() <= LAT_ACCEL_MAX
                && x.yaw_rate.abs() <= YAW_RATE_MAX
        })
        .count();
    let min_ttc = s
        .iter()
        .filter_map(|x| ttc(x.lead_gap?, x.lead_closing?))
        .min_by(f64::total_cmp);
    // Lane keeping: samples at least 4 s after the last lane change or change decision.
    let quiet = (4.0 / period).round() as usize;
    let mut since = quiet;
    let mut sq = (0.0, 0usize);
    for (k, x) in s.iter().enumerate() {
        let moved = k > 0 && s[k - 1].lane != x.lane;
        since = if x.changing || moved { 0 } else { since + 1 };
        if since >= quiet {
            sq.0 += x.offset * x.offset;
            sq.1 += 1;
        }
    }
    let collision = log.collision.is_some();
    let failure = match (log.collision, log.off_road) {
        (Some(CollisionKind::RearEnd), _) => Some(Failure::RearEnd),
        (Some(CollisionKind::FromBehind), _) => Some(Failure::FromBehind),
        (Some(CollisionKind::Side), _) => Some(Failure::Side),
        (None, true) => Some(Failure::OffRoad),
        (None, false) => (!criterion(kind, log)).then_some(Failure::Unfinished),
    };
    EpisodeMetrics {
        success: failure.is_none(),
        failure,
        collision,
        off_road: log.off_road,
        progress_m: s.last().map_or(0.0, |x| x.s) - s.first().map_or(0.0, |x| x.s),
        avg_jerk_mps3: avg_jerk(&accel, period),
        comfort_share: comfortable as f64 / s.len().max(1) as f64,
        min_ttc_s: min_ttc,
        lane_rms_m: if sq.1 > 0 { (sq.0 / sq.1 as f64).sqrt() } else { 0.0 },
        decisions: log.decisions.len(),
        decision_hz: log.decisions.len() as f64 / log.duration_s.max(1e-9),
        interventions: log.decisions.iter().filter(|d| d.intervened).count(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jerk_of_known_profiles() {
        // A ramp of 0.2 m/s^2 per 0.1 s: 2 m/s^3 throughout.
        let ramp: Vec<f64> = (0..20).map(|k| 0.2 * k as f64).collect();
        assert!((avg_jerk(&ramp, 0.1) - 2.0).abs() < 1e-9);
        // Alternating +-0.5 m/s^2: |1.0 / 0.1| = 10 m/s^3 at every step.
        let zigzag: Vec<f64> = (0..11).map(|k| if k % 2 == 0 { 0.5 } else { -0.5 }).collect();
        assert!((avg_jerk(&zigzag, 0.1) - 10.0).abs() < 1e-9);
        assert_eq!(avg_jerk(&[1.0; 5], 0.1), 0.0);
        assert_eq!(avg_jerk(&[1.0], 0.1), 0.0);
    }

    #[test]
    fn ttc_of_a_known_approach() {
        // 30 m closing at 6 m/s: 5 s; opening or level: none.
        assert_eq!(ttc(30.0, 6.0), Some(5.0));
        assert_eq!(ttc(30.0, 0.0), None);
        assert_eq!(ttc(30.0, -2.0), None);
        assert_eq!(ttc(-1.0, 2.0), Some(0.0));
    }
}
