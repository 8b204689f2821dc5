//! The agent: what a car has in, a command out.
//!
//! `Agent::act(&Observation) -> Decision` runs detector (the bundle's
//! weights on the engine's kernels, `crate::detector`) -> tracker ->
//! scene -> prompt (the system prompt prefix-cached) -> the decision LM with
//! constrained decoding -> control tokens -> `EgoCommand`. The LM is the
//! Int4 engine (W4A8 by default, or exact Int4), the engine over the FP32
//! weights, or burn's FP32 model; the two expert methods stand in for the
//! LM with the expert's own rule, on the simulator's truth or on the
//! detector's scenes (separating perception errors from policy errors).
//!
//! An optional safety layer brakes when the time to collision with the lead
//! the agent perceives falls under a threshold, or when an answer cannot be
//! used, holds the lane instead of starting a change into a blocked gap,
//! and says in each decision what it changed (`Intervention`).

use std::path::Path;
use std::time::Instant;

use bevpilot_core::config::{variant_name, Bound, FieldError};
use burn::tensor::Device;
use dataset_gen::schema::{EgoState, ObjectLabel, RoadInfo};
use dataset_gen::sim::expert::{
    blocked, decide, progress_towards, ExpertParams, Maneuver, Observation as ExpertObservation, Reason, COMMITTED_M,
};
use dataset_gen::sim::scenario::{EgoConfig, Task};
use dataset_gen::sim::{EgoCommand, Road};
use image::RgbImage;
use serde::{Deserialize, Serialize};
use sft_lora::chat::prompt_ids;
use sft_lora::control::ControlSpec;
use sft_lora::grammar::{infeasible_maneuvers, Grammar, SpeedDecoding};
use sft_lora::llm::CausalLm;
use sft_lora::prompt::{InputMode, Scene, SceneAgent, EGO_LENGTH, SYSTEM};
use sft_lora::scenes::Tracker;
use sft_lora::tokenizer::TextTokenizer;
use train_bev::Detector;

use crate::bundle::Bundle;
use crate::detector::DetectorEngine;
use crate::engine::kernels::Activations;
use crate::engine::Engine;
use crate::error::{Error, Result};

/// Who decides.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// The Int4 engine with int8 activations (the deployed agent).
    Int4W4a8,
    /// The Int4 engine with f32 activations.
    Int4Exact,
    /// The engine over the FP32 SFT weights.
    Fp32Engine,
    /// burn's FP32 model.
    Fp32Burn,
    /// The expert on the simulator's truth (privileged).
    Expert,
    /// The expert on the detector's scenes.
    ExpertDetector,
}

impl Method {
    pub const ALL: [Method; 6] = [
        Self::Int4W4a8,
        Self::Int4Exact,
        Self::Fp32Engine,
        Self::Fp32Burn,
        Self::Expert,
        Self::ExpertDetector,
    ];

    pub fn name(self) -> String {
        variant_name(&self)
    }

    /// Whether it reads the camera (everything but the privileged expert).
    pub fn uses_camera(self) -> bool {
        self != Self::Expert
    }
}

/// What a car has at one decision.
#[derive(Debug, Clone, Copy)]
pub struct Observation<'a> {
    /// Simulation time [s] (the tracker's clock).
    pub t: f64,
    /// The camera frame (None for the privileged expert).
    pub image: Option<&'a RgbImage>,
    pub ego: &'a EgoState,
    /// The map: the road's geometry, to place detections on it.
    pub road: &'a Road,
    /// The road at the ego.
    pub road_info: &'a RoadInfo,
    pub task: Task,
    /// The simulator's truth (only the privileged expert reads it).
    pub truth: &'a [ObjectLabel],
}

/// What the safety layer changed in one decision.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Intervention {
    /// A lane change into a blocked gap became keeping the lane.
    pub held_lane: bool,
    /// A short time to collision or an unusable answer: braking.
    pub braked: bool,
}

impl Intervention {
    /// The layer changed the decision.
    pub fn any(self) -> bool {
        self.held_lane || self.braked
    }
}

