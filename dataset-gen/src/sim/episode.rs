//! Building one episode from a seed (road, ego, lead, traffic, task schedule) and
//! running it at the decision rate.

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::expert::{decide, ExpertControl, ExpertParams, Maneuver, Reason};
use super::idm::{Idm, Mobil};
use super::road::Road;
use super::scenario::{Density, ScenarioConfig, ScenarioKind, Task, TaskKind};
use super::vehicle::VehicleParams;
use super::world::{Driver, EgoCommand, Events, LeadEvent, SpeedScript, World};
use crate::camera::{View, Weather};
use crate::labels::{label_objects, FilterMode};
use crate::math::{round4, wrap_deg};
use crate::schema::{image_name, EgoState, FrameRecord, RoadInfo};

/// Which episode to build.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeSpec {
    /// Global episode index within its dataset.
    pub index: u64,
    /// Seed of everything random in the episode.
    pub seed: u64,
    pub kind: ScenarioKind,
    pub density: Density,
}

/// How an episode ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
pub struct Outcome {
    pub decisions: usize,
    /// Id of the vehicle the ego hit, if it did.
    pub collision: Option<u32>,
    pub off_road: bool,
    /// The ego reached the end of the road before the episode's time ran out.
    pub road_end: bool,
}

impl Outcome {
    pub fn failed(&self) -> bool {
        self.collision.is_some() || self.off_road
    }
}

/// A running episode.
pub struct Episode {
    pub spec: EpisodeSpec,
    pub world: World,
    pub expert: ExpertParams,
    /// The ego's set (cruise) speed, drawn per episode [m/s].
    pub set_speed: f64,
    /// What the ego perceives: the camera's view and which vehicles count as in it.
    pub view: View,
    pub filter: FilterMode,
    /// `(start time [s], task)`, sorted by time; resolved into `task` when due.
    pub schedule: Vec<(f64, TaskKind)>,
    /// The instruction in force.
    pub task: Task,
    /// Schedule entries already resolved.
    started: usize,
    /// Id of the scenario's lead vehicle, if any.
    pub lead_id: Option<u32>,
    pub outcome: Outcome,
}

/// Deceleration [m/s^2] the vehicle behind a slow-started ego may need to
/// stay behind it (well under every vehicle's limit).
pub const SLOW_START_FOLLOWER_DECEL_MPS2: f64 = 3.0;
/// Bumper gap [m] that vehicle keeps when it has braked to the ego's speed.
pub const SLOW_START_FOLLOWER_MARGIN_M: f64 = 5.0;

fn uniform(rng: &mut impl Rng, r: [f64; 2]) -> f64 {
    if r[1] > r[0] {
        rng.random_range(r[0]..r[1])
    } else {
        r[0]
    }
}

/// A saturated random colour that is neither road grey nor marking white.
fn body_color(rng: &mut impl Rng) -> [u8; 3] {
    let h = rng.random_range(0.0..6.0f64);
    let s = rng.random_range(0.55..1.0f64);
    let v = rng.random_range(0.5..1.0f64);
    let c = v * s;
    let x = c * (1.0 - ((h % 2.0) - 1.0).abs());
    let (r, g, b) = match h as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [r, g, b].map(|u| ((u + m) * 255.0).round() as u8)
}

fn traffic_vehicle(rng: &mut impl Rng, truck_share: f64) -> VehicleParams {
    let color = body_color(rng);
    if rng.random_bool(truck_share.clamp(0.0, 1.0)) {
        let length = rng.random_range(8.0..12.0);
        VehicleParams {
            length,
            width: 2.5,
            wheelbase: 0.6 * length,
            max_decel: 7.0,
            max_accel: 1.5,
            ..VehicleParams::car(color)
        }
    } else {
        let length = rng.random_range(3.9..5.2);
        let width = rng.random_range(1.7..2.05);
        VehicleParams {
            length,
            width,
            wheelbase: 0.6 * length,
            ..VehicleParams::car(color)
        }
    }
}

