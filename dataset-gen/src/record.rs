//! Recording one episode: the expert drives, and at each decision the sim state
//! is captured as a synchronized (image, labels) pair. In a share of the
//! episodes the expert's commands are executed with noise (DART, Laskey et
//! al. 2017): the labels stay its undisturbed decisions, at the states the
//! noise leads to, so the data shows how to recover from a drift. Besides
//! the noise, the executed speed can lag the expert's (`perturb.lag`, off
//! on every preset: a late reaction, late braking when closing on a lead,
//! late acceleration after a brake), so the data also holds the closing and
//! fallen-behind states a policy that holds its speed too long reaches.
//! A started lane change can be held back too (`perturb.hesitation`): the
//! executor keeps its lane for a while, so the data holds the expert asking
//! to change from behind the vehicle it has not yet passed.

use std::io::Cursor;

use image::RgbImage;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

use crate::camera::{self, Weather};
use crate::config::{DatasetConfig, PerturbConfig};
use crate::schema::{image_name, EpisodeRecord, FrameRecord, Split};
use crate::seeds;
use crate::sim::expert::COMMITTED_M;
use crate::sim::{decide, EgoCommand, Episode, EpisodeSpec, ExpertControl, Observation, Task, World};

/// Scenario, density and weather of episode `index` (cycled in that order), and
/// its seed.
pub fn episode_spec(cfg: &DatasetConfig, index: u64) -> (EpisodeSpec, Weather) {
    let (ns, nd, nw) = (
        cfg.scenarios.len() as u64,
        cfg.densities.len() as u64,
        cfg.weathers.len() as u64,
    );
    let spec = EpisodeSpec {
        index,
        seed: seeds::derive(cfg.seed, &[index]),
        kind: cfg.scenarios[(index % ns) as usize],
        density: cfg.densities[((index / ns) % nd) as usize],
    };
    (spec, cfg.weathers[((index / (ns * nd)) % nw) as usize])
}

/// Episode `index` built from the dataset's configuration (slow-started
/// where `perturb.slow_start` draws it), and its weather.
pub fn episode(cfg: &DatasetConfig, index: u64) -> (Episode, Weather) {
    let (spec, weather) = episode_spec(cfg, index);
    let mut ep = Episode::new(&cfg.sim, spec, cfg.camera.view(), cfg.filter_mode);
    if let Some(fraction) = slow_start(cfg, index) {
        ep.slow_start(fraction);
    }
    (ep, weather)
}

/// The fraction of its initial speed episode `index` starts at, when
/// `perturb.slow_start` draws it to start slow (seeded draws of their own).
pub fn slow_start(cfg: &DatasetConfig, index: u64) -> Option<f64> {
    let st = cfg.perturb.slow_start.as_ref()?;
    let [lo, hi] = st.speed_fraction;
    (seeds::unit(cfg.seed, &[index, 0x5105]) < st.share)
        .then(|| lo + (hi - lo) * seeds::unit(cfg.seed, &[index, 0x5106]))
}

/// Episodes of every scenario held out of training: `val_episodes_per_scenario`
/// of each scenario's episodes, spread evenly over them (and so over the
/// densities and weathers that cycle with them), at least one left to train
/// on. The same list for the detector and the language model.
pub fn split(cfg: &DatasetConfig, index: u64) -> Split {
    let ns = cfg.scenarios.len() as u64;
    let total = cfg.episodes() as u64;
    let (slot, j) = (index % ns, index / ns);
    let of_scenario = total / ns + u64::from(slot < total % ns);
    let n_val = (cfg.val_episodes_per_scenario as u64).min(of_scenario.saturating_sub(1));
    let held = (0..n_val).any(|k| (2 * k + 1) * of_scenario / (2 * n_val) == j);
    if held {
        Split::Val
    } else {
        Split::Train
    }
}

/// Whether episode `index` is driven with perturbed execution (a seeded draw
/// under `perturb.share`).
pub fn perturbed(cfg: &DatasetConfig, index: u64) -> bool {
    seeds::unit(cfg.seed, &[index, 0xda27]) < cfg.perturb.share
}