/// Where one decision's time went [ms].
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
pub struct StageTimes {
    pub detect_ms: f64,
    /// Tracker, scene and prompt.
    pub scene_ms: f64,
    pub lm_ms: f64,
    pub total_ms: f64,
}

/// One decision.
#[derive(Debug, Clone, PartialEq)]
pub struct Decision {
    pub command: EgoCommand,
    pub maneuver: Maneuver,
    pub reason: Reason,
    /// The LM's answer text (empty for the expert methods).
    pub answer: String,
    /// False when the answer could not be used (it never happens with the grammar).
    pub usable: bool,
    /// What the safety layer changed (nothing when it is off).
    pub intervention: Intervention,
    pub times: StageTimes,
    /// The detector's boxes this decision saw (ego frame).
    pub detections: Vec<train_bev::Detection>,
    /// The scene it perceived (None for the privileged expert).
    pub scene: Option<Scene>,
}

/// The optional safety layer.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Safety {
    /// Brake when the time to collision with the perceived lead is under this [s].
    pub ttc_s: f64,
    /// Deceleration it brakes with [m/s^2].
    pub decel_mps2: f64,
    /// Hold the lane when an answer starts a lane change (less than
    /// `expert::COMMITTED_M` into it) into a lane the expert's gap check
    /// finds blocked on the perceived scene (false in results written
    /// before it existed).
    #[serde(default)]
    pub lane_gap: bool,
}

impl Default for Safety {
    fn default() -> Self {
        Self {
            ttc_s: 2.0,
            decel_mps2: 6.0,
            lane_gap: true,
        }
    }
}

/// burn's FP32 model with what decoding it needs.
struct BurnPolicy {
    model: CausalLm,
    grammar: Grammar,
    tokenizer: TextTokenizer,
    device: Device,
}

enum Policy {
    Engine(Box<Engine>),
    Burn(Box<BurnPolicy>),
    Expert,
    ExpertDetector,
}

/// A driving agent (see the module docs).
pub struct Agent {
    pub method: Method,
    policy: Policy,
    /// The bundle's detector on the engine's kernels.
    detector: Option<DetectorEngine>,
    /// The pool the detector runs in (None: rayon's global pool, every core).
    perception_pool: Option<rayon::ThreadPool>,
    tracker: Tracker,
    spec: ControlSpec,
    expert: ExpertParams,
    tau: f64,
    pub safety: Option<Safety>,
    /// How it decodes and carries out the model's answers (`Agent::configure`).
    settings: Settings,
    commitment: Option<Commitment>,
}

/// How an agent decodes and carries out the model's answers, one value
/// for every agent of an evaluation (recorded in eval.json). The serde
/// defaults are what evaluations written before each field existed did;
/// `Settings::default()` is the agent's default now.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Settings {
    /// Rule out lane changes towards a side without a lane.
    #[serde(default)]
    pub lane_mask: bool,
    /// How the speed token is read (`Grammar::set_speed_decoding`).
    #[serde(default = "median")]
    pub speed_decoding: SpeedDecoding,
    /// The factor on the speed change read out before it is rounded to a
    /// bin (`Grammar::set_speed_gain`); written only when it is not 1.
    #[serde(
        default = "bevpilot_core::config::one",
        skip_serializing_if = "bevpilot_core::config::is_one"
    )]
    pub speed_gain: f64,
    /// Keep a lane change the model has taken past the commitment point
    /// for up to this long [s] (0: off; see [`Commitment`]).
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub commit_s: f64,
    /// Steer a kept lane change with the expert's lateral law towards the
    /// new lane (`ControlSpec::steer_towards_maneuver_lane`) instead of the
    /// model's steering token, whose axis, fitted to the 1st-99th
    /// percentile of the expert's residuals, cannot ask for the steering a
    /// lane change needs at low speed.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub commit_steer: bool,
    /// Rule out a lane change past the commitment point that the expert
    /// would give up on the perceived scene (`expert::gap_holds`: a vehicle
    /// beside, or one closing from behind within `expert::ABORT_TTC_S`), and
    /// end the change kept (see [`Commitment`]).
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub commit_abort: bool,
}

fn median() -> SpeedDecoding {
    SpeedDecoding::Median
}