impl Episode {
    /// Builds the episode `spec`; the ego perceives the vehicles `filter`
    /// keeps in `view`.
    pub fn new(cfg: &ScenarioConfig, spec: EpisodeSpec, view: View, filter: FilterMode) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
        let road = Road::generate(&cfg.road, &mut rng);
        let lanes = road.lanes;
        let ego_s = 0.5 * cfg.road.lead_in_m.min(road.length());
        let ego_lane = match spec.kind {
            ScenarioKind::Overtaking if lanes > 1 => rng.random_range(0..lanes - 1),
            _ => rng.random_range(0..lanes),
        };
        let desired = uniform(&mut rng, cfg.ego.desired_speed_mps);
        let expert = ExpertParams::new(&cfg.ego);
        let (lead, ego_v) = Self::lead_script(cfg, spec.kind, &mut rng, desired);
        let ego_idm = Idm {
            v0: desired,
            a: cfg.ego.accel_mps2,
            b: cfg.ego.comfort_decel_mps2,
            t: cfg.ego.time_headway_s,
            s0: cfg.ego.jam_distance_m,
            delta: 4.0,
        };
        let mut world = World::new(
            cfg.clone(),
            road,
            spec.density,
            rng.random(),
            (ego_s, ego_lane, ego_v),
            ego_idm,
        );
        let lead_id = lead.map(|(gap, v, script)| {
            let params = traffic_vehicle(&mut rng, 0.0);
            let s = ego_s + gap + 0.5 * (params.length + world.ego().params.length);
            let idm = Idm {
                v0: v.max(1.0),
                ..Idm::highway(v)
            };
            world.spawn(params, s, ego_lane, v, idm, Driver::Scripted(script))
        });
        Self::spawn_traffic(&mut world, cfg, spec.density, &mut rng, lead_id);
        let schedule = Self::schedule(cfg, spec.kind, &mut rng);
        let mut ep = Self {
            spec,
            world,
            expert,
            set_speed: desired,
            view,
            filter,
            schedule,
            task: Task::KeepLane,
            started: 0,
            lead_id,
            outcome: Outcome::default(),
        };
        ep.update_task();
        ep
    }

    /// The scenario's lead (initial gap [m], speed [m/s], script) and the ego's
    /// initial speed [m/s].
    fn lead_script(
        cfg: &ScenarioConfig,
        kind: ScenarioKind,
        rng: &mut ChaCha8Rng,
        desired: f64,
    ) -> (Option<(f64, f64, SpeedScript)>, f64) {
        let duration = cfg.duration_s;
        match kind {
            ScenarioKind::CarFollowing => {
                let c = &cfg.car_following;
                let v = uniform(rng, c.lead_speed_mps);
                let mut events = vec![(0.0, LeadEvent::Cruise(v))];
                let mut t = uniform(rng, c.event_interval_s);
                while t < duration {
                    let ev = if rng.random_bool(c.hard_brake_probability.clamp(0.0, 1.0)) {
                        LeadEvent::HardBrake {
                            decel: uniform(rng, c.hard_brake_decel_mps2),
                            duration: uniform(rng, c.hard_brake_s),
                        }
                    } else {
                        LeadEvent::Cruise(uniform(rng, c.lead_speed_mps))
                    };
                    events.push((t, ev));
                    t += uniform(rng, c.event_interval_s);
                }
                let ego_v = (v + rng.random_range(-2.0..2.0)).max(0.0);
                let gap = uniform(rng, c.lead_gap_m).max(ego_v * 1.0);
                (
                    Some((
                        gap,
                        v,
                        SpeedScript {
                            events,
                            accel: c.speed_change_accel_mps2,
                        },
                    )),
                    ego_v,
                )
            }
            ScenarioKind::Overtaking => {
                let c = &cfg.overtaking;
                let v = uniform(rng, c.lead_speed_mps);
                let script = SpeedScript {
                    events: vec![(0.0, LeadEvent::Cruise(v))],
                    accel: 1.0,
                };
                let ego_v = desired.min(v + 8.0);
                (Some((uniform(rng, c.lead_gap_m).max(1.5 * ego_v), v, script)), ego_v)
            }
            ScenarioKind::Mixed => {
                let c = &cfg.mixed;
                let v = uniform(rng, c.lead_speed_mps);
                let mut events = vec![(0.0, LeadEvent::Cruise(v))];
                let mut t = uniform(rng, [6.0, 12.0]);
                while t < duration {
                    events.push((t, LeadEvent::Cruise(uniform(rng, c.lead_speed_mps))));
                    t += uniform(rng, [6.0, 12.0]);
                }
                let ego_v = desired.min(v + 4.0);
                (
                    Some((
                        uniform(rng, c.lead_gap_m).max(1.5 * ego_v),
                        v,
                        SpeedScript { events, accel: 1.0 },
                    )),
                    ego_v,
                )
            }
        }
    }

    fn schedule(cfg: &ScenarioConfig, kind: ScenarioKind, rng: &mut ChaCha8Rng) -> Vec<(f64, TaskKind)> {
        match kind {
            ScenarioKind::CarFollowing => vec![(0.0, TaskKind::Follow)],
            ScenarioKind::Overtaking => vec![(0.0, TaskKind::Overtake)],
            ScenarioKind::Mixed => {
                let c = &cfg.mixed;
                let first = if rng.random_bool(0.5) {
                    TaskKind::Follow
                } else {
                    TaskKind::KeepLane
                };
                let mut out = vec![(0.0, first)];
                let mut t = uniform(rng, c.switch_interval_s);
                while t < cfg.duration_s && !c.tasks.is_empty() {
                    let last = out.last().expect("non-empty").1;
                    let options: Vec<TaskKind> = c.tasks.iter().copied().filter(|&k| k != last).collect();
                    if options.is_empty() {
                        break;
                    }
                    out.push((t, options[rng.random_range(0..options.len())]));
                    t += uniform(rng, c.switch_interval_s);
                }
                out
            }
        }
    }

    fn spawn_traffic(
        world: &mut World,
        cfg: &ScenarioConfig,
        density: Density,
        rng: &mut ChaCha8Rng,
        lead_id: Option<u32>,
    ) {
        let t = &cfg.traffic;
        let per_km = t.vehicles_per_km_lane[density as usize].max(0.0);
        if per_km <= 0.0 {
            return;
        }
        let spacing = 1000.0 / per_km;
        let ego_s = world.ego().frenet.s;
        let ego_lane = world.ego().target_lane;
        let lead_s = lead_id.and_then(|id| world.agent(id)).map_or(ego_s, |a| a.frenet.s);
        let [behind, ahead] = t.window_m;
        for lane in 0..world.road.lanes {
            let mut s = (ego_s + ahead).min(world.road.length() - 30.0) - rng.random_range(0.0..spacing);
            while s > (ego_s - behind).max(10.0) {
                let between = lane == ego_lane && s > ego_s - 15.0 && s < lead_s + 15.0;
                if !between && world.lane_free(lane, s, 20.0) {
                    let params = traffic_vehicle(rng, t.truck_share);
                    let truck = params.length > 7.0;
                    let mut v0 = uniform(rng, t.desired_speed_mps) + t.lane_speed_step_mps * lane as f64;
                    if truck {
                        v0 -= 4.0;
                    }
                    let idm = Idm {
                        v0,
                        a: if truck { 1.5 } else { uniform(rng, t.accel_mps2) },
                        b: uniform(rng, t.comfort_decel_mps2),
                        t: uniform(rng, t.time_headway_s),
                        s0: uniform(rng, t.jam_distance_m),
                        delta: t.delta,
                    };
                    let mobil = Mobil {
                        politeness: uniform(rng, t.politeness),
                        min_gain: t.min_gain_mps2,
                        max_imposed_braking: t.max_imposed_braking_mps2,
                    };
                    let v = Self::safe_speed(world, lane, s, 0.9 * v0);
                    let id = world.spawn(params, s, lane, v, idm, Driver::Traffic { mobil });
                    let i = world.agents.len() - 1;
                    world.agents[i].next_change_t = rng.random_range(0.0..3.0);
                    debug_assert_eq!(world.agents[i].id, id);
                }
                s -= spacing * rng.random_range(0.5..1.5);
            }
        }
    }

    /// A speed at `s` in `lane` that the IDM can settle behind the vehicle ahead.
    fn safe_speed(world: &World, lane: usize, s: f64, wanted: f64) -> f64 {
        let ahead = world
            .agents
            .iter()
            .filter(|o| o.occupies(&world.road, lane) && o.frenet.s > s)
            .min_by(|a, b| a.frenet.s.total_cmp(&b.frenet.s));
        match ahead {
            Some(o) => wanted.min(o.state.v + (o.frenet.s - s - 15.0).max(0.0) / 3.0),
            None => wanted,
        }
    }

    /// Starts the ego at `fraction` of its initial speed, or faster where the
    /// vehicle behind it in its lane could not brake for the difference at
    /// [`SLOW_START_FOLLOWER_DECEL_MPS2`]: the expert then accelerates from
    /// well below its set speed, with a gap to its lead that opens first, the
    /// states a policy reaches when it falls behind. Before the first step.
    pub fn slow_start(&mut self, fraction: f64) {
        let world = &self.world;
        let ego = world.ego();
        let floor = world.follower_in(0, ego.lane(&world.road)).map_or(0.0, |(j, gap)| {
            let margin = (gap - SLOW_START_FOLLOWER_MARGIN_M).max(0.0);
            world.agents[j].state.v - (2.0 * SLOW_START_FOLLOWER_DECEL_MPS2 * margin).sqrt()
        });
        let v = ego.state.v;
        self.world.ego_mut().state.v = (fraction.clamp(0.0, 1.0) * v).max(floor).min(v);
    }

    /// Starts the scheduled instructions that are due, each resolved into an
    /// absolute task from the ego's lane at that moment.
    pub fn update_task(&mut self) {
        let t = self.world.t + 1e-9;
        while let Some(&(t0, kind)) = self.schedule.get(self.started) {
            if t0 > t {
                break;
            }
            let lane = self.world.ego().lane(&self.world.road);
            self.task = kind.resolve(lane, self.world.road.lanes);
            self.started += 1;
        }
    }

    /// The state now as a record (weather clear, frame 0, no decision yet):
    /// the ego, the road at it, the vehicles in view, the task. Values are
    /// rounded as the dataset stores them.
    pub fn snapshot(&self) -> FrameRecord {
        let world = &self.world;
        let ego = world.ego();
        let lane = ego.lane(&world.road);
        let (road_psi, kappa) = world.road.heading_curvature(ego.frenet.s);
        FrameRecord {
            frame: 0,
            episode: self.spec.index,
            step: self.outcome.decisions as u32,
            t: round4(world.t),
            scenario: self.spec.kind,
            task: self.task,
            density: self.spec.density,
            weather: Weather::Clear,
            image: image_name(0),
            ego: EgoState {
                speed: round4(ego.state.v),
                set_speed: round4(self.set_speed),
                accel: round4(ego.state.a),
                lateral_offset: round4(ego.frenet.d - world.road.lane_center(lane)),
                lane,
                heading: round4(wrap_deg((ego.state.psi - road_psi).to_degrees())),
                x: round4(ego.state.x),
                y: round4(ego.state.y),
                psi: round4(wrap_deg(ego.state.psi.to_degrees())),
                s: round4(ego.frenet.s),
                d: round4(ego.frenet.d),
            },
            road: RoadInfo {
                lanes: world.road.lanes,
                lane_width: world.road.lane_width,
                curvature: kappa,
            },
            objects: label_objects(world, &self.view, self.filter),
            control: ExpertControl {
                target_speed: 0.0,
                steer: 0.0,
                throttle: 0.0,
                brake: 0.0,
                maneuver: Maneuver::KeepLane,
                reason: Reason::ClearRoad,
            },
        }
    }

    /// The expert's decision now, and the record it was made from (its
    /// control filled in, rounded as the dataset stores it).
    pub fn expert_decision(&mut self) -> (FrameRecord, ExpertControl) {
        self.update_task();
        let mut rec = self.snapshot();
        let c = decide(&self.expert, &rec.observation()).rounded();
        rec.control = c;
        (rec, c)
    }

    /// Runs one decision period (several physics steps) with `cmd` held. Stops at
    /// the first collision or off-road step. Returns whether the episode goes on.
    pub fn advance(&mut self, cmd: EgoCommand) -> bool {
        let cfg = &self.world.cfg;
        let (substeps, decisions) = (cfg.substeps(), cfg.decisions());
        for _ in 0..substeps {
            let ev: Events = self.world.step(cmd);
            if ev.collision.is_some() || ev.off_road {
                self.outcome.collision = ev.collision;
                self.outcome.off_road = ev.off_road;
                self.outcome.decisions += 1;
                return false;
            }
        }
        self.outcome.decisions += 1;
        if self.world.ego().frenet.s > self.world.road.length() - 100.0 {
            self.outcome.road_end = true;
            return false;
        }
        self.outcome.decisions < decisions
    }

    /// Runs the whole episode under the expert and returns how it ended.
    pub fn run_expert(mut self) -> Outcome {
        loop {
            let (_, c) = self.expert_decision();
            if !self.advance(c.command()) {
                return self.outcome;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(kind: ScenarioKind, seed: u64) -> EpisodeSpec {
        EpisodeSpec {
            index: 0,
            seed,
            kind,
            density: Density::Medium,
        }
    }

    fn episode(cfg: &ScenarioConfig, spec: EpisodeSpec) -> Episode {
        Episode::new(
            cfg,
            spec,
            crate::camera::CameraConfig::default().view(),
            FilterMode::Center,
        )
    }

    #[test]
    fn same_seed_same_episode() {
        let cfg = ScenarioConfig {
            duration_s: 8.0,
            ..Default::default()
        };
        let run = |seed| {
            let mut ep = episode(&cfg, spec(ScenarioKind::Mixed, seed));
            let mut trace = Vec::new();
            loop {
                let (_, c) = ep.expert_decision();
                trace.push((ep.world.ego().state.x, ep.world.ego().state.y, c.target_speed));
                if !ep.advance(c.command()) {
                    break;
                }
            }
            trace
        };
        assert_eq!(run(7), run(7));
        assert_ne!(run(7), run(8));
    }

    #[test]
    fn expert_overtakes_a_slow_lead() {
        let cfg = ScenarioConfig {
            duration_s: 40.0,
            ..Default::default()
        };
        let mut passed = 0;
        for seed in 0..10 {
            let mut ep = episode(
                &cfg,
                EpisodeSpec {
                    density: Density::Low,
                    ..spec(ScenarioKind::Overtaking, seed)
                },
            );
            let lead = ep.lead_id.unwrap();
            loop {
                let (_, c) = ep.expert_decision();
                if !ep.advance(c.command()) {
                    break;
                }
            }
            assert!(!ep.outcome.failed(), "seed {seed}: {:?}", ep.outcome);
            let ego_s = ep.world.ego().frenet.s;
            if ep.world.agent(lead).is_some_and(|l| l.frenet.s < ego_s) {
                passed += 1;
            }
        }
        assert!(passed >= 8, "passed {passed}/10");
    }
}

/// Runs `n` expert episodes of `kind` (densities cycling low, medium, high) in
/// parallel, the expert seeing what `view` shows, and returns each spec with
/// its outcome.
pub fn expert_outcomes(
    cfg: &ScenarioConfig,
    view: View,
    kind: ScenarioKind,
    n: usize,
    seed: u64,
) -> Vec<(EpisodeSpec, Outcome)> {
    use rayon::prelude::*;
    (0..n as u64)
        .into_par_iter()
        .map(|i| {
            let spec = EpisodeSpec {
                index: i,
                seed: crate::seeds::derive(seed, &[kind as u64, i]),
                kind,
                density: Density::ALL[i as usize % 3],
            };
            (spec, Episode::new(cfg, spec, view, FilterMode::Center).run_expert())
        })
        .collect()
}

#[cfg(test)]
mod quality {
    use super::*;

    /// The expert drives its own scenarios collision-free in >= 99 % of 200
    /// episodes each (densities cycling low, medium, high).
    #[test]
    fn expert_is_collision_free_on_its_scenarios() {
        let cfg = ScenarioConfig::default();
        for kind in ScenarioKind::ALL {
            let view = crate::camera::CameraConfig::default().view();
            let out = expert_outcomes(&cfg, view, kind, 200, 1);
            let failed: Vec<_> = out.iter().filter(|(_, o)| o.failed()).collect();
            assert!(
                failed.len() <= 2,
                "{kind:?}: {} of 200 failed, first {:?}",
                failed.len(),
                failed.first()
            );
        }
    }
}
