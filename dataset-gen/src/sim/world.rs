//! The traffic world: road, vehicles, IDM/MOBIL traffic, a scripted lead and
//! contact events. The ego (agent 0) is driven from outside through
//! [`EgoCommand`].

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::idm::{Idm, LaneChangeCase, Mobil};
use super::lateral::{self, LaneChange};
use super::physics::Contacts;
use super::road::{Frenet, Road};
use super::scenario::{Density, ScenarioConfig};
use super::vehicle::{VehicleParams, VehicleState};

/// How a non-ego vehicle decides its acceleration.
#[derive(Debug, Clone, PartialEq)]
pub enum Driver {
    /// Driven from outside (the ego).
    External,
    /// IDM + MOBIL traffic.
    Traffic { mobil: Mobil },
    /// A lead that follows a speed script and never changes lanes.
    Scripted(SpeedScript),
}

/// Piecewise lead behaviour: cruise at a speed, or brake hard for a while.
#[derive(Debug, Clone, PartialEq)]
pub struct SpeedScript {
    /// `(start time [s], event)`, sorted by time.
    pub events: Vec<(f64, LeadEvent)>,
    /// Acceleration used to reach a new cruise speed [m/s^2].
    pub accel: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum LeadEvent {
    /// Cruise at this speed [m/s].
    Cruise(f64),
    /// Brake at this deceleration [m/s^2, positive] for this long [s], then
    /// return to the previous cruise speed.
    HardBrake { decel: f64, duration: f64 },
}

impl SpeedScript {
    /// Scripted acceleration [m/s^2] at time `t` and speed `v`.
    pub fn accel(&self, t: f64, v: f64) -> f64 {
        let mut cruise = v;
        for &(t0, ev) in self.events.iter().take_while(|(t0, _)| *t0 <= t) {
            match ev {
                LeadEvent::Cruise(c) => cruise = c,
                LeadEvent::HardBrake { decel, duration } if t < t0 + duration => return -decel,
                LeadEvent::HardBrake { .. } => {}
            }
        }
        // Proportional speed control with a 1 s time constant, capped at `accel`.
        (cruise - v).clamp(-self.accel, self.accel)
    }

    /// Whether a hard brake is under way at `t`.
    pub fn braking(&self, t: f64) -> bool {
        self.events
            .iter()
            .any(|&(t0, ev)| matches!(ev, LeadEvent::HardBrake { duration, .. } if t >= t0 && t < t0 + duration))
    }
}

/// One vehicle in the world.
#[derive(Debug, Clone)]
pub struct Agent {
    /// Stable id within the episode (the ego is 0).
    pub id: u32,
    pub params: VehicleParams,
    pub state: VehicleState,
    pub frenet: Frenet,
    pub idm: Idm,
    pub driver: Driver,
    /// Lane it drives in, or is changing into.
    pub target_lane: usize,
    pub lane_change: Option<LaneChange>,
    /// Earliest time of the next lane change [s].
    pub next_change_t: f64,
    slot: usize,
}

impl Agent {
    /// Whether this vehicle occupies `lane`: its body overlaps the lane by more
    /// than 0.3 m, or it is changing into it.
    pub fn occupies(&self, road: &Road, lane: usize) -> bool {
        road.occupies(self.frenet.d, self.params.width, lane) || self.target_lane == lane
    }

    pub fn lane(&self, road: &Road) -> usize {
        road.lane_of(self.frenet.d)
    }
}

/// The ego's control input for the next physics steps.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct EgoCommand {
    /// Target speed [m/s]; a = (target - v) / tau.
    pub target_speed: f64,
    /// Normalized steering in [-1, 1] (1 = max front-wheel angle, to the left).
    pub steer: f64,
}

/// What happened to the ego in one step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Events {
    /// Id of a vehicle the ego touched.
    pub collision: Option<u32>,
    pub off_road: bool,
}

/// The simulated world of one episode.
pub struct World {
    pub cfg: ScenarioConfig,
    pub road: Road,
    pub agents: Vec<Agent>,
    /// Simulation time [s].
    pub t: f64,
    pub density: Density,
    contacts: Contacts,
    rng: ChaCha8Rng,
    next_id: u32,
    /// Number of traffic-traffic collisions (the vehicles are removed).
    pub traffic_collisions: usize,
}