impl Default for Settings {
    fn default() -> Self {
        Self {
            lane_mask: true,
            speed_decoding: SpeedDecoding::default(),
            speed_gain: 1.0,
            commit_s: COMMIT_S,
            commit_steer: COMMIT_STEER,
            commit_abort: COMMIT_ABORT,
        }
    }
}

impl Settings {
    /// An error naming the field that is out of range.
    pub fn check(&self) -> Result<()> {
        let invalid = |e: FieldError| Error::Invalid(e.to_string());
        Bound::NonNegative.check("commit_s", self.commit_s).map_err(invalid)?;
        Bound::Positive.check("speed_gain", self.speed_gain).map_err(invalid)
    }
}

/// How long the agent keeps a lane change by default [s] (`Commitment`):
/// longer than a change takes (about 4 s at the expert's 1 m/s lateral rate).
/// With the expert's lateral law steering it (`COMMIT_STEER`), on two DAgger
/// bundles and the same 300 episodes, overtaking rose from 49 to 77 % and
/// from 55 to 65 % (side collisions 2 -> 6 and 2 -> 7 %), car-following held
/// and mixed moved -2 and +3 points (deploy's README).
pub const COMMIT_S: f64 = 6.0;
/// Whether the agent steers a kept lane change by the expert's lateral law
/// by default: with the model's token steering it, the same commitment
/// changed nothing (48 against 49 % in overtaking) since the changes stall
/// at low speed where the token's axis cannot ask for enough steering.
pub const COMMIT_STEER: bool = true;
/// Whether the agent gives up a committed lane change the expert would
/// give up (`Settings::commit_abort`) by default. Traced without it, every
/// side collision of two SFT bundles was a change the model had drifted
/// past the commitment point (answering `change_left` with the gap
/// blocked) that the kept change then carried into a car closing from
/// behind at 8-11 m/s.
pub const COMMIT_ABORT: bool = true;

/// A lane change the agent keeps once the model has taken the ego as far
/// into it as the expert commits (`COMMITTED_M` towards the new lane):
/// until the ego is in the lane it changes to, or `until_t`, the decoding
/// allows only that change and braking. The expert, past that point,
/// finishes the change; a model deciding afresh every 100 ms flips between
/// the change and following, so its changes stall half-way (its traced
/// overtakes sat behind the slow lead for 40 s with the passing lane free).
/// Before that point every decision is the model's own, so it can still
/// abort a change into a gap that closes; past it, with
/// `Settings::commit_abort`, a change the expert would give up on the
/// perceived scene is ruled out and the kept one ends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Commitment {
    pub maneuver: Maneuver,
    pub to_lane: usize,
    pub until_t: f64,
}

impl Commitment {
    /// The commitment a decision of `maneuver` for an ego at `ego` starts
    /// at `t` (None for a maneuver that is no lane change, short of the
    /// commitment point, or with `commit_s` 0).
    pub fn start(maneuver: Maneuver, ego: &EgoState, t: f64, commit_s: f64) -> Option<Self> {
        let to_lane = target_lane(maneuver, ego.lane)?;
        let committed = progress_towards(ego, to_lane) > COMMITTED_M;
        (commit_s > 0.0 && committed).then_some(Self {
            maneuver,
            to_lane,
            until_t: t + commit_s,
        })
    }

    /// Whether it still holds for an ego in `lane` at `t`.
    pub fn holds(&self, lane: usize, t: f64) -> bool {
        lane != self.to_lane && t < self.until_t
    }

    /// The maneuvers it rules out.
    pub fn excluded(&self) -> Vec<Maneuver> {
        Maneuver::ALL
            .iter()
            .copied()
            .filter(|&m| m != self.maneuver && m != Maneuver::Brake)
            .collect()
    }
}

impl Agent {
    /// The deployed agent of a bundle: the Int4 engine with int8 activations.
    pub fn load(bundle: &Path) -> Result<Self> {
        Self::load_method(&Bundle::open(bundle)?, Method::Int4W4a8, None, 0)
    }

