//! The expert ego autopilot: executes a task instruction and explains itself
//! with a maneuver and a reason code.
//!
//! The expert is a pure function of an [`Observation`], built the way the
//! agent's is: the ego's own state (speed, lane, offset in it, heading
//! relative to the road, set speed; not its acceleration, which is the
//! previous command), the road (lanes, width,
//! curvature at the ego), the task, and the vehicles **inside the camera
//! view** with their road-frame position (`ds`, `d`), size and relative
//! along-road speed (`vs`), which a tracker estimates from positions over the
//! last steps. No other vehicle's acceleration, intent or driver parameters,
//! no vehicle beyond the view, no memory of earlier decisions: a decision
//! recomputed from a logged record equals the logged one (tested).
//!
//! - Longitudinal: IDM (the ego's own T, s0, a, b and set speed) behind the
//!   nearest vehicle ahead that occupies the ego's lane or the lane it is
//!   moving into. The target speed is v + a tau.
//! - Lateral: the desired lane follows from the task and the gaps; steering
//!   closes the offset to that lane's centre at a bounded lateral rate,
//!   follows the road's curvature and damps the heading error.
//! - Lane changes, one lane at a time, start when the target lane has room
//!   ahead and behind and neither the ego nor the new follower (modelled with
//!   generic IDM parameters, since its own are private) has to brake harder
//!   than 2 m/s^2; a change the ego is half a metre into goes on unless the
//!   target lane closes right beside it.

use serde::{Deserialize, Serialize};

use super::idm::Idm;
use super::neighbours;
use super::scenario::{EgoConfig, Task};
use super::vehicle::VehicleParams;
use super::world::EgoCommand;
use crate::schema::{EgoState, ObjectLabel, RoadInfo};

/// What the ego is doing this decision (the first control token).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Maneuver {
    KeepLane,
    Follow,
    ChangeLeft,
    ChangeRight,
    Brake,
}

impl Maneuver {
    pub const ALL: [Maneuver; 5] = [
        Self::KeepLane,
        Self::Follow,
        Self::ChangeLeft,
        Self::ChangeRight,
        Self::Brake,
    ];

    /// Whether it moves to another lane.
    pub fn is_lane_change(self) -> bool {
        matches!(self, Self::ChangeLeft | Self::ChangeRight)
    }
}

/// Why the expert acts as it does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Reason {
    ClearRoad,
    KeepingDistance,
    LeadSlower,
    LeadBraking,
    FollowingLead,
    NoLead,
    LeftLaneFree,
    RightLaneFree,
    LeftLaneBlocked,
    RightLaneBlocked,
    NoLeftLane,
    NoRightLane,
    Passing,
    Returning,
    OvertakeComplete,
    LaneChangeComplete,
    EmergencyBraking,
}

impl Reason {
    pub const ALL: [Reason; 17] = [
        Self::ClearRoad,
        Self::KeepingDistance,
        Self::LeadSlower,
        Self::LeadBraking,
        Self::FollowingLead,
        Self::NoLead,
        Self::LeftLaneFree,
        Self::RightLaneFree,
        Self::LeftLaneBlocked,
        Self::RightLaneBlocked,
        Self::NoLeftLane,
        Self::NoRightLane,
        Self::Passing,
        Self::Returning,
        Self::OvertakeComplete,
        Self::LaneChangeComplete,
        Self::EmergencyBraking,
    ];

    /// A short English explanation.
    pub fn text(self) -> &'static str {
        match self {
            Self::ClearRoad => "road ahead is clear",
            Self::KeepingDistance => "keeping a safe distance to the lead vehicle",
            Self::LeadSlower => "lead vehicle is slower",
            Self::LeadBraking => "closing in on the lead vehicle, braking",
            Self::FollowingLead => "following the lead vehicle",
            Self::NoLead => "no lead vehicle to follow",
            Self::LeftLaneFree => "left lane is free",
            Self::RightLaneFree => "right lane is free",
            Self::LeftLaneBlocked => "left lane is occupied, waiting for a gap",
            Self::RightLaneBlocked => "right lane is occupied, waiting for a gap",
            Self::NoLeftLane => "there is no lane to the left",
            Self::NoRightLane => "there is no lane to the right",
            Self::Passing => "passing the slower vehicle",
            Self::Returning => "passed the vehicle, returning to the lane",
            Self::OvertakeComplete => "overtake complete",
            Self::LaneChangeComplete => "in the target lane",
            Self::EmergencyBraking => "emergency braking: collision risk ahead",
        }
    }
}