/// Bumper-to-bumper gap [m] from `a` forward to `b`.
pub fn gap(a: &Agent, b: &Agent) -> f64 {
    b.frenet.s - a.frenet.s - 0.5 * (a.params.length + b.params.length)
}

impl World {
    /// An empty world on `road` with only the ego at `(s, lane)` and speed `v`.
    pub fn new(
        cfg: ScenarioConfig,
        road: Road,
        density: Density,
        seed: u64,
        ego: (f64, usize, f64),
        ego_idm: Idm,
    ) -> Self {
        let mut w = Self {
            cfg,
            road,
            agents: Vec::new(),
            t: 0.0,
            density,
            contacts: Contacts::new(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            next_id: 0,
            traffic_collisions: 0,
        };
        w.spawn(VehicleParams::ego(), ego.0, ego.1, ego.2, ego_idm, Driver::External);
        w
    }

    pub fn rng(&mut self) -> &mut ChaCha8Rng {
        &mut self.rng
    }

    pub fn ego(&self) -> &Agent {
        &self.agents[0]
    }

    pub fn ego_mut(&mut self) -> &mut Agent {
        &mut self.agents[0]
    }

    pub fn agent(&self, id: u32) -> Option<&Agent> {
        self.agents.iter().find(|a| a.id == id)
    }

    /// Adds a vehicle at arc length `s` in the centre of `lane`, aligned with the road.
    pub fn spawn(&mut self, params: VehicleParams, s: f64, lane: usize, v: f64, idm: Idm, driver: Driver) -> u32 {
        let d = self.road.lane_center(lane);
        let (x, y, psi) = self.road.to_world(s, d);
        let frenet = self.road.to_frenet(x, y, 0);
        let slot = self.contacts.add(params.length, params.width);
        let id = self.next_id;
        self.next_id += 1;
        self.agents.push(Agent {
            id,
            params,
            state: VehicleState {
                x,
                y,
                psi,
                v,
                a: 0.0,
                delta: 0.0,
            },
            frenet,
            idm,
            driver,
            target_lane: lane,
            lane_change: None,
            next_change_t: 0.0,
            slot,
        });
        id
    }

    /// Nearest vehicle ahead of agent `i` occupying `lane`: `(index, gap)`.
    pub fn leader_in(&self, i: usize, lane: usize) -> Option<(usize, f64)> {
        self.neighbour(i, lane, true)
    }

    /// Nearest vehicle behind agent `i` occupying `lane`: `(index, gap)`.
    pub fn follower_in(&self, i: usize, lane: usize) -> Option<(usize, f64)> {
        self.neighbour(i, lane, false)
    }

    fn neighbour(&self, i: usize, lane: usize, ahead: bool) -> Option<(usize, f64)> {
        let me = &self.agents[i];
        self.agents
            .iter()
            .enumerate()
            .filter(|&(j, o)| j != i && o.occupies(&self.road, lane))
            .filter(|(_, o)| {
                if ahead {
                    o.frenet.s >= me.frenet.s
                } else {
                    o.frenet.s < me.frenet.s
                }
            })
            .map(|(j, o)| (j, if ahead { gap(me, o) } else { gap(o, me) }))
            .min_by(|a, b| a.1.total_cmp(&b.1))
    }

    /// The leader that constrains agent `i`: the nearest ahead in its lane or in
    /// the lane it is changing into.
    pub fn leader(&self, i: usize) -> Option<(usize, f64)> {
        let me = &self.agents[i];
        let current = me.lane(&self.road);
        let a = self.leader_in(i, current);
        let b = if me.target_lane != current {
            self.leader_in(i, me.target_lane)
        } else {
            None
        };
        match (a, b) {
            (Some(a), Some(b)) => Some(if a.1 <= b.1 { a } else { b }),
            (a, b) => a.or(b),
        }
    }

    /// IDM acceleration of agent `i` behind leader `lead` (index, gap).
    pub fn idm_accel(&self, i: usize, lead: Option<(usize, f64)>) -> f64 {
        let me = &self.agents[i];
        me.idm.accel(me.state.v, lead.map(|(j, g)| (g, self.agents[j].state.v)))
    }

    /// MOBIL accelerations for agent `i` moving into `lane`.
    pub fn lane_change_case(&self, i: usize, lane: usize) -> LaneChangeCase {
        let me = &self.agents[i];
        let current = me.lane(&self.road);
        let self_now = self.idm_accel(i, self.leader_in(i, current));
        let new_lead = self.leader_in(i, lane);
        let self_after = self.idm_accel(i, new_lead);
        let (new_follower_now, new_follower_after) = match self.follower_in(i, lane) {
            Some((f, g)) => {
                let after = self.agents[f].idm.accel(self.agents[f].state.v, Some((g, me.state.v)));
                (
                    self.idm_accel(f, new_lead.map(|(j, _)| (j, gap(&self.agents[f], &self.agents[j])))),
                    after,
                )
            }
            None => (0.0, 0.0),
        };
        let (old_follower_now, old_follower_after) = match self.follower_in(i, current) {
            Some((f, g)) => {
                let now = self.agents[f].idm.accel(self.agents[f].state.v, Some((g, me.state.v)));
                let after_lead = self
                    .leader_in(i, current)
                    .map(|(j, _)| (j, gap(&self.agents[f], &self.agents[j])));
                (now, self.idm_accel(f, after_lead))
            }
            None => (0.0, 0.0),
        };
        LaneChangeCase {
            self_now,
            self_after,
            new_follower_now,
            new_follower_after,
            old_follower_now,
            old_follower_after,
        }
    }

    /// Starts a lane change of agent `i` into `lane` lasting `duration` [s].
    pub fn start_lane_change(&mut self, i: usize, lane: usize, duration: f64) {
        let to_d = self.road.lane_center(lane);
        let a = &mut self.agents[i];
        a.lane_change = Some(LaneChange {
            from_d: a.frenet.d,
            to_d,
            t0: self.t,
            duration,
            to_lane: lane,
        });
        a.target_lane = lane;
    }

    /// Desired lateral offset and rate of agent `i` now.
    pub fn lateral_target(&self, i: usize) -> (f64, f64) {
        let a = &self.agents[i];
        match a.lane_change {
            Some(lc) => lc.at(self.t),
            None => (self.road.lane_center(a.target_lane), 0.0),
        }
    }

    fn traffic_control(&mut self, i: usize, decide: bool) -> (f64, f64) {
        let lead = self.leader(i);
        let mut accel = self.idm_accel(i, lead);
        if let Driver::Scripted(script) = &self.agents[i].driver {
            accel = accel.min(script.accel(self.t, self.agents[i].state.v));
        }
        if decide {
            self.consider_lane_change(i);
        }
        let (d_des, rate) = self.lateral_target(i);
        let a = &self.agents[i];
        let delta = lateral::steer(&self.road, &a.state, &a.params, a.frenet.s, a.frenet.d, d_des, rate);
        (accel, delta)
    }

    fn consider_lane_change(&mut self, i: usize) {
        let a = &self.agents[i];
        let Driver::Traffic { mobil } = a.driver else {
            return;
        };
        if a.lane_change.is_some() || self.t < a.next_change_t {
            return;
        }
        let current = a.lane(&self.road);
        let mut best: Option<(usize, f64)> = None;
        for lane in [current.wrapping_sub(1), current + 1] {
            if lane >= self.road.lanes {
                continue;
            }
            let case = self.lane_change_case(i, lane);
            let clear = self.leader_in(i, lane).is_none_or(|(_, g)| g > 3.0)
                && self.follower_in(i, lane).is_none_or(|(_, g)| g > 3.0);
            if clear && mobil.should_change(&case) && best.is_none_or(|(_, gain)| case.self_after > gain) {
                best = Some((lane, case.self_after));
            }
        }
        if let Some((lane, _)) = best {
            let [lo, hi] = self.cfg.traffic.lane_change_s;
            let duration = if hi > lo { self.rng.random_range(lo..hi) } else { lo };
            self.start_lane_change(i, lane, duration);
            self.agents[i].next_change_t = self.t + duration + self.cfg.traffic.lane_change_cooldown_s;
        }
    }

    /// Advances one physics step with the ego command held.
    pub fn step(&mut self, ego: EgoCommand) -> Events {
        let dt = self.cfg.dt();
        let step_index = (self.t / dt).round() as u64;
        // Traffic re-plans lane changes once per second, staggered by id.
        let hz = self.cfg.physics_hz as u64;
        let controls: Vec<(f64, f64)> = (0..self.agents.len())
            .map(|i| {
                if i == 0 {
                    let e = &self.agents[0];
                    let accel = (ego.target_speed - e.state.v) / self.cfg.ego.speed_tau_s;
                    (accel, ego.steer.clamp(-1.0, 1.0) * e.params.max_steer)
                } else {
                    let decide = (step_index + self.agents[i].id as u64).is_multiple_of(hz);
                    self.traffic_control(i, decide)
                }
            })
            .collect();
        for (i, (accel, delta)) in controls.into_iter().enumerate() {
            let a = &mut self.agents[i];
            a.state.step(&a.params, accel, delta, dt);
            a.frenet = self.road.to_frenet(a.state.x, a.state.y, a.frenet.segment);
            if a.driver == Driver::External {
                // Driven from outside: the lane it is in is the only one it claims.
                a.target_lane = self.road.lane_of(a.frenet.d);
            }
        }
        self.t += dt;
        self.finish_lane_changes();
        let events = self.detect_events();
        self.recycle_traffic();
        events
    }

    fn finish_lane_changes(&mut self) {
        let t = self.t;
        for a in &mut self.agents {
            if a.lane_change.is_some_and(|lc| lc.finished(t)) {
                a.lane_change = None;
            }
        }
    }

    fn detect_events(&mut self) -> Events {
        for a in &self.agents {
            self.contacts.set_pose(a.slot, a.state.x, a.state.y, a.state.psi);
        }
        let slot_to_index = |slot: usize, agents: &[Agent]| agents.iter().position(|a| a.slot == slot);
        let mut events = Events {
            collision: None,
            off_road: !self.road.on_road(self.ego().frenet.d),
        };
        let mut wrecked = Vec::new();
        for (p, q) in self.contacts.detect() {
            let (Some(i), Some(j)) = (slot_to_index(p, &self.agents), slot_to_index(q, &self.agents)) else {
                continue;
            };
            if i == 0 || j == 0 {
                events.collision = Some(self.agents[if i == 0 { j } else { i }].id);
            } else {
                self.traffic_collisions += 1;
                wrecked.extend([i, j]);
            }
        }
        // Crashed traffic is towed away: parked far off the road, where recycling
        // finds it outside the window and puts it back into traffic.
        for i in wrecked {
            let a = &mut self.agents[i];
            a.state = VehicleState {
                x: 1e6 + 20.0 * i as f64,
                y: 1e6,
                ..VehicleState::default()
            };
            a.frenet.s = -1e9;
            a.lane_change = None;
        }
        events
    }

    /// Moves traffic that left the window around the ego back into it.
    fn recycle_traffic(&mut self) {
        let ego_s = self.ego().frenet.s;
        let ego_v = self.ego().state.v;
        let [behind, ahead] = self.cfg.traffic.window_m;
        for i in 1..self.agents.len() {
            if !matches!(self.agents[i].driver, Driver::Traffic { .. }) {
                continue;
            }
            let s = self.agents[i].frenet.s;
            let (new_s, v) = if s < ego_s - behind {
                (
                    ego_s + ahead - self.rng.random_range(0.0..50.0),
                    0.85 * self.agents[i].idm.v0,
                )
            } else if s > ego_s + ahead || s > self.road.length() - 20.0 {
                (
                    ego_s - behind + self.rng.random_range(0.0..30.0),
                    self.agents[i].idm.v0.min(ego_v + 2.0),
                )
            } else {
                continue;
            };
            let lane = self.rng.random_range(0..self.road.lanes);
            if new_s < 0.0 || new_s > self.road.length() - 20.0 || !self.lane_free(lane, new_s, 30.0) {
                continue;
            }
            self.place(i, new_s, lane, v);
        }
    }

    /// Whether no vehicle occupying `lane` is within `margin` [m] of `s`.
    pub fn lane_free(&self, lane: usize, s: f64, margin: f64) -> bool {
        self.agents
            .iter()
            .all(|o| !o.occupies(&self.road, lane) || (o.frenet.s - s).abs() > margin)
    }

    fn place(&mut self, i: usize, s: f64, lane: usize, v: f64) {
        let d = self.road.lane_center(lane);
        let (x, y, psi) = self.road.to_world(s, d);
        let hint = self.agents[0].frenet.segment;
        let a = &mut self.agents[i];
        a.state = VehicleState {
            x,
            y,
            psi,
            v,
            a: 0.0,
            delta: 0.0,
        };
        a.frenet = self.road.to_frenet(x, y, hint);
        a.target_lane = lane;
        a.lane_change = None;
    }
}