    /// An agent of `method` from a bundle; `fp32` is the FP32 model
    /// directory the FP32 methods run (not in the bundle). `threads` for
    /// the engine's and the detector's pools (0: every core).
    pub fn load_method(bundle: &Bundle, method: Method, fp32: Option<&Path>, threads: usize) -> Result<Self> {
        let need_fp32 = || {
            fp32.ok_or_else(|| {
                Error::Invalid(format!(
                    "{}: needs the FP32 model directory (RUN/sft/merged)",
                    method.name()
                ))
            })
        };
        let policy = match method {
            Method::Int4W4a8 => Policy::Engine(Box::new(Engine::load_opts(
                &bundle.model(),
                Activations::Int8,
                threads,
            )?)),
            Method::Int4Exact => {
                Policy::Engine(Box::new(Engine::load_opts(&bundle.model(), Activations::F32, threads)?))
            }
            Method::Fp32Engine => Policy::Engine(Box::new(Engine::load_opts(need_fp32()?, Activations::F32, threads)?)),
            Method::Fp32Burn => {
                let device = Device::flex();
                let (_, model, tokenizer) = sft_lora::stage::load_model(need_fp32()?, &device)?;
                let grammar = Grammar::new(&tokenizer)?;
                Policy::Burn(Box::new(BurnPolicy {
                    model,
                    grammar,
                    tokenizer,
                    device,
                }))
            }
            Method::Expert => Policy::Expert,
            Method::ExpertDetector => Policy::ExpertDetector,
        };
        let detector = match method.uses_camera() {
            true => Some(DetectorEngine::new(&Detector::load(&bundle.detector())?)?),
            false => None,
        };
        let ego = EgoConfig::default();
        // With a thread count the detector keeps to it as the engine does: an
        // evaluation runs one agent per core, and agents sharing the global
        // pool would wait on each other's convolutions.
        let perception_pool = match threads {
            0 => None,
            n => Some(
                rayon::ThreadPoolBuilder::new()
                    .num_threads(n)
                    .build()
                    .map_err(|e| Error::Invalid(format!("the detector's thread pool: {e}")))?,
            ),
        };
        Ok(Self {
            method,
            policy,
            detector,
            perception_pool,
            tracker: Tracker::new(),
            spec: ControlSpec::load(&bundle.model())?,
            expert: ExpertParams::new(&ego),
            tau: ego.speed_tau_s,
            safety: None,
            settings: Settings::default(),
            commitment: None,
        })
    }

    /// The prompt the model reads (its control spec's).
    pub fn input(&self) -> InputMode {
        self.spec.input
    }

    /// Forgets the tracks: a new episode.
    pub fn reset(&mut self) {
        self.tracker = Tracker::new();
        self.commitment = None;
    }

    /// The vehicle driven: the expert methods' parameters and the speed
    /// response the safety layer brakes with (the default ego until set).
    pub fn set_vehicle(&mut self, ego: &EgoConfig) {
        self.expert = ExpertParams::new(ego);
        self.tau = ego.speed_tau_s;
    }

    /// The scene the agent perceives: detections placed on the road and tracked.
    fn perceive(&mut self, obs: &Observation) -> Result<(Vec<SceneAgent>, Vec<train_bev::Detection>, f64)> {
        let (Some(det), Some(img)) = (&self.detector, obs.image) else {
            return Err(Error::Invalid(format!(
                "{}: needs the camera frame",
                self.method.name()
            )));
        };
        let t0 = Instant::now();
        let dets = match &self.perception_pool {
            Some(pool) => pool.install(|| det.detect(img))?,
            None => det.detect(img)?,
        };
        let ms = t0.elapsed().as_secs_f64() * 1e3;
        Ok((self.tracker.update(obs.t, obs.road, obs.ego, &dets), dets, ms))
    }

