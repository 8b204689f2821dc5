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
//! - **Over the set speed**: the share of samples more than
//!   [`SPEEDING_MARGIN_MPS`] faster than the ego's set (cruise) speed. The
//!   expert's IDM never asks for more than the set speed, so this is time
//!   spent in states its data never shows.
//!
//! Success (deploy's README states the same):
//! - `car_following`: no collision or off-road, the time gap to the lead
//!   never under 0.5 s, and a gap under 80 m for at least 90 % of the time
//!   (it keeps up);
//! - `overtaking`: no collision or off-road, and the ego is back in its
//!   original lane ahead of the slow vehicle at some point and still ahead of
//!   it at the end, unless the passing lane never had a safe gap (the
//!   expert's gap test on the truth, while the ego was in its original lane,
//!   open for [`GAP_HOLD_S`]) at least [`OVERTAKE_TIME_S`] before the end:
//!   the same rule as mixed's;
//! - `mixed`: no collision or off-road, and every lane-change instruction
//!   whose window (until the next instruction, or the episode's end) had a
//!   safe gap (the expert's own gap test on the truth, open for
//!   [`GAP_HOLD_S`]) at least [`CHANGE_TIME_S`] before the window closed
//!   reaches its target lane within that window. One rule for every window: an instruction with no
//!   usable gap, or one given too late to finish, is excused.

use dataset_gen::sim::{ScenarioKind, Task};
use serde::{Deserialize, Serialize};

use crate::closed_loop::{CollisionKind, EpisodeLog};

pub const JERK_MAX: f64 = 4.13;
pub const ACCEL_RANGE: [f64; 2] = [-4.05, 2.40];
pub const LAT_ACCEL_MAX: f64 = 4.89;
pub const YAW_RATE_MAX: f64 = 0.95;
/// How much faster than the set speed counts as over it [m/s].
pub const SPEEDING_MARGIN_MPS: f64 = 2.0;
/// The time a lane change needs once a gap opens [s] (the expert's take
/// about 4-5 s; with margin).
pub const CHANGE_TIME_S: f64 = 8.0;
/// The time an overtake needs once the passing lane opens [s]: two lane
/// changes and closing on and passing a vehicle some 8 m/s slower.
pub const OVERTAKE_TIME_S: f64 = 20.0;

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
    /// 0 in results saved before it existed.
    #[serde(default)]
    pub over_set_share: f64,
    pub min_ttc_s: Option<f64>,
    /// None when no sample was far enough from a lane change.
    pub lane_rms_m: Option<f64>,
    pub decisions: usize,
    /// Decisions per simulated second.
    pub decision_hz: f64,
    /// Decisions the safety layer changed, of either kind.
    pub interventions: usize,
    /// Of those, the lane changes it held back (0 in results saved before
    /// the count existed).
    #[serde(default)]
    pub lane_holds: usize,
}

/// Mean |da/dt| of samples `dt` apart, and each step's |da/dt|.
pub fn jerks(accel: &[f64], dt: f64) -> Vec<f64> {
    accel.windows(2).map(|w| ((w[1] - w[0]) / dt).abs()).collect()
}

pub fn avg_jerk(accel: &[f64], dt: f64) -> f64 {
    let j = jerks(accel, dt);
    j.iter().sum::<f64>() / j.len().max(1) as f64
}

pub use dataset_gen::math::ttc;

/// How long a safe gap has to stay open to count as one [s]. A gap that
/// opens for a moment in dense traffic is no chance to start a ~5 s lane
/// change: the expert, on the same seeds, finishes 83 / 89 / 100 % of its
/// overtakes counted with a hold of 1 / 2 / 3 s (quick).
pub const GAP_HOLD_S: f64 = 3.0;

/// Whether the samples `s` (`dt` apart) had a safe gap into the task's next
/// lane, open for [`GAP_HOLD_S`], at least `need` [s] before they end: the
/// task was then due.
fn due(s: &[crate::closed_loop::Sample], need: f64, dt: f64) -> bool {
    let room = (need / dt).round() as usize;
    let hold = ((GAP_HOLD_S / dt).round() as usize).max(1);
    s.windows(hold)
        .position(|w| w.iter().all(|x| x.gap_available))
        .is_some_and(|k| s.len() - k >= room)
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
            let passed = s.iter().any(|x| ahead(x) && x.lane == back_to) && s.last().is_some_and(ahead);
            passed || !due(s, OVERTAKE_TIME_S, log.sample_dt)
        }
        ScenarioKind::Mixed => {
            let mut i = 0;
            while i < s.len() {
                let task = s[i].task;
                let j = (i..s.len()).find(|&j| s[j].task != task).unwrap_or(s.len());
                if let Task::ChangeLane { to } = task {
                    let window = &s[i..j];
                    let reached = window.iter().any(|x| x.lane == to);
                    if due(window, CHANGE_TIME_S, log.sample_dt) && !reached {
                        return false;
                    }
                }
                i = j;
            }
            true
        }
    }
}