/// One expert decision.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExpertControl {
    /// Target speed [m/s].
    pub target_speed: f64,
    /// Steering in [-1, 1], positive to the left.
    pub steer: f64,
    /// Throttle in [0, 1].
    pub throttle: f64,
    /// Brake in [0, 1].
    pub brake: f64,
    pub maneuver: Maneuver,
    pub reason: Reason,
}

impl ExpertControl {
    /// Its numbers rounded to 1e-4, as the dataset stores them.
    pub fn rounded(mut self) -> Self {
        for v in [
            &mut self.target_speed,
            &mut self.steer,
            &mut self.throttle,
            &mut self.brake,
        ] {
            *v = crate::math::round4(*v);
        }
        self
    }

    pub fn command(&self) -> EgoCommand {
        EgoCommand {
            target_speed: self.target_speed,
            steer: self.steer,
        }
    }
}

/// What the expert decides from (see the module docs).
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    pub ego: &'a EgoState,
    pub road: &'a RoadInfo,
    /// Vehicles inside the view.
    pub objects: &'a [ObjectLabel],
    pub task: Task,
}

/// The expert's fixed settings: its driving style and its car.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertParams {
    pub ego: EgoConfig,
    pub vehicle: VehicleParams,
}

impl ExpertParams {
    pub fn new(ego: &EgoConfig) -> Self {
        Self {
            ego: ego.clone(),
            vehicle: VehicleParams::ego(),
        }
    }

    fn idm(&self, set_speed: f64) -> Idm {
        Idm {
            v0: set_speed,
            a: self.ego.accel_mps2,
            b: self.ego.comfort_decel_mps2,
            t: self.ego.time_headway_s,
            s0: self.ego.jam_distance_m,
            delta: 4.0,
        }
    }
}

/// Deceleration at which the expert says it brakes [m/s^2].
pub const BRAKE_DECEL: f64 = 3.0;
/// Deceleration beyond which the braking is an emergency [m/s^2].
const EMERGENCY_DECEL: f64 = 6.0;
/// A lead this much slower than the set speed is worth passing [m/s].
pub const PASS_MARGIN_MPS: f64 = 4.0;
// The steering's gains are public: the steering token's reference centres
// the lane the ego is in with the same law (sft-lora's control spec).
/// Lateral rate the steering closes an offset at, at most [m/s] (a lane change takes about 5 s).
pub const LAT_RATE_MAX: f64 = 1.0;
/// Offset gain [1/s] and heading gain [1/s] of the steering.
pub const K_OFFSET: f64 = 0.5;
pub const K_HEADING: f64 = 2.0;
/// Largest heading relative to the road the steering asks for [rad].
pub const MAX_REL_HEADING: f64 = 0.1;
/// A lane change this far into the move [m] is committed to.
pub const COMMITTED_M: f64 = 0.5;
/// A committed lane change is given up when a vehicle behind in the lane
/// it moves to would reach the ego within this long [s] (gap over closing
/// speed): about the time the rest of the change takes at `LAT_RATE_MAX`.
pub const ABORT_TTC_S: f64 = 3.0;

/// A vehicle as the expert sees it.
struct Other<'a> {
    o: &'a ObjectLabel,
    /// Bumper-to-bumper gap along the road [m]: ahead positive, behind positive too.
    gap: f64,
}

/// Road-frame helpers over one observation.
struct Scene<'a> {
    obs: &'a Observation<'a>,
    params: &'a ExpertParams,
}