    pub fn act(&mut self, obs: &Observation) -> Result<Decision> {
        let t0 = Instant::now();
        let mut times = StageTimes::default();
        let mut detections = Vec::new();
        let scene = if self.method == Method::Expert {
            None
        } else {
            let (agents, dets, ms) = self.perceive(obs)?;
            times.detect_ms = ms;
            detections = dets;
            Some(Scene {
                task: obs.task,
                ego: obs.ego.clone(),
                road: obs.road_info.clone(),
                agents,
            })
        };
        let t1 = Instant::now();
        let excluded = self.excluded(obs, scene.as_ref());
        let mut d = match &self.policy {
            Policy::Expert => self.expert_decision(obs, obs.truth),
            Policy::ExpertDetector => {
                let labels = scene.as_ref().expect("perceived").labels();
                self.expert_decision(obs, &labels)
            }
            Policy::Engine(engine) => {
                let ids = prompt_ids(&engine.tokenizer, SYSTEM, &scene_text(&scene, self.spec.input))?;
                times.scene_ms = t1.elapsed().as_secs_f64() * 1e3;
                let t2 = Instant::now();
                let (answer, _) = engine.decide_excluding(&excluded, &ids);
                times.lm_ms = t2.elapsed().as_secs_f64() * 1e3;
                self.decision_of(&engine.tokenizer.decode(&answer)?, obs.ego, obs.road_info)
            }
            Policy::Burn(b) => {
                let BurnPolicy {
                    model,
                    grammar,
                    tokenizer,
                    device,
                } = &**b;
                let ids = prompt_ids(tokenizer, SYSTEM, &scene_text(&scene, self.spec.input))?;
                times.scene_ms = t1.elapsed().as_secs_f64() * 1e3;
                let t2 = Instant::now();
                let (answer, _) = sft_lora::eval::decide_excluding(model, grammar, &excluded, &ids, device);
                times.lm_ms = t2.elapsed().as_secs_f64() * 1e3;
                self.decision_of(&tokenizer.decode(&answer)?, obs.ego, obs.road_info)
            }
        };
        if let (Some(safety), Some(scene)) = (self.safety, scene.as_ref()) {
            let keep = self.spec.steer_reference(Maneuver::KeepLane, obs.road_info, obs.ego);
            apply_safety(&mut d, &safety, scene, self.tau, keep);
        }
        if self.commitment.is_none() {
            self.commitment = Commitment::start(d.maneuver, obs.ego, obs.t, self.settings.commit_s);
        }
        if let Some(c) = self
            .commitment
            .filter(|c| self.settings.commit_steer && d.usable && d.maneuver == c.maneuver)
        {
            d.command.steer = self
                .spec
                .steer_towards_maneuver_lane(c.maneuver, obs.road_info, obs.ego);
        }
        times.total_ms = t0.elapsed().as_secs_f64() * 1e3;
        d.times = times;
        d.detections = detections;
        d.scene = scene;
        Ok(d)
    }

    /// Decodes and carries out the answers as `s` says.
    pub fn configure(&mut self, s: Settings) {
        match &mut self.policy {
            Policy::Engine(e) => {
                e.set_speed_decoding(s.speed_decoding);
                e.set_speed_gain(s.speed_gain);
            }
            Policy::Burn(b) => {
                b.grammar.set_speed_decoding(s.speed_decoding);
                b.grammar.set_speed_gain(s.speed_gain);
            }
            Policy::Expert | Policy::ExpertDetector => {}
        }
        self.settings = s;
    }

    /// The maneuvers the decoding rules out: lane changes the road has no
    /// lane for (when `lane_mask` is on), and all but a lane change under
    /// way and braking while the agent keeps that change (`commit_s`); a
    /// commitment that no longer holds ends here. With `commit_abort`, a
    /// change past the commitment point that the expert would give up on
    /// `scene` is ruled out too, and ends a commitment to it.
    fn excluded(&mut self, obs: &Observation, scene: Option<&Scene>) -> Vec<Maneuver> {
        self.commitment = self.commitment.filter(|c| c.holds(obs.ego.lane, obs.t));
        let mut out = match self.settings.lane_mask {
            true => infeasible_maneuvers(obs.ego.lane, obs.road_info.lanes),
            false => Vec::new(),
        };
        if let Some(scene) = scene.filter(|_| self.settings.commit_abort) {
            let given_up = given_up_changes(scene);
            self.commitment = self.commitment.filter(|c| !given_up.contains(&c.maneuver));
            out.extend(given_up);
        }
        if let Some(c) = &self.commitment {
            out.extend(c.excluded());
        }
        out
    }

