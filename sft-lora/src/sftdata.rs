//! `bevpilot sft-lora data`: one chat record per logged decision,
//! `{"messages": [system, user, assistant], ...structured fields}`, the user
//! message being the scene prompt and the assistant message the expert's
//! answer in control tokens. Split into train / val by the dataset's own
//! episode split (the validation episodes are held out of the detector's
//! training too, and cover every scenario).

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;

use bevpilot_core::config::variant_name;
use dataset_gen::schema::FrameRecord;
use dataset_gen::sim::expert::{decide, ExpertControl, ExpertParams, Maneuver, Reason};
use dataset_gen::sim::vehicle::VehicleParams;
use dataset_gen::sim::{Road, ScenarioKind};
use dataset_gen::Dataset;
use image::RgbImage;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use train_bev::Detect;

use crate::control::{ControlSpec, SteerFeedforward, SteerFit};
use crate::counterfactual::Closing;
use crate::error::{Error, Result};
use crate::prompt::{InputMode, Scene, PROMPT_VERSION, SYSTEM};
use crate::scenes::{gt_scene, SceneSource, Tracker};

/// At most `n` of `items`, evenly spaced over them (0 = all). A split is
/// ordered by scenario and episode: its first `n` records would be one
/// scenario's.
pub fn evenly_spaced<T: Clone>(items: &[T], n: usize) -> Vec<T> {
    if n == 0 || n >= items.len() {
        return items.to_vec();
    }
    (0..n).map(|i| items[i * items.len() / n].clone()).collect()
}

/// The steering reference: the expert's own law (its heading gain, offset
/// gain and caps) for the lane `aim` names, so the bin on 0 keeps the lane
/// (or, aiming at the maneuver's lane, changes it) as the expert would.
pub fn steer_feedforward(aim: SteerReference) -> SteerFeedforward {
    use dataset_gen::sim::expert::{K_HEADING, K_OFFSET, LAT_RATE_MAX, MAX_REL_HEADING};
    let car = VehicleParams::ego();
    SteerFeedforward {
        wheelbase_m: car.wheelbase,
        max_steer_rad: car.max_steer,
        heading_gain_per_s: K_HEADING,
        offset_gain_per_s: K_OFFSET,
        lateral_rate_max_mps: LAT_RATE_MAX,
        max_rel_heading_rad: MAX_REL_HEADING,
        towards_maneuver_lane: aim == SteerReference::ManeuverLane,
    }
}

/// The lane the steering token's reference centres on
/// (`sft-lora data --steer-reference`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SteerReference {
    /// The ego's own lane: the bin on 0 keeps the lane and a lane change is
    /// a residual. The lane changes set the axis's range, and the 1st-99th
    /// percentile range clips 23 % of the quick data's `change_left` labels
    /// at its end: the agent's lane changes start and often never cross.
    #[default]
    OwnLane,
    /// The lane the answer's maneuver aims at: the bin on 0 also changes
    /// lanes as the expert does, and no lane change is clipped; a wrong
    /// maneuver token costs a whole lane change of steering. Two SFT seeds
    /// drove worse with it on quick (deploy's README), so it is not the
    /// default.
    ManeuverLane,
}