impl Scene<'_> {
    /// The nearest vehicle ahead (`ahead`) or behind occupying `lane`.
    fn neighbour(&self, lane: usize, ahead: bool) -> Option<Other<'_>> {
        let (o, gap) = neighbours::neighbour(
            self.obs.objects,
            self.obs.road.lane_width,
            lane,
            ahead,
            self.params.vehicle.length,
        )?;
        Some(Other { o, gap })
    }

    fn speed(&self) -> f64 {
        self.obs.ego.speed
    }

    /// IDM acceleration that respects every lane in `lanes`: the least of
    /// IDM's accelerations behind each lane's nearest vehicle ahead (the
    /// free road's where a lane has none). Behind the nearer of two leads
    /// instead, the command jumped by up to 3 m/s^2 when two leads' gaps
    /// crossed during a lane change (a fast car just ahead in the target
    /// lane hid a closing one in the lane being left), which no function
    /// of the scene a model learns smoothly could follow.
    fn accel(&self, lanes: &[usize]) -> f64 {
        let v = self.speed();
        let idm = self.params.idm(self.obs.ego.set_speed);
        lanes
            .iter()
            .map(|&l| idm.accel(v, self.neighbour(l, true).map(|l| (l.gap, v + l.o.vs))))
            .fold(f64::INFINITY, f64::min)
    }

    /// Whether the ego can move into `lane` now. `committed`: it is already
    /// part of the way over, and only a vehicle right beside it or one
    /// closing from behind within `ABORT_TTC_S` stops it. Without the
    /// second, a change the agent had drifted past the commitment point
    /// went on into a car closing at 8 m/s 13 m behind, and the rule gave
    /// it up only 2.5 m before contact.
    fn gap_safe(&self, lane: usize, committed: bool, clearance_behind: f64) -> bool {
        if lane >= self.obs.road.lanes {
            return false;
        }
        let v = self.speed();
        let idm = self.params.idm(self.obs.ego.set_speed);
        let scale = if committed { 0.3 } else { 1.0 };
        let ahead_ok = self.neighbour(lane, true).is_none_or(|l| {
            l.gap > scale * (0.6 * v).max(10.0) && (committed || idm.accel(v, Some((l.gap, v + l.o.vs))) > -2.0)
        });
        let behind_ok = self.neighbour(lane, false).is_none_or(|f| {
            let vf = v + f.o.vs;
            // The follower's own parameters are private: a generic driver.
            let follower = Idm::highway(vf.max(1.0) + 5.0);
            let reaches_in = if vf > v { f.gap / (vf - v) } else { f64::INFINITY };
            f.gap > scale * clearance_behind.max(0.5 * vf).max(8.0)
                && match committed {
                    true => reaches_in > ABORT_TTC_S,
                    false => follower.accel(vf, Some((f.gap, v))) > -2.0,
                }
        });
        ahead_ok && behind_ok
    }
}

/// How far `ego` is into a move from its lane towards `lane` [m]: its
/// offset from the lane centre on that side (negative on the other).
pub fn progress_towards(ego: &EgoState, lane: usize) -> f64 {
    if lane > ego.lane {
        ego.lateral_offset
    } else {
        -ego.lateral_offset
    }
}

/// Maneuver and reason of a lane change towards `target` from `lane` (`back`: returning after a pass).
fn changing(lane: usize, target: usize, back: bool) -> (Maneuver, Reason) {
    let left = target > lane;
    let m = if left {
        Maneuver::ChangeLeft
    } else {
        Maneuver::ChangeRight
    };
    let r = match (back, left) {
        (true, _) => Reason::Returning,
        (false, true) => Reason::LeftLaneFree,
        (false, false) => Reason::RightLaneFree,
    };
    (m, r)
}

/// The reason for waiting to change lanes to the left (`left`) or right.
pub fn blocked(left: bool) -> Reason {
    if left {
        Reason::LeftLaneBlocked
    } else {
        Reason::RightLaneBlocked
    }
}

/// The lane an overtake from `lane` passes in on a road of `lanes`: the
/// left one, or the right one where there is no lane to the left.
pub fn passing_lane(lane: usize, lanes: usize) -> Option<usize> {
    match lane + 1 < lanes {
        true => Some(lane + 1),
        false => lane.checked_sub(1),
    }
}