    fn expert_decision(&self, obs: &Observation, objects: &[ObjectLabel]) -> Decision {
        let c = decide(
            &self.expert,
            &ExpertObservation {
                ego: obs.ego,
                road: obs.road_info,
                objects,
                task: obs.task,
            },
        );
        Decision {
            command: c.command(),
            maneuver: c.maneuver,
            reason: c.reason,
            answer: String::new(),
            usable: true,
            intervention: Intervention::default(),
            times: StageTimes::default(),
            detections: Vec::new(),
            scene: None,
        }
    }

    /// The command an answer stands for at the ego's speed and acceleration
    /// on this road; an unusable answer holds the speed and steers straight.
    fn decision_of(&self, text: &str, ego: &EgoState, road: &RoadInfo) -> Decision {
        match self.spec.parse(text) {
            Ok(a) => Decision {
                command: EgoCommand {
                    target_speed: self.spec.target_speed(a.speed_bin, ego),
                    steer: self.spec.steer_value(a.steer_bin, a.maneuver, road, ego),
                },
                maneuver: a.maneuver,
                reason: a.reason,
                answer: text.to_string(),
                usable: true,
                intervention: Intervention::default(),
                times: StageTimes::default(),
                detections: Vec::new(),
                scene: None,
            },
            Err(_) => Decision {
                command: EgoCommand {
                    target_speed: ego.speed,
                    steer: 0.0,
                },
                maneuver: Maneuver::KeepLane,
                reason: Reason::ClearRoad,
                answer: text.to_string(),
                usable: false,
                intervention: Intervention::default(),
                times: StageTimes::default(),
                detections: Vec::new(),
                scene: None,
            },
        }
    }
}

fn scene_text(scene: &Option<Scene>, input: InputMode) -> String {
    scene.as_ref().expect("perceived").prompt(input)
}

/// Time to collision [s] with the lead of `scene`, when closing on it.
pub fn lead_ttc(scene: &Scene) -> Option<f64> {
    let lead = scene.lead()?;
    dataset_gen::math::ttc(lead.ds - 0.5 * (lead.l + EGO_LENGTH), -lead.vs?)
}

/// The lane a lane change of `maneuver` from `lane` moves to (None for a
/// maneuver that is no lane change, or a change right from lane 0).
fn target_lane(maneuver: Maneuver, lane: usize) -> Option<usize> {
    match maneuver {
        Maneuver::ChangeLeft => Some(lane + 1),
        Maneuver::ChangeRight => lane.checked_sub(1),
        _ => None,
    }
}

/// The lane changes past the commitment point (`COMMITTED_M` towards the
/// new lane) that the expert would give up on `scene` (`Scene::gap_holds`).
pub fn given_up_changes(scene: &Scene) -> Vec<Maneuver> {
    let e = &scene.ego;
    [Maneuver::ChangeLeft, Maneuver::ChangeRight]
        .into_iter()
        .filter(|&m| {
            target_lane(m, e.lane)
                .is_some_and(|l| l < scene.road.lanes && progress_towards(e, l) > COMMITTED_M && !scene.gap_holds(l))
        })
        .collect()
}

