//! Lane keeping and lane changes: a Frenet-frame steering controller shared by
//! traffic and the expert.

use super::road::Road;
use super::vehicle::{VehicleParams, VehicleState};
use crate::math::wrap_pi;

/// Lateral-offset gain [1/s]: how fast the offset error closes.
const K_OFFSET: f64 = 0.8;
/// Heading gain [1/s]: how fast the heading error closes.
const K_HEADING: f64 = 3.0;
/// Largest heading relative to the road the controller asks for [rad].
const MAX_REL_HEADING: f64 = 0.12;

/// A smooth (half-cosine) lateral move from `from_d` to `to_d` [m].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LaneChange {
    pub from_d: f64,
    pub to_d: f64,
    /// Start time [s] and duration [s].
    pub t0: f64,
    pub duration: f64,
    /// Lane it ends in.
    pub to_lane: usize,
}

impl LaneChange {
    /// Desired offset [m] and its rate [m/s] at time `t`.
    pub fn at(&self, t: f64) -> (f64, f64) {
        let tau = ((t - self.t0) / self.duration).clamp(0.0, 1.0);
        let span = self.to_d - self.from_d;
        let d = self.from_d + span * 0.5 * (1.0 - (std::f64::consts::PI * tau).cos());
        let rate = if tau < 1.0 {
            span * 0.5 * std::f64::consts::PI * (std::f64::consts::PI * tau).sin() / self.duration
        } else {
            0.0
        };
        (d, rate)
    }

    pub fn finished(&self, t: f64) -> bool {
        t >= self.t0 + self.duration
    }
}

/// Front-wheel angle [rad] that steers towards offset `d_des` [m] moving at
/// `d_rate` [m/s], given the current Frenet offset `d` and arc length `s`.
pub fn steer(road: &Road, st: &VehicleState, p: &VehicleParams, s: f64, d: f64, d_des: f64, d_rate: f64) -> f64 {
    let (road_psi, kappa) = road.heading_curvature(s);
    let v = st.v.max(1.0);
    let rel = wrap_pi(st.psi - road_psi);
    let lat_rate = d_rate + K_OFFSET * (d_des - d);
    let rel_des = (lat_rate / v).clamp(-MAX_REL_HEADING, MAX_REL_HEADING).asin();
    // Desired yaw rate: follow the road's curvature and close the heading error.
    let yaw_rate = kappa * st.v + K_HEADING * (rel_des - rel);
    (yaw_rate * p.wheelbase / v).atan()
}