/// Execution noise: an Ornstein-Uhlenbeck process on the steering and the
/// target speed, one step per decision, speed lags (`PerturbConfig::lag`)
/// and lane-change hesitations (`PerturbConfig::hesitation`).
struct Noise {
    cfg: PerturbConfig,
    rng: ChaCha8Rng,
    steer: f64,
    speed: f64,
    lag: Lag,
    /// Seconds left of the hold on a started lane change, if one runs.
    hold: Option<f64>,
    /// Whether the expert asked for a lane change at the previous decision.
    was_changing: bool,
}

/// The state of the speed lag.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Lag {
    /// No lag; the next may start after `rest` seconds more.
    Off { rest: f64 },
    /// The executed target speed is frozen at `speed` for `left` seconds more.
    On { speed: f64, left: f64 },
}

/// The smallest time to collision [s] with the vehicle ahead (in the ego's
/// lane or the one it changes into) or behind in its lane, and the time gap
/// [s] to the one ahead; infinite where there is none or it does not close.
fn closing(world: &World) -> (f64, f64) {
    let ego = world.ego();
    let v = ego.state.v;
    let ttc = |gap: f64, closing: f64| crate::math::ttc(gap, closing).unwrap_or(f64::INFINITY);
    let (mut min_ttc, mut thw) = (f64::INFINITY, f64::INFINITY);
    if let Some((j, gap)) = world.leader(0) {
        min_ttc = ttc(gap, v - world.agents[j].state.v);
        thw = if v > 0.0 { gap.max(0.0) / v } else { f64::INFINITY };
    }
    if let Some((j, gap)) = world.follower_in(0, ego.lane(&world.road)) {
        min_ttc = min_ttc.min(ttc(gap, world.agents[j].state.v - v));
    }
    (min_ttc, thw)
}

impl Noise {
    fn new(cfg: &PerturbConfig, seed: u64) -> Self {
        Self {
            cfg: cfg.clone(),
            rng: ChaCha8Rng::seed_from_u64(seed),
            steer: 0.0,
            speed: 0.0,
            lag: Lag::Off { rest: 0.0 },
            hold: None,
            was_changing: false,
        }
    }

    /// The command executed for the expert's decision `c` on `rec` in `ep`:
    /// its lane-keeping command while a hesitation holds a change back, and
    /// the noise on top.
    fn execute(&mut self, c: &ExpertControl, ep: &Episode, rec: &FrameRecord, dt: f64) -> EgoCommand {
        let centred = rec.ego.lateral_offset.abs() <= COMMITTED_M;
        let held = self.holds(c, centred, dt).then(|| keep_lane(ep, rec));
        self.apply(held.as_ref().unwrap_or(c), &ep.world, dt)
    }

    /// Advances the hesitation by one decision where the expert decided `c`:
    /// whether the executor keeps its lane instead. A hold starts only where
    /// the expert starts a change (it did not ask for one the decision
    /// before) from within `COMMITTED_M` of its lane's centre (`centred`),
    /// and ends when its time is up or the expert stops asking.
    fn holds(&mut self, c: &ExpertControl, centred: bool, dt: f64) -> bool {
        let Some(h) = &self.cfg.hesitation else {
            return false;
        };
        let changing = c.maneuver.is_lane_change();
        self.hold = match self.hold {
            _ if !changing => None,
            Some(left) => (left > dt).then_some(left - dt),
            None if centred && !self.was_changing && self.rng.random::<f64>() < h.share => {
                Some(h.min_s + (h.max_s - h.min_s) * self.rng.random::<f64>())
            }
            None => None,
        };
        self.was_changing = changing;
        self.hold.is_some()
    }