pub const TRAIN: &str = "train.jsonl";
pub const VAL: &str = "val.jsonl";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Message {
    pub role: String,
    pub content: String,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SftRecord {
    pub messages: Vec<Message>,
    pub episode: u64,
    pub step: u32,
    pub scenario: ScenarioKind,
    pub source: SceneSource,
    pub input: InputMode,
    pub prompt_version: u32,
    pub scene: Scene,
    /// The expert's decision the answer encodes.
    pub control: ExpertControl,
    /// A counterfactual of the logged decision (`crate::counterfactual`),
    /// not a logged state; written only when it is one.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub counterfactual: bool,
}

/// How the records are made.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DataOptions {
    pub source: SceneSource,
    pub input: InputMode,
    /// Keep every `train_stride`-th decision of a training episode (its
    /// steps 0, k, 2k, ...; `sft-lora data --train-stride`): decisions 0.1 s
    /// apart are nearly the same state, so a dataset of k times the
    /// episodes at stride k covers k times the starting gaps and speeds for
    /// the same training time. The scenes are still tracked at every
    /// decision, and validation keeps all of them. No preset uses it: on
    /// quick, 240 episodes at stride 3 drove far worse, in a run that reused
    /// a base model pretrained on other records (sft-lora's README).
    /// Written only when it is not 1, so records made before it existed
    /// stay complete.
    #[serde(
        default = "bevpilot_core::config::one",
        skip_serializing_if = "bevpilot_core::config::is_one"
    )]
    pub train_stride: u32,
    /// Written only when it is not the own lane, so records made before it
    /// existed stay complete.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub steer_reference: SteerReference,
    /// Which residuals span the steering axis; written only when it is not
    /// the pooled fit, so records made before it existed stay complete.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub steer_fit: SteerFit,
    /// What the answers encode. Records written before it existed carry the
    /// logged decision, so a missing field reads as `Logged`; it is written
    /// only when it is not.
    #[serde(default = "LabelSource::logged", skip_serializing_if = "LabelSource::is_logged")]
    pub labels: LabelSource,
    /// Closing counterfactuals added to the training split (none by
    /// default); written only when on, so records made before it existed
    /// stay complete.
    #[serde(default, skip_serializing_if = "Closing::is_off")]
    pub closing: Closing,
}

/// What a record's answer encodes (`sft-lora data --labels`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LabelSource {
    /// The expert's logged decision, made on the simulator's view: true
    /// relative speeds of every vehicle in view, also one the prompt shows
    /// without a velocity (`dv ?`: a track younger than `MIN_POINTS`
    /// decisions, at an episode's start or after a lost track) and one the
    /// detector missed. At `dv ?` leads the quick data's expert, knowing
    /// the lead's speed, braked in 5.0 % of the decisions against 0.9 %
    /// elsewhere, and the agent learnt to brake hard at every unknown
    /// velocity.
    Logged,
    /// The expert's rule recomputed on the record's own scene, what the
    /// prompt shows (an unknown relative speed counts as the ego's, a missed
    /// vehicle is absent): the answer is a function of the prompt, and the
    /// rule on these scenes drives as well as on the truth (deploy's
    /// `expert_detector`). The default.
    #[default]
    Scene,
}

impl LabelSource {
    /// What records written before the option existed carry.
    fn logged() -> Self {
        Self::Logged
    }

    fn is_logged(&self) -> bool {
        *self == Self::Logged
    }
}

/// Counts, prompt lengths and the control spec of a written split.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DataStats {
    pub train: usize,
    pub val: usize,
    pub train_episodes: usize,
    pub val_episodes: usize,
    /// Validation episodes per scenario.
    pub val_episodes_by_scenario: BTreeMap<String, usize>,
    pub mean_prompt_chars: f64,
    pub mean_agents: f64,
    pub options: DataOptions,
    pub control: ControlSpec,
    /// Lateral acceleration one steering bin near 0 stands for at 30 m/s [m/s^2].
    pub steer_bin_lat_accel_mps2_at_30: f64,
    /// Maneuver counts of the training split.
    pub train_maneuvers: BTreeMap<String, usize>,
    /// Closing counterfactuals in the training split (0 in files written
    /// before they existed).
    #[serde(default)]
    pub train_counterfactuals: usize,
    /// Share of the training split's lane-change labels whose steering
    /// residual lies beyond the axis's range, clipped to an end bin (0 in
    /// files written before it existed).
    #[serde(default)]
    pub lane_changes_at_steer_end: f64,
    /// Decisions whose reason is about a lead vehicle and whose scene shows
    /// no vehicle ahead in the ego's lane, as a share of those decisions: the
    /// logged reasons on the truth (0 by construction) and the answers'
    /// reasons on the records' scenes (0 by construction with scene labels).
    pub lead_reasons_without_lead: LeadCheck,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LeadCheck {
    pub decisions: usize,
    pub labels: f64,
    pub scenes: f64,
}

/// The expert's decision a record's answer encodes (`opts.labels`): the
/// logged one of `rec`, or the rule of `params` on `scene`.
pub fn label(rec: &FrameRecord, scene: &Scene, labels: LabelSource, params: &ExpertParams) -> ExpertControl {
    match labels {
        LabelSource::Logged => rec.control,
        // Rounded as the logs are.
        LabelSource::Scene => scene.observed(|obs| decide(params, obs).rounded()),
    }
}