/// The metrics of a driven episode of `kind`.
pub fn episode_metrics(kind: ScenarioKind, log: &EpisodeLog) -> EpisodeMetrics {
    let s = &log.samples;
    let period = log.sample_dt;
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
        over_set_share: s
            .iter()
            .filter(|x| x.speed > log.set_speed + SPEEDING_MARGIN_MPS)
            .count() as f64
            / s.len().max(1) as f64,
        min_ttc_s: min_ttc,
        lane_rms_m: (sq.1 > 0).then(|| (sq.0 / sq.1 as f64).sqrt()),
        decisions: log.decisions.len(),
        decision_hz: log.decisions.len() as f64 / log.duration_s.max(1e-9),
        interventions: log.decisions.iter().filter(|d| d.intervention.any()).count(),
        lane_holds: log.decisions.iter().filter(|d| d.intervention.held_lane).count(),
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

    /// A mixed episode at 10 Hz: `keep` s of keep-lane, then a change to lane 2
    /// for `window` s; a safe gap from `gap_at` s into the window; the ego
    /// reaches lane 2 at `reach_at` s into it (or never).
    fn mixed(keep: f64, window: f64, gap_at: Option<f64>, reach_at: Option<f64>) -> EpisodeLog {
        let n_keep = (keep * 10.0) as usize;
        let n = n_keep + (window * 10.0) as usize;
        let samples = (0..n)
            .map(|k| {
                let w = (k >= n_keep).then(|| (k - n_keep) as f64 * 0.1);
                crate::closed_loop::Sample {
                    t: k as f64 * 0.1,
                    s: 2.5 * k as f64,
                    lane: if w.zip(reach_at).is_some_and(|(w, r)| w >= r) {
                        2
                    } else {
                        1
                    },
                    offset: 0.0,
                    speed: 25.0,
                    accel: 0.0,
                    lat_accel: 0.0,
                    yaw_rate: 0.0,
                    lead_gap: None,
                    lead_closing: None,
                    target_s: None,
                    target_lane: None,
                    task: if w.is_some() {
                        Task::ChangeLane { to: 2 }
                    } else {
                        Task::KeepLane
                    },
                    gap_available: w.zip(gap_at).is_some_and(|(w, g)| w >= g),
                    changing: false,
                }
            })
            .collect();
        EpisodeLog {
            samples,
            decisions: Vec::new(),
            collision: None,
            off_road: false,
            duration_s: n as f64 * 0.1,
            sample_dt: 0.1,
            ego_length: 4.5,
            target_length: 0.0,
            set_speed: 25.0,
        }
    }

    #[test]
    fn mixed_instructions_count_only_when_a_gap_left_time_to_change() {
        let ok = |log: &EpisodeLog| episode_metrics(ScenarioKind::Mixed, log).success;
        // Reached: success, whatever the gaps.
        assert!(ok(&mixed(5.0, 20.0, Some(1.0), Some(6.0))));
        // A gap 19 s before the end and never reached: failed.
        assert!(!ok(&mixed(5.0, 20.0, Some(1.0), None)));
        // No safe gap in the window: excused.
        assert!(ok(&mixed(5.0, 20.0, None, None)));
        // The gap opened 5 s before the end, under CHANGE_TIME_S: excused.
        assert!(ok(&mixed(5.0, 20.0, Some(15.0), None)));
        // Exactly CHANGE_TIME_S of room: counted.
        assert!(!ok(&mixed(5.0, 20.0, Some(12.0), None)));
        // A gap open for less than GAP_HOLD_S is none.
        let mut flicker = mixed(5.0, 20.0, Some(1.0), None);
        let hold = (GAP_HOLD_S / 0.1).round() as usize;
        for (k, x) in flicker.samples.iter_mut().enumerate() {
            x.gap_available &= k % hold != 0;
        }
        assert!(
            ok(&flicker),
            "a gap that never stays open for {GAP_HOLD_S} s is excused"
        );
        // Lane keeping: none when every sample is within 4 s of a change decision.
        let mut busy = mixed(3.0, 0.0, None, None);
        assert_eq!(episode_metrics(ScenarioKind::Mixed, &busy).lane_rms_m, Some(0.0));
        busy.samples.iter_mut().for_each(|x| x.changing = true);
        assert_eq!(episode_metrics(ScenarioKind::Mixed, &busy).lane_rms_m, None);
    }

    #[test]
    fn interventions_count_decisions_and_lane_holds_apart() {
        use crate::agent::Intervention;
        let mut log = mixed(3.0, 0.0, None, None);
        log.decisions = [(false, false), (true, false), (false, true), (true, true)]
            .map(|(held_lane, braked)| crate::closed_loop::DecisionTimes {
                intervention: Intervention { held_lane, braked },
                ..Default::default()
            })
            .to_vec();
        let m = episode_metrics(ScenarioKind::Mixed, &log);
        assert_eq!((m.decisions, m.interventions, m.lane_holds), (4, 3, 2));
    }

    #[test]
    fn time_over_the_set_speed_counts_beyond_the_margin_only() {
        // 100 samples at the set speed of 25 m/s; 30 of them over it by more
        // than the margin, 20 by less.
        let mut log = mixed(10.0, 0.0, None, None);
        for (k, x) in log.samples.iter_mut().enumerate() {
            x.speed += match k {
                0..30 => SPEEDING_MARGIN_MPS + 0.5,
                30..50 => SPEEDING_MARGIN_MPS - 0.5,
                _ => 0.0,
            };
        }
        let m = episode_metrics(ScenarioKind::Mixed, &log);
        assert!((m.over_set_share - 0.3).abs() < 1e-12, "{}", m.over_set_share);
    }

    #[test]
    fn an_overtake_counts_only_when_the_passing_lane_opened_in_time() {
        // 40 s behind the slow vehicle in lane 1, never passing.
        let log = |gap_from: Option<usize>| {
            let mut l = mixed(40.0, 0.0, None, None);
            for (k, x) in l.samples.iter_mut().enumerate() {
                x.task = Task::Overtake { back_to: 1 };
                x.target_s = Some(x.s + 30.0);
                x.gap_available = gap_from.is_some_and(|g| k >= g);
            }
            l
        };
        let ok = |l: &EpisodeLog| episode_metrics(ScenarioKind::Overtaking, l).success;
        assert!(ok(&log(None)), "never a gap: excused");
        assert!(ok(&log(Some(250))), "a gap 15 s before the end: excused");
        assert!(!ok(&log(Some(100))), "a gap 30 s before the end: due, and not passed");
    }
}
