//! The closed loop with real latency.
//!
//! The simulator steps at its physics rate (20 Hz) and renders the camera
//! frame at the ego's pose exactly as dataset-gen does (weather included).
//! Decisions are due every `period_s` (100 ms). A decision computed from the
//! state at sim time t takes effect at the first physics step at or after
//! t + L, where L is its measured wall-clock time (render + detect + LM;
//! `Latency::Measured`) or a fixed value; the previous command holds
//! meanwhile, and a decision that takes longer than the period delays the
//! next one (the agent is busy until t + L). So a slow model drives on
//! stale commands and decides less often. At 20 Hz physics any L under
//! 50 ms costs exactly one step.

use std::time::Instant;

use dataset_gen::camera::{self, CameraConfig, Weather};
use dataset_gen::schema::FrameRecord;
use dataset_gen::sim::{EgoCommand, Episode, Task};
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::agent::{Agent, Decision, Intervention, Observation, StageTimes};
use crate::error::{Error, Result};

/// How long a decision takes to act.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Latency {
    /// Its measured wall-clock time.
    Measured,
    /// This many seconds, whatever it took.
    Fixed(f64),
}

impl std::str::FromStr for Latency {
    type Err = String;
    /// `measured`, or a duration such as `400ms` or `0.4s`.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        if s == "measured" {
            return Ok(Self::Measured);
        }
        let (num, scale) = if let Some(n) = s.strip_suffix("ms") {
            (n, 1e-3)
        } else if let Some(n) = s.strip_suffix('s') {
            (n, 1.0)
        } else {
            return Err(format!(
                "latency `{s}`: expected `measured` or a duration such as 400ms"
            ));
        };
        match num.trim().parse::<f64>() {
            Ok(v) if v >= 0.0 && v.is_finite() => Ok(Self::Fixed(v * scale)),
            _ => Err(format!("latency `{s}`: expected a non-negative duration such as 400ms")),
        }
    }
}

impl std::fmt::Display for Latency {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Measured => f.write_str("measured"),
            Self::Fixed(s) => write!(f, "fixed {:.0} ms", s * 1e3),
        }
    }
}

/// One 10 Hz sample of the ego and its surroundings (ground truth), and the
/// decision in force.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sample {
    pub t: f64,
    pub s: f64,
    pub lane: usize,
    /// Offset from the lane centre [m].
    pub offset: f64,
    pub speed: f64,
    /// Longitudinal acceleration [m/s^2].
    pub accel: f64,
    pub lat_accel: f64,
    pub yaw_rate: f64,
    /// Bumper gap and closing speed to the nearest vehicle ahead in the ego's lane.
    pub lead_gap: Option<f64>,
    pub lead_closing: Option<f64>,
    /// Arc length and lane of the scenario's lead vehicle (the one to follow or pass).
    pub target_s: Option<f64>,
    pub target_lane: Option<usize>,
    pub task: Task,
    /// Whether moving into the task's next lane was possible for the expert
    /// (its own gap test on the truth): toward a ChangeLane target, or into
    /// the passing lane while an Overtake is still in its original lane.
    pub gap_available: bool,
    /// Whether the command in force (acting on the ego now) came from a
    /// lane-change decision.
    pub changing: bool,
}

/// One decision as timed.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct DecisionTimes {
    pub t: f64,
    pub render_ms: f64,
    #[serde(flatten)]
    pub stages: StageTimes,
    /// The latency the loop applied [ms].
    pub latency_ms: f64,
    pub intervention: Intervention,
}

/// How a collision happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CollisionKind {
    /// Into the back of a vehicle ahead in the lane.
    RearEnd,
    /// Hit from behind.
    FromBehind,
    /// Side on (a lane change or a cut-in).
    Side,
}

/// Everything a driven episode leaves, enough to compute every metric.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeLog {
    pub samples: Vec<Sample>,
    pub decisions: Vec<DecisionTimes>,
    pub collision: Option<CollisionKind>,
    pub off_road: bool,
    /// Simulated time driven [s].
    pub duration_s: f64,
    /// Time between samples [s]: the decision period rounded to whole physics steps.
    pub sample_dt: f64,
    pub ego_length: f64,
    pub target_length: f64,
    /// The ego's set (cruise) speed [m/s], fixed for the episode; 0 in logs
    /// saved before it existed.
    #[serde(default)]
    pub set_speed: f64,
}

/// When decisions are made and when what they decide (`C`: the command, and
/// whatever travels with it) acts (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct Schedule<C> {
    period: f64,
    next_due: f64,
    busy_until: f64,
    pending: Option<(f64, C)>,
    current: C,
}

const EPS: f64 = 1e-9;