/// The chat record of one decision: the scene's prompt, the expert's
/// decision ([`label`]) as the answer.
pub fn record(
    rec: &FrameRecord,
    scene: Scene,
    opts: &DataOptions,
    spec: &ControlSpec,
    params: &ExpertParams,
) -> SftRecord {
    let control = label(rec, &scene, opts.labels, params);
    let msg = |role: &str, content: String| Message {
        role: role.into(),
        content,
    };
    SftRecord {
        messages: vec![
            msg("system", SYSTEM.into()),
            msg("user", scene.prompt(opts.input)),
            // Against the scene's ego: a counterfactual's may differ from the log's.
            msg("assistant", spec.encode(&control, &scene.ego, &scene.road)),
        ],
        episode: rec.episode,
        step: rec.step,
        scenario: rec.scenario,
        source: opts.source,
        input: opts.input,
        prompt_version: PROMPT_VERSION,
        scene,
        control,
        counterfactual: false,
    }
}

/// Scenes of every logged decision, in log order.
pub fn scenes(
    ds: &Dataset,
    logs: &[FrameRecord],
    detector: Option<&dyn Detect>,
    source: SceneSource,
) -> Result<Vec<Scene>> {
    match source {
        SceneSource::Gt => Ok(logs.iter().map(gt_scene).collect()),
        SceneSource::Detector => {
            let det = detector.ok_or_else(|| {
                Error::Invalid("scenes from the detector need a trained detector (or use --scenes gt)".into())
            })?;
            let roads: BTreeMap<u64, Road> = ds.episodes()?.into_iter().map(|e| (e.episode, e.road)).collect();
            let mut out = Vec::with_capacity(logs.len());
            let mut tracker: Option<(u64, Tracker)> = None;
            for chunk in logs.chunks(32) {
                let imgs: Vec<RgbImage> = chunk
                    .par_iter()
                    .map(|r| train_bev::data::read_png(&ds.log_image(r)))
                    .collect::<std::result::Result<_, _>>()?;
                let refs: Vec<&RgbImage> = imgs.iter().collect();
                let detected = det.detect_frames(&refs)?;
                if detected.len() != refs.len() {
                    return Err(Error::Invalid(format!(
                        "the detector gave {} detection lists for {} frames",
                        detected.len(),
                        refs.len()
                    )));
                }
                for (rec, dets) in chunk.iter().zip(detected) {
                    let road = roads.get(&rec.episode).ok_or_else(|| {
                        Error::Invalid(format!("episode {} is not in {}", rec.episode, ds.dir.display()))
                    })?;
                    if tracker.as_ref().is_none_or(|(e, _)| *e != rec.episode) {
                        tracker = Some((rec.episode, Tracker::new()));
                    }
                    let (_, tr) = tracker.as_mut().expect("set above");
                    let agents = tr.update(rec.t, road, &rec.ego, &dets);
                    out.push(Scene {
                        agents,
                        ..gt_scene(rec)
                    });
                }
            }
            Ok(out)
        }
    }
}

/// Lead-related reasons.
fn about_a_lead(r: Reason) -> bool {
    matches!(
        r,
        Reason::FollowingLead | Reason::LeadBraking | Reason::LeadSlower | Reason::KeepingDistance
    )
}

/// Which of a counterfactual's answers join the training split.
#[derive(Debug, Clone, Copy)]
enum Keep {
    /// Any that keeps to its lane.
    LaneKeeping,
    /// Any at all.
    Any,
    /// `brake` alone.
    Brake,
}

impl Keep {
    fn keeps(self, m: Maneuver) -> bool {
        match self {
            Keep::LaneKeeping => !m.is_lane_change(),
            Keep::Any => true,
            Keep::Brake => m == Maneuver::Brake,
        }
    }
}