    /// The command executed instead of `c` in `world` after `dt` seconds more
    /// of noise.
    fn apply(&mut self, c: &ExpertControl, world: &World, dt: f64) -> EgoCommand {
        let keep = (-dt / self.cfg.tau_s).exp();
        let fresh = (1.0 - keep * keep).sqrt();
        self.steer = keep * self.steer + fresh * self.cfg.steer_sigma * self.rng.sample::<f64, _>(StandardNormal);
        self.speed = keep * self.speed + fresh * self.cfg.speed_sigma_mps * self.rng.sample::<f64, _>(StandardNormal);
        let steer = (c.steer + self.steer).clamp(-1.0, 1.0);
        let target_speed = match self.lag_step(c, world, dt) {
            Some(frozen) => frozen,
            None => (c.target_speed + self.speed).max(0.0),
        };
        EgoCommand { target_speed, steer }
    }

    /// Advances the speed lag by one decision; the frozen target speed while
    /// one runs.
    fn lag_step(&mut self, c: &ExpertControl, world: &World, dt: f64) -> Option<f64> {
        let p = self.cfg.lag.as_ref()?;
        let (ttc, thw) = closing(world);
        let unsafe_now = ttc < p.release_ttc_s || thw < p.release_thw_s;
        let v = world.ego().state.v;
        // The start's draw is made at every decision, whatever the state, so
        // the noise's stream depends on the lags only through the length
        // drawn when one starts.
        let draw: f64 = self.rng.random();
        self.lag = match self.lag {
            Lag::On { speed, left } if left > dt && !unsafe_now => Lag::On { speed, left: left - dt },
            Lag::On { .. } => Lag::Off { rest: p.rest_s },
            Lag::Off { rest } if rest > 0.0 => Lag::Off { rest: rest - dt },
            Lag::Off { .. } => {
                let asked = (c.target_speed - v).abs() > p.trigger_mps;
                if asked && !unsafe_now && draw < 1.0 - (-p.rate_per_s * dt).exp() {
                    let left = p.min_s + (p.max_s - p.min_s) * self.rng.random::<f64>();
                    Lag::On { speed: v, left }
                } else {
                    Lag::Off { rest: 0.0 }
                }
            }
        };
        match self.lag {
            Lag::On { speed, .. } => Some(speed),
            Lag::Off { .. } => None,
        }
    }
}

/// What the expert would do in `rec`'s state to keep its lane: its decision
/// there under the instruction to keep the lane.
fn keep_lane(ep: &Episode, rec: &FrameRecord) -> ExpertControl {
    let obs = Observation {
        task: Task::KeepLane,
        ..rec.observation()
    };
    decide(&ep.expert, &obs).rounded()
}

/// A recorded frame: its record and PNG bytes.
pub struct Captured {
    pub record: FrameRecord,
    pub png: Vec<u8>,
}

/// Everything one episode contributes to a dataset.
pub struct EpisodeCapture {
    pub frames: Vec<Captured>,
    pub logs: Vec<Captured>,
    pub summary: EpisodeRecord,
}

/// Encodes an image as PNG (deterministic bytes).
pub fn encode_png(img: &RgbImage) -> Vec<u8> {
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
        .expect("PNG encoding to memory");
    out
}

