//! Intelligent Driver Model (longitudinal) and MOBIL (lane changes).

use serde::{Deserialize, Serialize};

/// IDM parameters of one driver.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Idm {
    /// Desired speed v0 [m/s].
    pub v0: f64,
    /// Maximum acceleration a [m/s^2].
    pub a: f64,
    /// Comfortable deceleration b [m/s^2].
    pub b: f64,
    /// Desired time headway T [s].
    pub t: f64,
    /// Jam distance s0 [m].
    pub s0: f64,
    /// Acceleration exponent delta.
    pub delta: f64,
}

impl Idm {
    /// The highway-env anchor values with desired speed `v0`.
    pub fn highway(v0: f64) -> Self {
        Self {
            v0,
            a: 3.0,
            b: 5.0,
            t: 1.5,
            s0: 5.0,
            delta: 4.0,
        }
    }

    /// IDM acceleration [m/s^2] at speed `v` behind a leader at bumper gap `gap`
    /// [m] driving at `v_lead` [m/s]; `None` means a free road.
    pub fn accel(&self, v: f64, lead: Option<(f64, f64)>) -> f64 {
        let free = 1.0 - (v / self.v0.max(0.1)).powf(self.delta);
        match lead {
            None => self.a * free,
            Some((gap, v_lead)) => {
                let gap = gap.max(0.1);
                self.a * (free - (self.desired_gap(v, v_lead) / gap).powi(2))
            }
        }
    }

    /// IDM's desired gap s* [m] at speed `v` behind a leader driving at
    /// `v_lead` [m/s]: s0 + max(0, v T + v (v - v_lead) / (2 sqrt(a b))).
    pub fn desired_gap(&self, v: f64, v_lead: f64) -> f64 {
        let dv = v - v_lead;
        self.s0 + (v * self.t + v * dv / (2.0 * (self.a * self.b).sqrt())).max(0.0)
    }
}

/// MOBIL lane-change parameters.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Mobil {
    /// Politeness factor p.
    pub politeness: f64,
    /// Minimum acceleration gain a_th [m/s^2].
    pub min_gain: f64,
    /// Maximum braking imposed on the new follower b_safe [m/s^2].
    pub max_imposed_braking: f64,
}

impl Default for Mobil {
    fn default() -> Self {
        Self {
            politeness: 0.0,
            min_gain: 0.2,
            max_imposed_braking: 2.0,
        }
    }
}

/// Accelerations [m/s^2] MOBIL weighs for one candidate lane change.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaneChangeCase {
    /// Changing vehicle now (a_c) and after the change (ã_c).
    pub self_now: f64,
    pub self_after: f64,
    /// Follower in the target lane now (a_n) and after (ã_n).
    pub new_follower_now: f64,
    pub new_follower_after: f64,
    /// Follower in the current lane now (a_o) and after (ã_o).
    pub old_follower_now: f64,
    pub old_follower_after: f64,
}

impl Mobil {
    /// Safety criterion: the new follower brakes no harder than b_safe, and the
    /// changing vehicle itself would not have to either.
    pub fn safe(&self, c: &LaneChangeCase) -> bool {
        c.new_follower_after >= -self.max_imposed_braking && c.self_after >= -self.max_imposed_braking
    }

    /// Incentive criterion: own gain plus politeness-weighted gains of the
    /// followers exceeds a_th.
    pub fn incentive(&self, c: &LaneChangeCase) -> bool {
        let own = c.self_after - c.self_now;
        let others = (c.new_follower_after - c.new_follower_now) + (c.old_follower_after - c.old_follower_now);
        own + self.politeness * others > self.min_gain
    }

    pub fn should_change(&self, c: &LaneChangeCase) -> bool {
        self.safe(c) && self.incentive(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idm_matches_closed_form() {
        let idm = Idm::highway(30.0);
        // Free road at 15 m/s: a (1 - (1/2)^4).
        assert!((idm.accel(15.0, None) - 3.0 * (1.0 - 0.0625)).abs() < 1e-12);
        // Leader at 30 m gap, 10 m/s, self at 20 m/s.
        let s_star = 5.0 + 20.0 * 1.5 + 20.0 * 10.0 / (2.0 * (15.0f64).sqrt());
        let want = 3.0 * (1.0 - (20.0f64 / 30.0).powi(4) - (s_star / 30.0).powi(2));
        assert!((idm.accel(20.0, Some((30.0, 10.0))) - want).abs() < 1e-12);
        assert!((idm.desired_gap(20.0, 10.0) - s_star).abs() < 1e-12);
        // A leader pulling away fast leaves only the jam distance.
        assert_eq!(idm.desired_gap(20.0, 60.0), 5.0);
        // Standing at half the jam distance behind a standing leader: a (1 - 4).
        assert!((idm.accel(0.0, Some((2.5, 0.0))) + 9.0).abs() < 1e-12);
    }

    #[test]
    fn mobil_on_a_constructed_case() {
        let mobil = Mobil::default();
        // Blocked by a slow leader; the target lane is free and its follower is far.
        let go = LaneChangeCase {
            self_now: -1.0,
            self_after: 0.5,
            new_follower_now: 0.2,
            new_follower_after: -0.5,
            old_follower_now: 0.0,
            old_follower_after: 0.3,
        };
        assert!(mobil.should_change(&go));
        // Same gain, but the new follower would have to brake at 3 m/s^2: unsafe.
        let unsafe_case = LaneChangeCase {
            new_follower_after: -3.0,
            ..go
        };
        assert!(!mobil.should_change(&unsafe_case));
        // Safe but a gain of only 0.1 m/s^2 is below a_th.
        let small = LaneChangeCase { self_after: -0.9, ..go };
        assert!(!mobil.should_change(&small));
        // Politeness 1 makes the follower's loss count: 1.5 - 0.7 + 0.3 = 1.1 > 0.2 still.
        let polite = Mobil {
            politeness: 1.0,
            ..mobil
        };
        assert!(polite.should_change(&go));
        let polite_big_loss = LaneChangeCase {
            new_follower_after: -1.9,
            new_follower_now: 0.5,
            ..go
        };
        assert!(!polite.should_change(&polite_big_loss));
    }
}