/// The records of the dataset's training and validation episodes (its
/// `split`: the validation episodes are the ones the detector never trained
/// on), the control spec fitted on the training decisions, and the lead check.
pub fn build(
    ds: &Dataset,
    detector: Option<&dyn Detect>,
    opts: &DataOptions,
) -> Result<(Vec<SftRecord>, Vec<SftRecord>, ControlSpec, LeadCheck)> {
    let logs = ds.logs()?;
    let held = ds.val_episodes()?;
    // The speed token is the change from the current speed (the prompt
    // carries no acceleration to hold); the steering's reference follows the
    // road with the ego car.
    let refs = ControlSpec {
        hold_accel_s: 0.0,
        steer_feedforward: Some(steer_feedforward(opts.steer_reference)),
        input: opts.input,
        ..ControlSpec::default()
    };
    // The steering bins span the training data's residuals.
    let steers: Vec<(Maneuver, f64)> = logs
        .iter()
        .filter(|r| !held.contains(&r.episode))
        .map(|r| {
            let m = r.control.maneuver;
            (m, r.control.steer - refs.steer_reference(m, &r.road, &r.ego))
        })
        .collect();
    let spec = ControlSpec {
        steer: ControlSpec::fit(&steers, opts.steer_fit).steer,
        ..refs
    };
    let scenes = scenes(ds, &logs, detector, opts.source)?;
    let params = ExpertParams::new(&ds.manifest.config.sim.ego);
    let (mut n, mut no_label) = (0usize, 0usize);
    let (mut answered, mut no_scene) = (0usize, 0usize);
    let (mut train, mut val) = (Vec::new(), Vec::new());
    // The logged decision is of the logged state: a counterfactual is
    // labelled by the rule on its own scene.
    let by_rule = DataOptions {
        labels: LabelSource::Scene,
        ..*opts
    };
    for (rec, scene) in logs.iter().zip(scenes) {
        // The lead check: the logged reasons against the truth (every
        // decision), the answers' against the records' scenes.
        if about_a_lead(rec.control.reason) {
            n += 1;
            no_label += usize::from(gt_scene(rec).lead().is_none());
        }
        let held_out = held.contains(&rec.episode);
        if !held_out && rec.step % opts.train_stride.max(1) != 0 {
            continue;
        }
        let r = record(rec, scene, opts, &spec, &params);
        if about_a_lead(r.control.reason) {
            answered += 1;
            no_scene += usize::from(r.scene.lead().is_none());
        }
        if held_out {
            val.push(r);
            continue;
        }
        // A lane-change decision gets a pass-braking draw alone, kept where
        // the rule brakes; only a cleared lane's and a passing threshold's
        // may answer a lane change (`crate::counterfactual`).
        let (c, (episode, step)) = (&opts.closing, (rec.episode, rec.step));
        let made: Vec<(Scene, Keep)> = match r.control.maneuver.is_lane_change() {
            true => c
                .pass_brake(&r.scene, episode, step)
                .map(|s| (s, Keep::Brake))
                .into_iter()
                .collect(),
            false => {
                let lane_keeping = c
                    .scenes(&r.scene, episode, step)
                    .into_iter()
                    .map(|s| (s, Keep::LaneKeeping));
                let cleared = c.cleared(&r.scene, episode, step);
                let passing = c.passing(&r.scene, episode, step);
                let any = cleared.into_iter().chain(passing).map(|s| (s, Keep::Any));
                lane_keeping.chain(any).collect()
            }
        };
        train.push(r);
        for (cf, keep) in made {
            let r = SftRecord {
                counterfactual: true,
                ..record(rec, cf, &by_rule, &spec, &params)
            };
            if keep.keeps(r.control.maneuver) {
                train.push(r);
            }
        }
    }
    let check = LeadCheck {
        decisions: n,
        labels: no_label as f64 / n.max(1) as f64,
        scenes: no_scene as f64 / answered.max(1) as f64,
    };
    Ok((train, val, spec, check))
}