impl<C: Copy> Schedule<C> {
    pub fn new(period: f64, initial: C) -> Self {
        Self {
            period,
            next_due: 0.0,
            busy_until: 0.0,
            pending: None,
            current: initial,
        }
    }

    /// Whether a decision starts at time `t`: one is due and the agent is free.
    pub fn due(&self, t: f64) -> bool {
        t + EPS >= self.next_due && t + EPS >= self.busy_until
    }

    /// A decision made at `t` that took `latency` [s]: it acts from `t + latency`.
    pub fn decided(&mut self, t: f64, latency: f64, cmd: C) {
        // The previous decision has landed by now (the agent was free).
        self.command(t);
        self.pending = Some((t + latency, cmd));
        self.busy_until = t + latency;
        while self.next_due <= t + EPS {
            self.next_due += self.period;
        }
    }

    /// The command in force for the physics step starting at `t`.
    pub fn command(&mut self, t: f64) -> C {
        if let Some((at, c)) = self.pending {
            if t + EPS >= at {
                self.current = c;
                self.pending = None;
            }
        }
        self.current
    }
}

/// What the loop calls at each decision (for pictures).
pub type OnDecision<'a> = &'a mut dyn FnMut(Option<&RgbImage>, &FrameRecord, &Decision);

/// The loop's settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LoopConfig {
    pub latency: Latency,
    pub period_s: f64,
    pub duration_s: f64,
}

/// Drives `ep` with `agent` for `cfg.duration_s` (or until a collision, the
/// ego leaving the road or the road's end), rendering with `cam` under `weather`.
pub fn drive(
    ep: &mut Episode,
    agent: &mut Agent,
    cam: &CameraConfig,
    weather: Weather,
    render_seed: u64,
    cfg: &LoopConfig,
    mut on_decision: Option<OnDecision>,
) -> Result<EpisodeLog> {
    agent.reset();
    agent.set_vehicle(&ep.world.cfg.ego);
    let dt = ep.world.cfg.dt();
    let period_steps = ((cfg.period_s / dt).round() as usize).max(1);
    let total = (cfg.duration_s / dt).round() as usize;
    let params = dataset_gen::sim::ExpertParams::new(&ep.world.cfg.ego);
    // The command in force, and whether its maneuver is a lane change.
    let mut schedule = Schedule::new(
        cfg.period_s,
        (
            EgoCommand {
                target_speed: ep.world.ego().state.v,
                steer: 0.0,
            },
            false,
        ),
    );
    let mut log = EpisodeLog {
        samples: Vec::new(),
        decisions: Vec::new(),
        collision: None,
        off_road: false,
        duration_s: 0.0,
        sample_dt: period_steps as f64 * dt,
        ego_length: ep.world.ego().params.length,
        target_length: ep
            .lead_id
            .and_then(|id| ep.world.agent(id))
            .map_or(0.0, |a| a.params.length),
        set_speed: ep.set_speed,
    };
    for k in 0..total {
        let t = k as f64 * dt;
        if schedule.due(t) {
            // The state as a record, with the expert's decision on the truth
            // (the label a DAgger round learns from; the agent never reads it).
            let (rec, _) = ep.expert_decision();
            let t0 = Instant::now();
            let image = agent.method.uses_camera().then(|| {
                camera::render(
                    &ep.world,
                    cam,
                    weather,
                    bevpilot_core::seeds::derive(render_seed, &[k as u64]),
                )
            });
            let render_ms = t0.elapsed().as_secs_f64() * 1e3;
            let obs = Observation {
                t,
                image: image.as_ref(),
                ego: &rec.ego,
                road: &ep.world.road,
                road_info: &rec.road,
                task: rec.task,
                truth: &rec.objects,
            };
            let d = agent.act(&obs)?;
            let measured = (render_ms + d.times.total_ms) / 1e3;
            let latency = match cfg.latency {
                Latency::Measured => measured,
                Latency::Fixed(l) => l,
            };
            let changing = d.maneuver.is_lane_change();
            schedule.decided(t, latency, (d.command, changing));
            log.decisions.push(DecisionTimes {
                t,
                render_ms,
                stages: d.times,
                latency_ms: latency * 1e3,
                intervention: d.intervention,
            });
            if let Some(f) = on_decision.as_mut() {
                f(image.as_ref(), &rec, &d);
            }
        }
        let (command, changing) = schedule.command(t);
        if k % period_steps == 0 {
            log.samples.push(sample(ep, t, changing, &params));
        }
        let ev = ep.world.step(command);
        log.duration_s = t + dt;
        if let Some(id) = ev.collision {
            log.collision = Some(collision_kind(ep, id));
            break;
        }
        if ev.off_road {
            log.off_road = true;
            break;
        }
        if ep.world.ego().frenet.s > ep.world.road.length() - 100.0 {
            break;
        }
    }
    if log.samples.is_empty() {
        return Err(Error::Invalid("the episode ended before its first sample".into()));
    }
    Ok(log)
}