/// Runs episode `index` under the expert and captures its frames and log steps.
pub fn record_episode(cfg: &DatasetConfig, index: u64) -> EpisodeCapture {
    let (mut ep, weather) = episode(cfg, index);
    let spec = ep.spec;
    let is_perturbed = perturbed(cfg, index);
    let mut noise = Noise::new(&cfg.perturb, seeds::derive(cfg.seed, &[index, 0x0e5e]));
    let dt = 1.0 / cfg.sim.decision_hz as f64;
    let decisions = cfg.sim.decisions();
    let fpe = cfg.frames_per_episode();
    let frame_quota = cfg.frames.saturating_sub(index as usize * fpe).min(fpe);
    let mut frames = Vec::new();
    let mut logs = Vec::new();
    for step in 0..decisions {
        let (state, control) = ep.expert_decision();
        let is_frame = step % cfg.frame_stride == 0 && frames.len() < frame_quota;
        if is_frame || cfg.logs {
            let img = camera::render(
                &ep.world,
                &cfg.camera,
                weather,
                seeds::derive(cfg.seed, &[index, step as u64]),
            );
            let png = encode_png(&img);
            // One record of this state; detector frame and log step differ only in
            // their index (and so their image name).
            let numbered = |frame: u64| FrameRecord {
                frame,
                image: image_name(frame),
                weather,
                ..state.clone()
            };
            if is_frame {
                let record = numbered(index * fpe as u64 + frames.len() as u64);
                frames.push(Captured {
                    record,
                    png: png.clone(),
                });
            }
            if cfg.logs {
                let record = numbered(index * decisions as u64 + step as u64);
                logs.push(Captured { record, png });
            }
        }
        let executed = if is_perturbed {
            noise.execute(&control, &ep, &state, dt)
        } else {
            control.command()
        };
        if !ep.advance(executed) {
            break;
        }
    }
    let summary = EpisodeRecord {
        episode: index,
        seed: spec.seed,
        scenario: spec.kind,
        density: spec.density,
        weather,
        decisions: ep.outcome.decisions,
        collision: ep.outcome.collision,
        off_road: ep.outcome.off_road,
        frames: frames.len(),
        log_steps: logs.len(),
        split: split(cfg, index),
        perturbed: is_perturbed,
        slow_start: slow_start(cfg, index).map(crate::math::round4),
        road: ep.world.road.clone(),
    };
    EpisodeCapture { frames, logs, summary }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::render_clear;
    use crate::sim::{Density, ScenarioKind};
    use bevpilot_core::Preset;

    /// Every labelled object's projected centre pixel shows that object's colour.
    #[test]
    fn labels_and_image_are_synchronous() {
        let cfg = DatasetConfig::preset(Preset::Quick);
        let view = cfg.camera.view();
        let mut checked = 0;
        for (seed, kind) in [
            (1, ScenarioKind::CarFollowing),
            (2, ScenarioKind::Overtaking),
            (3, ScenarioKind::Mixed),
        ] {
            let spec = EpisodeSpec {
                index: 0,
                seed,
                kind,
                density: Density::High,
            };
            let mut ep = Episode::new(&cfg.sim, spec, view, cfg.filter_mode);
            for step in 0..120 {
                let (rec, control) = ep.expert_decision();
                if step % 7 == 0 {
                    let img = render_clear(&ep.world, &cfg.camera);
                    for o in &rec.objects {
                        let (u, v) = view.to_pixel(o.x, o.y);
                        let px = img.get_pixel(u as u32, v as u32).0;
                        assert_eq!(px, o.color, "step {step} object {} at ({}, {})", o.id, o.x, o.y);
                        assert_ne!(px, crate::camera::ASPHALT);
                        checked += 1;
                    }
                }
                if !ep.advance(control.command()) {
                    break;
                }
            }
        }
        assert!(checked > 50, "only {checked} objects checked");
    }

    /// Episode `i` of `kind` for the tests below (densities cycling).
    fn test_episode(cfg: &DatasetConfig, kind: crate::sim::ScenarioKind, i: u64) -> (EpisodeSpec, Episode) {
        let spec = EpisodeSpec {
            index: i,
            seed: seeds::derive(9, &[kind as u64, i]),
            kind,
            density: crate::sim::Density::ALL[i as usize % 3],
        };
        (spec, Episode::new(&cfg.sim, spec, cfg.camera.view(), cfg.filter_mode))
    }

    /// Slow starts at the smallest fraction keep the expert collision-free
    /// and on the road (40 episodes of each scenario); most start under 0.6
    /// of their speed (the vehicle behind forbids less), and the expert then
    /// asks for more speed than it has, by over 1 m/s, in its first seconds.
    #[test]
    fn slow_started_episodes_stay_collision_free() {
        let cfg = DatasetConfig::preset(Preset::Quick);
        let (mut slow, mut accelerating, mut early) = (0, 0, 0);
        for kind in crate::sim::ScenarioKind::ALL {
            for i in 0..40u64 {
                let (_, mut ep) = test_episode(&cfg, kind, i);
                let v0 = ep.world.ego().state.v;
                ep.slow_start(0.2);
                let v = ep.world.ego().state.v;
                assert!(v <= v0 + 1e-9, "{kind:?} {i}: {v} > {v0}");
                slow += usize::from(v < 0.6 * v0);
                loop {
                    let (rec, c) = ep.expert_decision();
                    if rec.t < 5.0 {
                        early += 1;
                        accelerating += usize::from(c.target_speed > rec.ego.speed + 1.0);
                    }
                    if !ep.advance(c.command()) {
                        break;
                    }
                }
                assert_eq!(ep.outcome.collision, None, "{kind:?} episode {i}: {:?}", ep.outcome);
                assert!(!ep.outcome.off_road, "{kind:?} episode {i} left the road");
            }
        }
        assert!(slow >= 90, "{slow} of 120 started under 0.6 of their speed");
        assert!(
            accelerating * 2 > early,
            "{accelerating} of {early} early decisions accelerate"
        );
    }

    /// A slow start is drawn for about its share of the episodes, with a
    /// fraction inside its range, and only when it is configured.
    #[test]
    fn slow_starts_follow_their_share() {
        let mut cfg = DatasetConfig::preset(Preset::Quick);
        assert!((0..200).all(|i| slow_start(&cfg, i).is_none()));
        cfg.perturb.slow_start = Some(crate::config::SlowStart::default());
        let drawn: Vec<f64> = (0..1000).filter_map(|i| slow_start(&cfg, i)).collect();
        assert!((250..350).contains(&drawn.len()), "{} of 1000", drawn.len());
        assert!(drawn.iter().all(|f| (0.2..=0.6).contains(f)));
    }

    /// Perturbed execution, lags included, keeps the expert collision-free
    /// (and on the road but for one episode in 120): 40 episodes of each
    /// scenario (densities cycling), all perturbed; lags hold the speed a
    /// real share of the time and in closing states (the expert braking
    /// while the ego holds on).
    #[test]
    fn perturbed_episodes_stay_collision_free() {
        let mut cfg = DatasetConfig::preset(Preset::Quick);
        cfg.perturb.lag = Some(crate::config::SpeedLag::default());
        let dt = 1.0 / cfg.sim.decision_hz as f64;
        let mut off_road = Vec::new();
        let (mut steps, mut lagged, mut late_brakes) = (0usize, 0usize, 0usize);
        for kind in crate::sim::ScenarioKind::ALL {
            for i in 0..40u64 {
                let (spec, mut ep) = test_episode(&cfg, kind, i);
                let mut noise = Noise::new(&cfg.perturb, spec.seed);
                loop {
                    let (rec, c) = ep.expert_decision();
                    let cmd = noise.execute(&c, &ep, &rec, dt);
                    steps += 1;
                    if matches!(noise.lag, Lag::On { .. }) {
                        lagged += 1;
                        late_brakes += usize::from(c.target_speed < cmd.target_speed - 2.0);
                    }
                    if !ep.advance(cmd) {
                        break;
                    }
                }
                assert_eq!(ep.outcome.collision, None, "{kind:?} episode {i}: {:?}", ep.outcome);
                if ep.outcome.off_road {
                    off_road.push((kind, i));
                }
            }
        }
        // The steering noise alone takes one of these 120 off the road (an
        // overtaking episode, with lags off too).
        assert!(off_road.len() <= 1, "off the road: {off_road:?}");
        let share = lagged as f64 / steps as f64;
        assert!((0.05..0.5).contains(&share), "lagged {lagged} of {steps} decisions");
        assert!(
            late_brakes > steps / 200,
            "{late_brakes} late-braking decisions of {steps}"
        );
    }

    /// Drives 40 overtaking and 40 mixed episodes, all perturbed with
    /// `perturb`: the decisions asking for a lane change, how many of them a
    /// hesitation held back, and the episodes that left their starting lane.
    /// Every one stays collision-free and on the road, and every hold begins
    /// where the expert starts a change from its lane's centre.
    fn drive_changes(perturb: &PerturbConfig) -> (usize, usize, usize) {
        let cfg = DatasetConfig::preset(Preset::Quick);
        let dt = 1.0 / cfg.sim.decision_hz as f64;
        let (mut asked, mut held, mut changed) = (0usize, 0usize, 0usize);
        for kind in [ScenarioKind::Overtaking, ScenarioKind::Mixed] {
            for i in 0..40u64 {
                let (spec, mut ep) = test_episode(&cfg, kind, i);
                let mut noise = Noise::new(perturb, spec.seed);
                let start_lane = ep.world.ego().lane(&ep.world.road);
                let mut left_lane = false;
                loop {
                    let (rec, c) = ep.expert_decision();
                    let was_held = noise.hold.is_some();
                    let cmd = noise.execute(&c, &ep, &rec, dt);
                    if c.maneuver.is_lane_change() {
                        asked += 1;
                        if noise.hold.is_some() {
                            held += 1;
                            let off = rec.ego.lateral_offset.abs();
                            assert!(
                                was_held || off <= COMMITTED_M,
                                "{kind:?} {i}: a hold began {off} m into a change"
                            );
                        }
                    }
                    if !ep.advance(cmd) {
                        break;
                    }
                    left_lane |= ep.world.ego().lane(&ep.world.road) != start_lane;
                }
                assert_eq!(ep.outcome.collision, None, "{kind:?} episode {i}: {:?}", ep.outcome);
                assert!(!ep.outcome.off_road, "{kind:?} episode {i} left the road");
                changed += usize::from(left_lane);
            }
        }
        (asked, held, changed)
    }

    /// Hesitations (the defaults: every started change held for 2-8 s) keep
    /// the expert collision-free and on the road, hold real shares of the
    /// change decisions back, and leave at least a third as many episodes
    /// changing lanes within their 30 s as without them (27 and 68 of 80:
    /// a hold begins at every new start of a change, so where gaps close
    /// often the expert is held back again and again).
    #[test]
    fn hesitant_episodes_stay_collision_free() {
        let plain = DatasetConfig::preset(Preset::Quick).perturb;
        let (_, none_held, changed_plain) = drive_changes(&plain);
        assert_eq!(none_held, 0);
        let hesitant = PerturbConfig {
            hesitation: Some(crate::config::Hesitation::default()),
            ..plain
        };
        let (asked, held, changed) = drive_changes(&hesitant);
        let share = held as f64 / asked as f64;
        assert!((0.2..0.9).contains(&share), "held {held} of {asked} change decisions");
        assert!(
            3 * changed >= changed_plain,
            "{changed} of 80 episodes changed lanes ({changed_plain} without hesitations)"
        );
    }

    /// The expert decides from the observation alone: every logged decision
    /// recomputed from its record (as read back from the file) is the
    /// logged one, perturbed episodes included.
    #[test]
    fn a_logged_decision_is_a_function_of_its_record() {
        let tmp = tempfile::tempdir().unwrap();
        let cfg = DatasetConfig {
            frames: 36,
            perturb: PerturbConfig {
                share: 0.5,
                ..DatasetConfig::preset(Preset::Tiny).perturb
            },
            ..DatasetConfig::preset(Preset::Tiny)
        };
        crate::generate(&cfg, tmp.path(), None, false).unwrap();
        let ds = crate::Dataset::open(tmp.path()).unwrap();
        let params = crate::sim::ExpertParams::new(&cfg.sim.ego);
        let logs = ds.logs().unwrap();
        let eps = ds.episodes().unwrap();
        assert!(eps.iter().any(|e| e.perturbed) && eps.iter().any(|e| !e.perturbed));
        let mut with_objects = 0;
        let decided = |rec: &FrameRecord| crate::sim::decide(&params, &rec.observation()).rounded();
        for rec in &logs {
            assert_eq!(decided(rec), rec.control, "episode {} step {}", rec.episode, rec.step);
            // Not from the ego's acceleration (the previous command), which the
            // agent's prompt leaves out.
            let mut other = rec.clone();
            other.ego.accel = -rec.ego.accel - 1.0;
            assert_eq!(
                decided(&other),
                rec.control,
                "episode {} step {}: accel changed it",
                rec.episode,
                rec.step
            );
            with_objects += usize::from(!rec.objects.is_empty());
        }
        assert!(
            with_objects > logs.len() / 4,
            "{with_objects} of {} records see a vehicle",
            logs.len()
        );
    }
}