/// Writes `train.jsonl`, `val.jsonl`, `control.json` and `stats.json` into `dir`.
pub fn write(
    dir: &Path,
    train: &[SftRecord],
    val: &[SftRecord],
    opts: &DataOptions,
    spec: &ControlSpec,
    lead: LeadCheck,
) -> Result<DataStats> {
    std::fs::create_dir_all(dir).map_err(crate::error::io_at(dir))?;
    bevpilot_core::io::write_atomic(&dir.join(TRAIN), &bevpilot_core::io::jsonl(train))?;
    bevpilot_core::io::write_atomic(&dir.join(VAL), &bevpilot_core::io::jsonl(val))?;
    spec.save(dir)?;
    let episodes = |v: &[SftRecord]| v.iter().map(|r| r.episode).collect::<BTreeSet<_>>();
    let mut by_scenario = BTreeMap::new();
    for (e, s) in val.iter().map(|r| (r.episode, r.scenario)).collect::<BTreeSet<_>>() {
        let _ = e;
        *by_scenario.entry(variant_name(&s)).or_insert(0) += 1;
    }
    let all: Vec<&SftRecord> = train.iter().chain(val).collect();
    let n = all.len().max(1) as f64;
    let ego = VehicleParams::ego();
    let stats = DataStats {
        train: train.len(),
        val: val.len(),
        train_episodes: episodes(train).len(),
        val_episodes: episodes(val).len(),
        val_episodes_by_scenario: by_scenario,
        mean_prompt_chars: all.iter().map(|r| r.messages[1].content.len() as f64).sum::<f64>() / n,
        mean_agents: all.iter().map(|r| r.scene.agents.len() as f64).sum::<f64>() / n,
        options: *opts,
        control: *spec,
        steer_bin_lat_accel_mps2_at_30: spec.steer_lat_accel_step(30.0, ego.wheelbase, ego.max_steer),
        train_maneuvers: maneuver_counts(train),
        train_counterfactuals: train.iter().filter(|r| r.counterfactual).count(),
        lane_changes_at_steer_end: lane_changes_at_steer_end(train, spec),
        lead_reasons_without_lead: lead,
    };
    bevpilot_core::io::write_json(&dir.join("stats.json"), &stats)?;
    Ok(stats)
}

/// The records whose label changes lanes.
fn lane_changes(records: &[SftRecord]) -> impl Iterator<Item = &SftRecord> {
    records.iter().filter(|r| r.control.maneuver.is_lane_change())
}

/// Share of the lane-change labels in `records` whose steering residual
/// lies beyond the axis's range (the token clips it to an end bin).
pub fn lane_changes_at_steer_end(records: &[SftRecord], spec: &ControlSpec) -> f64 {
    let changes: Vec<&SftRecord> = lane_changes(records).collect();
    let clipped = changes
        .iter()
        .filter(|r| spec.steer_clipped(r.control.steer, r.control.maneuver, &r.scene.road, &r.scene.ego))
        .count();
    clipped as f64 / changes.len().max(1) as f64
}

