//! The expert ego autopilot: executes a task instruction and explains itself with
//! a maneuver and a reason code.

use serde::{Deserialize, Serialize};

use super::idm::Idm;
use super::scenario::{EgoConfig, Task};
use super::world::{EgoCommand, World};

/// What the ego is doing this decision (the first control token).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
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
            Self::LeadBraking => "lead vehicle is braking",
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
            Self::LaneChangeComplete => "lane change complete",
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
    pub fn command(&self) -> EgoCommand {
        EgoCommand {
            target_speed: self.target_speed,
            steer: self.steer,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Phase {
    /// Drive in lane (approach the vehicle to pass, or wait for a gap).
    Lane,
    /// Lane change under way (to the left when `left`).
    Changing { left: bool, back: bool },
    /// In the passing lane, overtaking vehicle `id`; `left` is the side taken.
    Passing { id: u32, left: bool },
    /// The task is done; keep the lane.
    Done,
}

/// The expert's memory across decisions.
#[derive(Debug, Clone)]
pub struct Expert {
    cfg: EgoConfig,
    pub idm: Idm,
    task: Option<Task>,
    phase: Phase,
    overtaken: Option<u32>,
}

/// Maneuver and reason of a lane change under way (`back`: returning after a pass).
fn changing(left: bool, back: bool) -> (Maneuver, Reason) {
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

/// Deceleration below which the expert reports an emergency [m/s^2].
const EMERGENCY_DECEL: f64 = 4.5;
/// Lead deceleration that counts as braking [m/s^2].
const LEAD_BRAKING: f64 = 1.5;
/// Look-ahead for a lead vehicle that matters [m].
const LEAD_RANGE: f64 = 80.0;

impl Expert {
    pub fn new(cfg: &EgoConfig, desired_speed: f64) -> Self {
        let idm = Idm {
            v0: desired_speed,
            a: cfg.accel_mps2,
            b: cfg.comfort_decel_mps2,
            t: cfg.time_headway_s,
            s0: cfg.jam_distance_m,
            delta: 4.0,
        };
        Self {
            cfg: cfg.clone(),
            idm,
            task: None,
            phase: Phase::Lane,
            overtaken: None,
        }
    }

    /// Decides the next control for the ego of `world` under `task`, and steers
    /// the world's ego lane-change state accordingly.
    pub fn decide(&mut self, world: &mut World, task: Task) -> ExpertControl {
        if self.task != Some(task) {
            self.task = Some(task);
            // A new instruction starts from the lane the ego is in (or heading to).
            if !matches!(self.phase, Phase::Changing { .. }) {
                self.phase = Phase::Lane;
            }
            self.overtaken = None;
        }
        let (mut maneuver, mut reason) = self.plan(world, task);
        let mut accel = world.idm_accel(0, world.leader(0));
        if accel < -EMERGENCY_DECEL {
            maneuver = Maneuver::Brake;
            reason = Reason::EmergencyBraking;
        }
        let ego = world.ego();
        let p = ego.params;
        accel = accel.clamp(-p.max_decel, p.max_accel);
        let target_speed = (ego.state.v + accel * self.cfg.speed_tau_s).clamp(0.0, self.cfg.max_speed_mps);
        let (d_des, rate) = world.lateral_target(0);
        let delta = super::lateral::steer(&world.road, &ego.state, &p, ego.frenet.s, ego.frenet.d, d_des, rate);
        let steer = (delta / p.max_steer).clamp(-1.0, 1.0);
        let applied = (target_speed - ego.state.v) / self.cfg.speed_tau_s;
        ExpertControl {
            target_speed,
            steer,
            throttle: (applied / p.max_accel).clamp(0.0, 1.0),
            brake: (-applied / p.max_decel).clamp(0.0, 1.0),
            maneuver,
            reason,
        }
    }

    /// Why the longitudinal behaviour is what it is when just driving in lane.
    fn lane_reason(&self, world: &World, following: bool) -> Reason {
        match world.leader(0) {
            Some((j, g)) if g < LEAD_RANGE => {
                let lead = &world.agents[j];
                if lead.state.a < -LEAD_BRAKING {
                    Reason::LeadBraking
                } else if following {
                    Reason::FollowingLead
                } else if lead.state.v < self.idm.v0 - 1.0 {
                    Reason::LeadSlower
                } else {
                    Reason::KeepingDistance
                }
            }
            _ if following => Reason::NoLead,
            _ => Reason::ClearRoad,
        }
    }

    fn plan(&mut self, world: &mut World, task: Task) -> (Maneuver, Reason) {
        let road_lanes = world.road.lanes;
        let ego = world.ego();
        let lane = ego.lane(&world.road);
        // An ongoing lane change runs to its end.
        if let Phase::Changing { left, back } = self.phase {
            if world.ego().lane_change.is_some() {
                return changing(left, back);
            }
            self.phase = match (task, back, self.overtaken) {
                (Task::Overtake, false, Some(id)) => Phase::Passing { id, left },
                _ => Phase::Done,
            };
            let reason = if task == Task::Overtake && back {
                Reason::OvertakeComplete
            } else {
                Reason::LaneChangeComplete
            };
            if self.phase == Phase::Done {
                return (Maneuver::KeepLane, reason);
            }
        }
        match task {
            Task::KeepLane => (Maneuver::KeepLane, self.lane_reason(world, false)),
            Task::Follow => (Maneuver::Follow, self.lane_reason(world, true)),
            Task::ChangeLeft | Task::ChangeRight => {
                if self.phase == Phase::Done {
                    return (Maneuver::KeepLane, self.lane_reason(world, false));
                }
                let left = task == Task::ChangeLeft;
                let target = if left { lane + 1 } else { lane.wrapping_sub(1) };
                if target >= road_lanes {
                    let r = if left { Reason::NoLeftLane } else { Reason::NoRightLane };
                    return (Maneuver::KeepLane, r);
                }
                self.try_change(world, target, left, false)
            }
            Task::Overtake => self.overtake(world, lane),
        }
    }

    /// Starts a lane change into `target` if it is safe; otherwise keeps the lane.
    fn try_change(&mut self, world: &mut World, target: usize, left: bool, back: bool) -> (Maneuver, Reason) {
        if self.gap_safe(world, target) {
            world.start_lane_change(0, target, self.cfg.lane_change_s);
            self.phase = Phase::Changing { left, back };
            changing(left, back)
        } else {
            let r = if left {
                Reason::LeftLaneBlocked
            } else {
                Reason::RightLaneBlocked
            };
            (Maneuver::KeepLane, r)
        }
    }

    fn overtake(&mut self, world: &mut World, lane: usize) -> (Maneuver, Reason) {
        match self.phase {
            Phase::Done => (Maneuver::KeepLane, self.lane_reason(world, false)),
            Phase::Passing { id, left } => {
                let ego = world.ego();
                let Some(slow) = world.agent(id) else {
                    self.phase = Phase::Done;
                    return (Maneuver::KeepLane, Reason::OvertakeComplete);
                };
                // Return once the passed vehicle is well behind.
                let clearance = (0.6 * ego.state.v).max(10.0);
                if super::world::gap(slow, ego) > clearance {
                    let back = if left { lane.wrapping_sub(1) } else { lane + 1 };
                    if back < world.road.lanes {
                        return self.try_change(world, back, !left, true);
                    }
                }
                (Maneuver::KeepLane, Reason::Passing)
            }
            Phase::Lane | Phase::Changing { .. } => {
                let Some((j, g)) = world.leader_in(0, lane) else {
                    return (Maneuver::Follow, Reason::NoLead);
                };
                let lead = &world.agents[j];
                let (id, slow) = (lead.id, lead.state.v < self.idm.v0 - 1.5);
                if g > LEAD_RANGE || !slow {
                    return (Maneuver::Follow, self.lane_reason(world, true));
                }
                self.overtaken = Some(id);
                let left_lane = lane + 1;
                if left_lane < world.road.lanes {
                    return match self.try_change(world, left_lane, true, false) {
                        (Maneuver::KeepLane, r) => (Maneuver::Follow, r),
                        m => m,
                    };
                }
                match self.try_change(world, lane.wrapping_sub(1), false, false) {
                    (Maneuver::KeepLane, _) if lane == 0 => (Maneuver::Follow, Reason::NoLeftLane),
                    (Maneuver::KeepLane, r) => (Maneuver::Follow, r),
                    m => m,
                }
            }
        }
    }

    /// Whether the ego can move into `lane` now: enough room ahead and behind,
    /// and neither the ego nor the new follower would have to brake hard.
    fn gap_safe(&self, world: &World, lane: usize) -> bool {
        if lane >= world.road.lanes {
            return false;
        }
        let ego = world.ego();
        let v = ego.state.v;
        let ahead_ok = world.leader_in(0, lane).is_none_or(|(j, g)| {
            let lead_v = world.agents[j].state.v;
            g > (0.6 * v).max(10.0) && self.idm.accel(v, Some((g, lead_v))) > -2.0
        });
        let behind_ok = world.follower_in(0, lane).is_none_or(|(f, g)| {
            let fol = &world.agents[f];
            g > (0.5 * fol.state.v).max(8.0) && fol.idm.accel(fol.state.v, Some((g, v))) > -2.0
        });
        ahead_ok && behind_ok
    }
}