/// The lane the ego should steer to, the maneuver and the reason, before
/// the longitudinal check for braking.
fn plan(sc: &Scene, accel_here: f64) -> (usize, Maneuver, Reason) {
    let obs = sc.obs;
    let lane = obs.ego.lane;
    let lanes = obs.road.lanes;
    let v = sc.speed();
    let lane_reason = |following: bool| -> Reason {
        match sc.neighbour(lane, true) {
            Some(l) if accel_here < -1.5 && l.o.vs < -1.0 => Reason::LeadBraking,
            Some(_) if following => Reason::FollowingLead,
            Some(l) if v + l.o.vs < obs.ego.set_speed - 1.0 => Reason::LeadSlower,
            Some(_) => Reason::KeepingDistance,
            None if following => Reason::NoLead,
            None => Reason::ClearRoad,
        }
    };
    // One lane towards `to` if the gap allows, else stay.
    let towards = |to: usize, clearance: f64| -> Option<usize> {
        let next = if to > lane { lane + 1 } else { lane - 1 };
        let committed = progress_towards(obs.ego, next) > COMMITTED_M;
        sc.gap_safe(next, committed, clearance).then_some(next)
    };
    match obs.task {
        Task::KeepLane => (lane, Maneuver::KeepLane, lane_reason(false)),
        Task::Follow => (lane, Maneuver::Follow, lane_reason(true)),
        Task::ChangeLane { to } if to >= lanes || to == lane => {
            let r = if to == lane {
                Reason::LaneChangeComplete
            } else {
                lane_reason(false)
            };
            (lane, Maneuver::KeepLane, r)
        }
        Task::ChangeLane { to } => match towards(to, 0.0) {
            Some(next) => {
                let (m, r) = changing(lane, next, false);
                (next, m, r)
            }
            None => (lane, Maneuver::KeepLane, blocked(to > lane)),
        },
        Task::Overtake { back_to } if back_to < lanes && lane != back_to => {
            // In the passing lane: back once the passed vehicle is well behind
            // and no vehicle worth passing is ahead in the lane to return to.
            let clearance = (0.6 * v).max(10.0);
            let ret = if back_to > lane { lane + 1 } else { lane - 1 };
            let slow_ahead = sc
                .neighbour(ret, true)
                .is_some_and(|l| v + l.o.vs < obs.ego.set_speed - PASS_MARGIN_MPS);
            match towards(back_to, clearance) {
                Some(next) if !slow_ahead => {
                    let (m, r) = changing(lane, next, true);
                    (next, m, r)
                }
                _ => (lane, Maneuver::KeepLane, Reason::Passing),
            }
        }
        Task::Overtake { .. } => {
            // In the lane to return to: pass a lead much slower than the set speed.
            let slow = sc
                .neighbour(lane, true)
                .is_some_and(|l| v + l.o.vs < obs.ego.set_speed - PASS_MARGIN_MPS);
            if !slow {
                return (lane, Maneuver::Follow, lane_reason(true));
            }
            let Some(pass) = passing_lane(lane, lanes) else {
                return (lane, Maneuver::Follow, Reason::NoLeftLane);
            };
            let left = pass > lane;
            let committed = progress_towards(obs.ego, pass) > COMMITTED_M;
            if sc.gap_safe(pass, committed, 0.0) {
                let (m, r) = changing(lane, pass, false);
                (pass, m, r)
            } else {
                (lane, Maneuver::Follow, blocked(left))
            }
        }
    }
}

/// The heading relative to the road [rad] the steering asks for to close
/// a lateral error `d_err` [m] at speed `v` [m/s]: the lateral rate
/// `k_offset` d_err, capped at `lat_rate_max` [m/s], and the heading at
/// `max_rel_heading` [rad]. Shared with the steering token's reference.
pub fn closing_heading(d_err: f64, v: f64, k_offset: f64, lat_rate_max: f64, max_rel_heading: f64) -> f64 {
    let lat_rate = (k_offset * d_err).clamp(-lat_rate_max, lat_rate_max);
    (lat_rate / v).clamp(-max_rel_heading, max_rel_heading).asin()
}

/// Steering in [-1, 1] that brings the ego to the centre of `lane`.
fn steer(sc: &Scene, lane: usize) -> f64 {
    let e = sc.obs.ego;
    let p = &sc.params.vehicle;
    let v = e.speed.max(1.0);
    let d_err = (lane as f64 - e.lane as f64) * sc.obs.road.lane_width - e.lateral_offset;
    let rel_des = closing_heading(d_err, v, K_OFFSET, LAT_RATE_MAX, MAX_REL_HEADING);
    let rel = e.heading.to_radians();
    // Follow the road's curvature and close the heading error.
    let yaw_rate = sc.obs.road.curvature * e.speed + K_HEADING * (rel_des - rel);
    let delta = (yaw_rate * p.wheelbase / v).atan();
    (delta / p.max_steer).clamp(-1.0, 1.0)
}

/// Whether the expert would find a safe gap to start moving into `lane` now.
pub fn gap_available(params: &ExpertParams, obs: &Observation, lane: usize) -> bool {
    Scene { obs, params }.gap_safe(lane, false, 0.0)
}

/// Whether the expert would go on with a change into `lane` it is already
/// committed to (`COMMITTED_M` into it).
pub fn gap_holds(params: &ExpertParams, obs: &Observation, lane: usize) -> bool {
    Scene { obs, params }.gap_safe(lane, true, 0.0)
}