/// Maneuver counts of a split, for the command's summary.
pub fn maneuver_counts(records: &[SftRecord]) -> BTreeMap<String, usize> {
    let mut m = BTreeMap::new();
    for r in records {
        *m.entry(variant_name(&r.control.maneuver)).or_insert(0) += 1;
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;
    use dataset_gen::schema::{EgoState, RoadInfo};
    use dataset_gen::sim::scenario::EgoConfig;
    use dataset_gen::sim::{Observation, Task};

    /// With the lane-centring reference, keeping the lane and changing it
    /// are the bin on 0: the expert's steering equals the reference under
    /// its maneuver wherever in the lane the ego is and however it is turned
    /// (the stuck-on-the-line state of a stalled lane change included). A
    /// change the road has no lane for aims at the ego's own lane.
    #[test]
    fn the_steering_reference_is_the_expert_s_lane_keeping() {
        let spec = ControlSpec {
            steer_feedforward: Some(steer_feedforward(SteerReference::ManeuverLane)),
            ..ControlSpec::default()
        };
        let params = ExpertParams::new(&EgoConfig::default());
        let decide_on = |ego: &EgoState, road: &RoadInfo, task: Task| {
            decide(
                &params,
                &Observation {
                    ego,
                    road,
                    objects: &[],
                    task,
                },
            )
        };
        for curvature in [0.0, -0.00153, 0.002] {
            let road = RoadInfo {
                lanes: 3,
                lane_width: 3.5,
                curvature,
            };
            for lateral_offset in [-1.68, -0.5, 0.0, 0.37, 1.2] {
                for heading in [-2.0, 0.0, 1.5] {
                    let ego = EgoState {
                        lateral_offset,
                        heading,
                        ..EgoState::on_straight(100.0, 1, 3.5, 14.1)
                    };
                    for (task, m) in [
                        (Task::KeepLane, Maneuver::KeepLane),
                        (Task::ChangeLane { to: 2 }, Maneuver::ChangeLeft),
                        (Task::ChangeLane { to: 0 }, Maneuver::ChangeRight),
                    ] {
                        let c = decide_on(&ego, &road, task);
                        assert_eq!(c.maneuver, m, "{task:?}");
                        let reference = spec.steer_reference(m, &road, &ego);
                        assert!(
                            (c.steer - reference).abs() < 1e-12,
                            "{m:?} offset {lateral_offset} heading {heading}: expert {} reference {reference}",
                            c.steer
                        );
                        assert_eq!(spec.steer_bin(c.steer, m, &road, &ego), spec.steer.bins / 2);
                    }
                }
            }
            // Stuck on the lane line, parallel to it: the reference steers back in.
            let stuck = EgoState {
                lateral_offset: -1.63,
                ..EgoState::on_straight(100.0, 2, 3.5, 14.1)
            };
            let straight = RoadInfo { curvature: 0.0, ..road };
            assert!(spec.steer_reference(Maneuver::KeepLane, &straight, &stuck) > 0.02);
            // A change to the left from the lane's centre steers left; in
            // the leftmost lane the same answer keeps the lane.
            let centred = EgoState::on_straight(100.0, 1, 3.5, 20.0);
            let keep = spec.steer_reference(Maneuver::KeepLane, &road, &centred);
            assert!(spec.steer_reference(Maneuver::ChangeLeft, &road, &centred) - keep > 0.01);
            let leftmost = EgoState { lane: 2, ..centred };
            assert_eq!(
                spec.steer_reference(Maneuver::ChangeLeft, &road, &leftmost),
                spec.steer_reference(Maneuver::KeepLane, &road, &leftmost)
            );
        }
    }

    /// A freshly generated tiny dataset (and the directory holding it).
    fn tiny_dataset() -> (tempfile::TempDir, Dataset) {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dataset_gen::DatasetConfig::preset(bevpilot_core::Preset::Tiny);
        dataset_gen::generate(&cfg, dir.path(), None, false).unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        (dir, ds)
    }

    /// Every decision, scenes from the labels, the BEV prompt.
    fn gt_options(steer_reference: SteerReference) -> DataOptions {
        DataOptions {
            source: SceneSource::Gt,
            input: InputMode::Bev,
            train_stride: 1,
            steer_reference,
            steer_fit: SteerFit::Pooled,
            labels: LabelSource::Logged,
            closing: Closing::default(),
        }
    }

    /// On the tiny preset's drives (lane changes included), every
    /// lane-change label sits inside the fitted steering axis, and the bin on
    /// 0 is fine enough to hold a lane (issue's 0.1 m/s^2 at 30 m/s).
    #[test]
    fn lane_changes_sit_inside_the_steering_axis() {
        let (_dir, ds) = tiny_dataset();
        let opts = gt_options(SteerReference::ManeuverLane);
        let (train, _, spec, _) = build(&ds, None, &opts).unwrap();
        let changes = lane_changes(&train).count();
        assert!(changes > 10, "the tiny drives change lanes: {changes}");
        assert_eq!(lane_changes_at_steer_end(&train, &spec), 0.0);
        let ego = VehicleParams::ego();
        assert!(spec.steer_lat_accel_step(30.0, ego.wheelbase, ego.max_steer) <= 0.1);
        // The own-lane reference's pooled fit clips some at its range.
        let own = DataOptions {
            steer_reference: SteerReference::OwnLane,
            ..opts
        };
        let (train, _, pooled, _) = build(&ds, None, &own).unwrap();
        assert!(lane_changes_at_steer_end(&train, &pooled) > 0.0);
        // Fitted per maneuver, lane changes are the residuals' widest
        // spread: the axis widens to their 99th percentile and compands
        // more, so they fit and the bin on 0 stays as fine.
        let per_maneuver = DataOptions {
            steer_fit: SteerFit::PerManeuver,
            ..own
        };
        let (train, _, own_spec, _) = build(&ds, None, &per_maneuver).unwrap();
        assert!(own_spec.steer.range > 1.5 * spec.steer.range, "{:?}", own_spec.steer);
        let clipped = lane_changes_at_steer_end(&train, &own_spec);
        // At most the top 1 % of each maneuver's and one more: 2 of the 21.
        assert!(clipped <= 0.1, "{clipped} of the lane changes clipped");
        assert!(own_spec.steer_lat_accel_step(30.0, ego.wheelbase, ego.max_steer) <= 0.1);
    }

    /// A stride keeps steps 0, k, 2k, ... of every training episode, the
    /// same records as without it, and leaves validation whole.
    #[test]
    fn a_training_stride_keeps_every_kth_training_decision() {
        let (_dir, ds) = tiny_dataset();
        let all = gt_options(SteerReference::OwnLane);
        let (train, val, ..) = build(&ds, None, &all).unwrap();
        let (strided, val3, ..) = build(&ds, None, &DataOptions { train_stride: 3, ..all }).unwrap();
        let kept: Vec<SftRecord> = train.iter().filter(|r| r.step % 3 == 0).cloned().collect();
        assert!(!val.is_empty() && kept.len() * 2 < train.len());
        assert_eq!(strided, kept);
        assert_eq!(val3, val);
        // Records made before the stride existed read as stride 1.
        let old: DataOptions = serde_json::from_str(r#"{"source":"gt","input":"bev"}"#).unwrap();
        assert_eq!(old, all);
        let json = serde_json::to_string(&all).unwrap();
        assert!(
            ["train_stride", "steer_reference", "steer_fit", "labels"]
                .iter()
                .all(|k| !json.contains(k)),
            "{json}"
        );
    }

    /// Closing counterfactuals join the training split only, right after
    /// the decision they change, labelled by the rule on their own scene:
    /// a lead closing within 5 s, which the expert brakes for, and never a
    /// lane change; every logged record stays as it was.
    #[test]
    fn closing_counterfactuals_add_braking_states_to_training_only() {
        let (_dir, ds) = tiny_dataset();
        let plain = DataOptions {
            labels: LabelSource::Scene,
            ..gt_options(SteerReference::OwnLane)
        };
        let with = DataOptions {
            closing: Closing {
                share: 0.5,
                ..Closing::default()
            },
            ..plain
        };
        let (train, val, spec, _) = build(&ds, None, &plain).unwrap();
        let (train_c, val_c, spec_c, _) = build(&ds, None, &with).unwrap();
        assert_eq!((val_c, spec_c), (val, spec));
        let (cf, logged): (Vec<SftRecord>, Vec<SftRecord>) = train_c.iter().cloned().partition(|r| r.counterfactual);
        assert_eq!(logged, train);
        assert!(
            cf.len() * 10 > train.len() && cf.len() < train.len(),
            "{} of {}",
            cf.len(),
            train.len()
        );
        let params = ExpertParams::new(&ds.manifest.config.sim.ego);
        let logs = ds.logs().unwrap();
        let mut slower = 0;
        for r in &cf {
            let rec = logs
                .iter()
                .find(|l| (l.episode, l.step) == (r.episode, r.step))
                .unwrap();
            assert_eq!(r.control, label(rec, &r.scene, LabelSource::Scene, &params));
            assert!(!r.control.maneuver.is_lane_change(), "{:?}", r.control);
            let (lead, gap) = r.scene.neighbour(r.scene.ego.lane, true).unwrap();
            assert!(gap <= crate::counterfactual::TTC_S.1 * -lead.vs.unwrap() + 1e-9 || gap < 2.0 + 1e-9);
            slower += usize::from(r.control.target_speed < r.scene.ego.speed);
        }
        assert!(slower * 10 >= cf.len() * 9, "{slower} of {} slow down", cf.len());
        // The same draw in a neighbouring lane: mostly not a braking state.
        let side = DataOptions {
            closing: Closing {
                share: 0.0,
                side_share: 0.5,
                ..Closing::default()
            },
            ..plain
        };
        let (train_s, ..) = build(&ds, None, &side).unwrap();
        let side: Vec<&SftRecord> = train_s.iter().filter(|r| r.counterfactual).collect();
        let brake = side.iter().filter(|r| r.control.maneuver == Maneuver::Brake).count();
        assert!(
            side.len() * 20 > train.len() && brake * 4 < side.len(),
            "{brake} of {} brake",
            side.len()
        );
        // The stage's record names the option only when it is on.
        assert!(!serde_json::to_string(&plain).unwrap().contains("closing"));
        let back: DataOptions = serde_json::from_str(&serde_json::to_string(&with).unwrap()).unwrap();
        assert_eq!(back, with);
    }

    /// Pass-braking counterfactuals come from lane-change decisions alone
    /// and answer `brake`, labelled by the rule on their own scene.
    #[test]
    fn pass_braking_counterfactuals_brake_where_the_expert_changed_lanes() {
        let (_dir, ds) = tiny_dataset();
        let opts = DataOptions {
            labels: LabelSource::Scene,
            closing: Closing {
                pass_brake_share: 1.0,
                ..Closing::default()
            },
            ..gt_options(SteerReference::OwnLane)
        };
        let (train, ..) = build(&ds, None, &opts).unwrap();
        let params = ExpertParams::new(&ds.manifest.config.sim.ego);
        let logs = ds.logs().unwrap();
        let cf: Vec<&SftRecord> = train.iter().filter(|r| r.counterfactual).collect();
        assert!(!cf.is_empty(), "the tiny drives change lanes behind a lead");
        for r in cf {
            let rec = logs
                .iter()
                .find(|l| (l.episode, l.step) == (r.episode, r.step))
                .unwrap();
            let original = train
                .iter()
                .find(|o| !o.counterfactual && (o.episode, o.step) == (r.episode, r.step));
            assert!(original.unwrap().control.maneuver.is_lane_change());
            assert_eq!(r.control, label(rec, &r.scene, LabelSource::Scene, &params));
            assert_eq!(r.control.maneuver, Maneuver::Brake);
        }
    }

    /// An ego-speed counterfactual's answer is encoded against its own
    /// ego: the speed token is the change from the speed its prompt shows.
    #[test]
    fn speed_counterfactuals_encode_against_their_own_ego() {
        let (_dir, ds) = tiny_dataset();
        let opts = DataOptions {
            labels: LabelSource::Scene,
            closing: Closing {
                speed_share: 1.0,
                ..Closing::default()
            },
            ..gt_options(SteerReference::OwnLane)
        };
        let (train, _, spec, _) = build(&ds, None, &opts).unwrap();
        let logs = ds.logs().unwrap();
        let mut moved = 0;
        for r in train.iter().filter(|r| r.counterfactual) {
            let rec = logs
                .iter()
                .find(|l| (l.episode, l.step) == (r.episode, r.step))
                .unwrap();
            let answer = spec.encode(&r.control, &r.scene.ego, &r.scene.road);
            assert_eq!(r.messages[2].content, answer);
            moved += usize::from(answer != spec.encode(&r.control, &rec.ego, &rec.road));
        }
        assert!(moved > 0, "some speed draws move the answer's tokens");
    }

    /// Scene labels are the expert's rule on what the prompt shows: on the
    /// truth's scenes they are the logged decisions, and a lead without a
    /// tracked velocity counts as moving at the ego's speed, where the
    /// logged decision knew it closes and decided otherwise.
    #[test]
    fn scene_labels_are_the_rule_on_the_prompt_s_scene() {
        let (_dir, ds) = tiny_dataset();
        let logged = gt_options(SteerReference::OwnLane);
        let scene = DataOptions {
            labels: LabelSource::Scene,
            ..logged
        };
        let (train, val, ..) = build(&ds, None, &logged).unwrap();
        let (train_s, val_s, ..) = build(&ds, None, &scene).unwrap();
        assert_eq!(train_s, train);
        assert_eq!(val_s, val);
        let logs = ds.logs().unwrap();
        let params = ExpertParams::new(&ds.manifest.config.sim.ego);
        let mut closing = 0;
        for rec in &logs {
            let mut unknown = gt_scene(rec);
            let Some(lead) = unknown.lead().copied() else { continue };
            unknown.agents.iter_mut().for_each(|a| (a.vs, a.vd) = (None, None));
            let mut same_speed = unknown.clone();
            same_speed
                .agents
                .iter_mut()
                .for_each(|a| (a.vs, a.vd) = (Some(0.0), Some(0.0)));
            let c = label(rec, &unknown, LabelSource::Scene, &params);
            assert_eq!(c, label(rec, &same_speed, LabelSource::Scene, &params));
            assert!(unknown.prompt(InputMode::Bev).contains("dv ?"));
            // A closing lead the label no longer knows of changes the answer.
            closing += usize::from(lead.vs.unwrap() < -2.0 && c != rec.control);
        }
        assert!(closing > 0, "the tiny drives close on a lead");
    }
}