/// The safety layer on decision `d` for `scene`: a lane change into a
/// blocked gap keeps the lane with `keep_steer` (the lane-keeping
/// steering) instead; a short time to collision or an unusable answer
/// brakes. Each decision it changes counts as one intervention, of
/// either kind or both (`Intervention`).
pub fn apply_safety(d: &mut Decision, safety: &Safety, scene: &Scene, tau: f64, keep_steer: f64) {
    let e = &scene.ego;
    if let Some(lane) = target_lane(d.maneuver, e.lane).filter(|_| safety.lane_gap) {
        if progress_towards(e, lane) < COMMITTED_M && !scene.gap_free(lane) {
            d.command.steer = keep_steer;
            d.reason = blocked(d.maneuver == Maneuver::ChangeLeft);
            d.maneuver = Maneuver::KeepLane;
            d.intervention.held_lane = true;
        }
    }
    let short = lead_ttc(scene).is_some_and(|ttc| ttc < safety.ttc_s);
    if short || !d.usable {
        let v = scene.ego.speed;
        d.command.target_speed = d.command.target_speed.min((v - safety.decel_mps2 * tau).max(0.0));
        d.maneuver = Maneuver::Brake;
        d.reason = Reason::EmergencyBraking;
        d.intervention.braked = true;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene(lead_ds: f64, lead_vs: Option<f64>) -> Scene {
        Scene {
            task: Task::Follow,
            ego: EgoState::on_straight(0.0, 1, 3.5, 20.0),
            road: RoadInfo {
                lanes: 3,
                lane_width: 3.5,
                curvature: 0.0,
            },
            agents: vec![SceneAgent {
                ds: lead_ds,
                d: 3.5,
                w: 1.9,
                l: 4.6,
                vs: lead_vs,
                vd: Some(0.0),
            }],
        }
    }

    fn decision() -> Decision {
        Decision {
            command: EgoCommand {
                target_speed: 21.0,
                steer: 0.01,
            },
            maneuver: Maneuver::Follow,
            reason: Reason::FollowingLead,
            answer: String::new(),
            usable: true,
            intervention: Intervention::default(),
            times: StageTimes::default(),
            detections: Vec::new(),
            scene: None,
        }
    }

    #[test]
    fn ttc_of_a_known_gap_and_closing_speed() {
        // 24.6 m centre to centre minus 4.6 m of half lengths: 20 m at 5 m/s closing.
        assert!((lead_ttc(&scene(24.6, Some(-5.0))).unwrap() - 4.0).abs() < 1e-9);
        assert_eq!(lead_ttc(&scene(24.6, Some(1.0))), None);
        assert_eq!(lead_ttc(&scene(24.6, None)), None);
    }

    #[test]
    fn the_safety_layer_brakes_on_a_short_ttc_or_an_unusable_answer_and_counts_it() {
        let s = Safety::default();
        let mut d = decision();
        apply_safety(&mut d, &s, &scene(24.6, Some(-5.0)), 1.0, 0.0); // TTC 4 s: no
        assert!(!d.intervention.any() && d.command.target_speed == 21.0);
        apply_safety(&mut d, &s, &scene(10.6, Some(-5.0)), 1.0, 0.0); // TTC 1.2 s: brake
        assert_eq!(
            d.intervention,
            Intervention {
                held_lane: false,
                braked: true
            }
        );
        assert_eq!(d.maneuver, Maneuver::Brake);
        assert_eq!(d.command.target_speed, 14.0);
        let mut d = decision();
        d.usable = false;
        apply_safety(&mut d, &s, &scene(60.0, Some(0.0)), 1.0, 0.0);
        assert!(d.intervention.braked && d.command.target_speed == 14.0);
    }

    /// Past the commitment point, a change into a lane with a car closing
    /// from behind within `ABORT_TTC_S` is given up; a slowly closing car, or
    /// the same car before the commitment point, leaves the change to the model.
    #[test]
    fn a_committed_change_into_a_fast_closing_gap_is_given_up() {
        let behind = |vs: f64, offset: f64| {
            let mut s = scene(60.0, Some(0.0));
            s.ego.lateral_offset = offset;
            s.agents.push(SceneAgent {
                ds: -13.0,
                d: 7.0,
                w: 1.9,
                l: 4.6,
                vs: Some(vs),
                vd: Some(0.0),
            });
            s
        };
        assert_eq!(given_up_changes(&behind(7.7, 0.8)), vec![Maneuver::ChangeLeft]);
        assert!(given_up_changes(&behind(1.0, 0.8)).is_empty(), "8.4 m closing at 1 m/s");
        assert!(given_up_changes(&behind(7.7, 0.2)).is_empty(), "not committed yet");
        // Committed to the right: the left lane's car is no concern.
        assert!(given_up_changes(&behind(7.7, -0.8)).is_empty());
    }

    #[test]
    fn the_safety_layer_holds_the_lane_instead_of_changing_into_a_blocked_gap() {
        let s = Safety::default();
        let change = |m| Decision {
            maneuver: m,
            command: EgoCommand {
                target_speed: 21.0,
                steer: 0.05,
            },
            ..decision()
        };
        // A car beside the ego in the left lane (lane 2), none on the right.
        let mut beside = scene(60.0, Some(0.0));
        beside.agents.push(SceneAgent {
            ds: -1.0,
            d: 7.0,
            w: 1.9,
            l: 4.6,
            vs: Some(0.0),
            vd: Some(0.0),
        });
        let mut d = change(Maneuver::ChangeLeft);
        apply_safety(&mut d, &s, &beside, 1.0, -0.002);
        assert_eq!(
            d.intervention,
            Intervention {
                held_lane: true,
                braked: false
            }
        );
        assert!(d.maneuver == Maneuver::KeepLane && d.reason == Reason::LeftLaneBlocked);
        assert_eq!((d.command.steer, d.command.target_speed), (-0.002, 21.0));
        let mut d = change(Maneuver::ChangeRight);
        apply_safety(&mut d, &s, &beside, 1.0, -0.002);
        assert!(
            !d.intervention.any() && d.command.steer == 0.05,
            "the right lane is free"
        );
        // Committed to the move (0.6 m over): the layer lets it go on.
        let mut over = beside.clone();
        over.ego.lateral_offset = 0.6;
        let mut d = change(Maneuver::ChangeLeft);
        apply_safety(&mut d, &s, &over, 1.0, -0.002);
        assert!(!d.intervention.any());
        // Off: no check.
        let mut d = change(Maneuver::ChangeLeft);
        let off = Safety { lane_gap: false, ..s };
        apply_safety(&mut d, &off, &beside, 1.0, -0.002);
        assert!(!d.intervention.any());
        // Both at once: a change into a blocked gap with the lead 1.2 s away.
        let mut close = beside.clone();
        close.agents[0].ds = 10.6;
        close.agents[0].vs = Some(-5.0);
        let mut d = change(Maneuver::ChangeLeft);
        apply_safety(&mut d, &s, &close, 1.0, -0.002);
        assert_eq!(
            d.intervention,
            Intervention {
                held_lane: true,
                braked: true
            }
        );
        assert_eq!((d.maneuver, d.command.steer), (Maneuver::Brake, -0.002));
    }

    #[test]
    fn a_lane_change_is_kept_from_the_commitment_point_until_the_new_lane() {
        let at = |lane: usize, lateral_offset: f64| EgoState {
            lateral_offset,
            ..EgoState::on_straight(0.0, lane, 3.5, 20.0)
        };
        assert_eq!(Commitment::start(Maneuver::Follow, &at(1, 0.8), 0.0, 4.0), None);
        assert_eq!(
            Commitment::start(Maneuver::ChangeLeft, &at(1, 0.8), 0.0, 0.0),
            None,
            "off"
        );
        assert_eq!(
            Commitment::start(Maneuver::ChangeLeft, &at(1, 0.4), 0.0, 4.0),
            None,
            "short of it"
        );
        assert_eq!(
            Commitment::start(Maneuver::ChangeLeft, &at(1, -0.8), 0.0, 4.0),
            None,
            "the other way"
        );
        assert_eq!(
            Commitment::start(Maneuver::ChangeRight, &at(0, -0.8), 0.0, 4.0),
            None,
            "no lane"
        );
        let c = Commitment::start(Maneuver::ChangeLeft, &at(1, 0.6), 10.0, 4.0).unwrap();
        assert_eq!((c.to_lane, c.until_t), (2, 14.0));
        assert!(c.holds(1, 13.9));
        assert!(!c.holds(2, 11.0), "in the new lane");
        assert!(!c.holds(1, 14.0), "time up");
        let ex = c.excluded();
        for m in [Maneuver::KeepLane, Maneuver::Follow, Maneuver::ChangeRight] {
            assert!(ex.contains(&m), "{m:?}");
        }
        assert!(!ex.contains(&Maneuver::ChangeLeft) && !ex.contains(&Maneuver::Brake));
        let r = Commitment::start(Maneuver::ChangeRight, &at(2, -0.6), 0.0, 4.0).unwrap();
        assert_eq!(r.to_lane, 1);
        assert!(r.excluded().contains(&Maneuver::ChangeLeft));
    }
}