/// The expert's decision for an observation.
pub fn decide(params: &ExpertParams, obs: &Observation) -> ExpertControl {
    let sc = Scene { obs, params };
    let lane = obs.ego.lane;
    let here = sc.accel(&[lane]);
    let (desired, mut maneuver, mut reason) = plan(&sc, here);
    let lanes: Vec<usize> = if desired == lane {
        vec![lane]
    } else {
        vec![lane, desired]
    };
    let mut accel = sc.accel(&lanes);
    if accel < -BRAKE_DECEL {
        maneuver = Maneuver::Brake;
        reason = if accel < -EMERGENCY_DECEL {
            Reason::EmergencyBraking
        } else {
            Reason::LeadBraking
        };
    }
    let p = &params.vehicle;
    accel = accel.clamp(-p.max_decel, p.max_accel);
    let tau = params.ego.speed_tau_s;
    let v = obs.ego.speed;
    let target_speed = (v + accel * tau).clamp(0.0, params.ego.max_speed_mps);
    let applied = (target_speed - v) / tau;
    ExpertControl {
        target_speed,
        steer: steer(&sc, desired),
        throttle: (applied / p.max_accel).clamp(0.0, 1.0),
        brake: (-applied / p.max_decel).clamp(0.0, 1.0),
        maneuver,
        reason,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 1.8 x 4.6 m car `ds` ahead along the road at lateral `d`, moving
    /// `vs` faster than the ego.
    fn car(ds: f64, d: f64, vs: f64) -> ObjectLabel {
        ObjectLabel {
            ds,
            d,
            vs,
            ..ObjectLabel::boxed(1, -d, ds, 1.8, 4.6, 0.0)
        }
    }

    /// The ego in lane 0 of 3 at 17 m/s (set 26), 0.8 m into a change to
    /// lane 1 (committed: only a car beside it would stop it).
    fn ego() -> EgoState {
        EgoState {
            speed: 17.0,
            set_speed: 26.0,
            accel: 0.0,
            lateral_offset: 0.8,
            lane: 0,
            heading: 2.5,
            x: 0.0,
            y: 0.8,
            psi: 0.0,
            s: 0.0,
            d: 0.8,
        }
    }

    fn decide_with(objects: &[ObjectLabel]) -> ExpertControl {
        let road = RoadInfo {
            lanes: 3,
            lane_width: 3.5,
            curvature: 0.0,
        };
        let ego = ego();
        let obs = Observation {
            ego: &ego,
            road: &road,
            objects,
            task: Task::ChangeLane { to: 1 },
        };
        decide(&ExpertParams::new(&EgoConfig::default()), &obs)
    }

    /// While it changes lanes the ego keeps to IDM behind both leads: a
    /// fast car just ahead in the target lane does not hide a closing one
    /// in the lane it leaves, and the command moves smoothly as their gaps
    /// cross.
    #[test]
    fn a_lane_change_respects_the_leads_of_both_lanes() {
        let v = ego().speed;
        // Closing at 1 m/s 32 m ahead in lane 0; IDM brakes behind it alone.
        let slow = car(32.0, 0.0, -1.0);
        let alone = decide_with(std::slice::from_ref(&slow));
        assert_eq!(alone.maneuver, Maneuver::ChangeLeft);
        assert!(alone.target_speed < v - 0.5, "{alone:?}");
        let mut last = None;
        for ds in [30.0, 31.5, 32.0, 32.5, 34.0] {
            let c = decide_with(&[slow.clone(), car(ds, 3.5, 9.0)]);
            assert_eq!(c.maneuver, Maneuver::ChangeLeft);
            // The fast car 9 m/s ahead asks for more than the slow one: the slow one decides.
            assert!(
                (c.target_speed - alone.target_speed).abs() < 0.05,
                "{ds}: {c:?} {alone:?}"
            );
            if let Some(prev) = last.replace(c.target_speed) {
                assert!(
                    (c.target_speed - prev).abs() < 0.05,
                    "{ds}: jumped from {prev} to {}",
                    c.target_speed
                );
            }
        }
        // A slower car in the target lane decides instead.
        let slower = decide_with(&[slow.clone(), car(30.0, 3.5, -3.0)]);
        assert!(slower.target_speed < alone.target_speed - 0.3, "{slower:?} {alone:?}");
    }

    /// Committed, the ego goes on past a car behind in the target lane
    /// that closes slowly, and gives the change up for one that would reach
    /// it within `ABORT_TTC_S`, steering back to its own lane.
    #[test]
    fn a_committed_change_is_given_up_for_a_car_closing_from_behind() {
        // 13 m behind (bumper to bumper 8.4 m), closing at 1 m/s: 8.4 s.
        let slow = decide_with(&[car(-13.0, 3.5, 1.0)]);
        assert_eq!(slow.maneuver, Maneuver::ChangeLeft, "{slow:?}");
        // The same gap closing at 7.7 m/s: 1.1 s.
        let fast = decide_with(&[car(-13.0, 3.5, 7.7)]);
        assert_eq!(fast.maneuver, Maneuver::KeepLane, "{fast:?}");
        assert_eq!(fast.reason, Reason::LeftLaneBlocked);
        assert!(fast.steer < 0.0, "back towards lane 0: {fast:?}");
    }
}