fn sample(ep: &Episode, t: f64, changing: bool, params: &dataset_gen::sim::ExpertParams) -> Sample {
    let w = &ep.world;
    let e = w.ego();
    let lane = e.lane(&w.road);
    let yaw_rate = e.state.v * e.state.delta.tan() / e.params.wheelbase;
    let lead = w.leader_in(0, lane);
    let target = ep.lead_id.and_then(|id| w.agent(id));
    // The lane the task moves into next: toward a change's target, or the
    // passing lane (left if there is one) while in the lane to return to.
    let lanes = w.road.lanes;
    let next = match ep.task {
        Task::ChangeLane { to } if to != lane => Some(if to > lane { lane + 1 } else { lane - 1 }),
        Task::Overtake { back_to } if back_to == lane => {
            if lane + 1 < lanes {
                Some(lane + 1)
            } else {
                lane.checked_sub(1)
            }
        }
        _ => None,
    };
    let gap_available =
        next.is_some_and(|n| dataset_gen::sim::expert::gap_available(params, &ep.snapshot().observation(), n));
    Sample {
        t,
        s: e.frenet.s,
        lane,
        offset: e.frenet.d - w.road.lane_center(lane),
        speed: e.state.v,
        accel: e.state.a,
        lat_accel: e.state.v * yaw_rate,
        yaw_rate,
        lead_gap: lead.map(|(_, g)| g),
        lead_closing: lead.map(|(j, _)| e.state.v - w.agents[j].state.v),
        target_s: target.map(|a| a.frenet.s),
        target_lane: target.map(|a| a.lane(&w.road)),
        task: ep.task,
        gap_available,
        changing,
    }
}

fn collision_kind(ep: &Episode, id: u32) -> CollisionKind {
    let w = &ep.world;
    let e = w.ego();
    let Some(o) = w.agent(id) else {
        return CollisionKind::Side;
    };
    let lateral = (o.frenet.d - e.frenet.d).abs();
    let overlapping = lateral < 0.5 * (o.params.width + e.params.width) * 0.7;
    match (o.frenet.s > e.frenet.s, overlapping) {
        (true, true) => CollisionKind::RearEnd,
        (false, true) => CollisionKind::FromBehind,
        _ => CollisionKind::Side,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The schedule with a fixed 400 ms delay at 20 Hz physics: a decision
    /// at t acts 8 physics steps later, and the next waits until it does.
    #[test]
    fn a_fixed_400ms_latency_applies_the_command_8_physics_steps_later() {
        let dt = 0.05;
        let cmd = |v: f64| EgoCommand {
            target_speed: v,
            steer: 0.0,
        };
        let mut s = Schedule::new(0.1, cmd(0.0));
        let mut applied = Vec::new();
        let mut decided_at = Vec::new();
        for k in 0..40 {
            let t = k as f64 * dt;
            if s.due(t) {
                decided_at.push(k);
                s.decided(t, 0.4, cmd(100.0 + k as f64));
            }
            applied.push(s.command(t).target_speed);
        }
        // Decisions at steps 0, 8, 16, ...: one every 0.4 s (2.5 Hz), not every 0.1 s.
        assert_eq!(decided_at, vec![0, 8, 16, 24, 32]);
        // The step-0 decision acts from step 8; steps 0-7 keep the initial command.
        assert!(applied[..8].iter().all(|&v| v == 0.0));
        assert_eq!(applied[8], 100.0); // the command decided at step 0
        assert_eq!(applied[15], 100.0);
        assert_eq!(applied[16], 108.0);
        // Measured latencies under a physics step cost exactly one step.
        let mut s = Schedule::new(0.1, cmd(-1.0));
        assert!(s.due(0.0));
        s.decided(0.0, 0.003, cmd(5.0));
        assert_eq!(s.command(0.0).target_speed, -1.0);
        assert_eq!(s.command(dt).target_speed, 5.0);
        assert!(!s.due(dt) && s.due(2.0 * dt));
    }

    #[test]
    fn latencies_parse() {
        assert_eq!("measured".parse::<Latency>().unwrap(), Latency::Measured);
        assert_eq!("400ms".parse::<Latency>().unwrap(), Latency::Fixed(0.4));
        assert_eq!("0.25s".parse::<Latency>().unwrap(), Latency::Fixed(0.25));
        assert!("fast".parse::<Latency>().is_err() && "-3ms".parse::<Latency>().is_err());
    }
}
