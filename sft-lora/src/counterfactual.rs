//! Closing counterfactuals (`sft-lora data --closing-share p`): for a share
//! `p` of the training decisions with a tracked lead in the ego's lane, one
//! more record of the same state with that lead moved closer and made
//! slower, so it closes on the ego at a short time to collision, labelled
//! by the expert's rule on the changed scene (the labels are a function of
//! the scene, `LabelSource::Scene`). The expert's own drives hardly hold
//! such states (on quick 0.9 % of the training decisions close with a time
//! to collision under 4 s), and the agent, which brakes later than the
//! expert, meets them for seconds before every rear-end; as in the
//! perturbations ChauffeurNet synthesizes (Bansal et al. 2018), the state
//! is made rather than driven to. Only the longitudinal answer is taught:
//! a counterfactual whose decision changes lanes, or whose original did, is
//! left out, since on-policy lane-change labels close behind a slow lead
//! (DAgger's) taught the model to brake whenever it changes lanes.
//!
//! Threshold counterfactuals (`--threshold-share p`) draw the same lead
//! closing at a longer time to collision, 5-10 s (slower where its gap
//! is too short for the drawn time), where the expert's
//! braking threshold (an IDM deceleration beyond `BRAKE_DECEL`) falls
//! between `brake` and `follow` with the ego's speed and the gap. The
//! closing draws (under 5 s) brake almost always, and the expert's drives
//! hold few decisions near the threshold (on quick 81 of the 1755 training
//! decisions closing at 5-10 s brake), so a model taught by them brakes by
//! the time to collision alone: on the quick defaults' validation split 10
//! of the 24 braking decisions, all closing at 5.8-9.2 s, answered
//! `follow`, and 11 following decisions at 5-10 s answered `brake`.
//!
//! Passing-threshold counterfactuals (`--passing-share p`) do the same for
//! the start of a pass: an overtaking decision in the lane to return to,
//! behind a tracked lead, gets the lead's speed drawn within
//! `PASSING_SPREAD_MPS` of the expert's passing threshold (the set speed
//! less `PASS_MARGIN_MPS`), so the same state is labelled a pass (or a wait
//! for the passing lane) below it and `follow` above it. Without them, on
//! the quick defaults' validation split, 113 of 300 decisions of one
//! overtaking episode, following a lead 55-68 m ahead that drives 3-4 m/s
//! above the threshold, answered `change_left` (93 on a second seed; 68
//! with them at 0.1).
//!
//! Ego-speed counterfactuals (`--speed-share p`) teach what the ego's own
//! speed does to the answer: for a share `p` of the training decisions,
//! the same state with the ego's speed drawn within `SPEED_SPREAD_MPS` of
//! its own (at least `MIN_EGO_SPEED_MPS`), every other vehicle's speed over
//! the ground kept. The expert's drives tie the ego's speed to the scene
//! (it follows at its desired gap, and passes without slowing), while the
//! agent meets the same scenes faster or slower: on the quick defaults'
//! validation split a pass started at 9.7 m/s against a set 27.6 got +0.8
//! m/s where the expert asks for +2.0; and a model trained with the
//! threshold draws braked at -4.4 m/s^2 at 13 m/s behind a lead 26 m ahead
//! closing at 4.4 m/s (the expert: -2.2) but at -2.8 at 19 m/s behind one
//! 29 m ahead closing at 3.2 (the expert: -3.3).
//!
//! Pass-braking counterfactuals (`--pass-brake-share p`) give the
//! lane-change decisions the ego lane's closing draw, and keep it only
//! where the expert's rule answers `brake`: the expert brakes for a lead
//! closing fast whatever lane it is moving to (its deceleration is the
//! least of IDM's behind the nearest vehicle ahead in its lane and in the
//! lane it moves to), while every other draw skips a lane-change decision.
//! Without them, on a second held-out dataset (11100 decisions), 11 of the
//! 49 braking decisions were passes the model started (`change_left`)
//! where the expert braked for a braking lead. Measured at 0.3 (under the
//! expert's earlier rule, IDM behind the nearer of those two leads) they taught
//! braking in general rather than those states (see [`PASS_BRAKE_SHARE`]),
//! so they are off.
//!
//! Cleared-lane counterfactuals (`--cleared-share p`) teach the start of a
//! pass: for a share `p` of the overtaking decisions in the lane to return
//! to, behind a tracked lead worth passing with a vehicle in the passing
//! lane, one more record of the same state with the passing lane emptied,
//! labelled by the rule (mostly `change_left`, left lane free). The expert
//! pulls out as soon as a slow lead comes into view with the passing lane
//! free, so its drives hold that state only for the first steps of a pass
//! (on quick 14 logged training records), while an agent that has slowed
//! behind the lead meets it for the rest of the episode.

use bevpilot_core::config::Bound;
use dataset_gen::sim::expert::{passing_lane, PASS_MARGIN_MPS};
use dataset_gen::sim::neighbours::occupies;
use dataset_gen::sim::Task;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::prompt::{Scene, SceneAgent};

/// The share `sft-lora data` draws by default. On quick (2335
/// counterfactuals beside 20400 logged training decisions, 197 of which
/// brake) the SFT agent drove 91 / 82 / 95 % with collisions 0 / 6 / 0 %
/// against 77 / 82 / 85 % and 10 / 15 / 7 % without (the same data, base,
/// seed and 300 episodes; deploy's README), and no episode ended in a
/// rear-end.
pub const CLOSING_SHARE: f64 = 0.15;
/// The neighbouring lanes' and the cleared lane's shares `sft-lora data`
/// draws by default. On quick, beside the closing share, the SFT agent
/// drove 92 / 88 / 95 % with collisions 0 / 4 / 1 % on seed 0 and
/// 99 / 93 / 90 % with 0 / 6 / 1 % on seed 1, where each alone left one
/// seed's overtakes unfinished (deploy's README).
pub const SIDE_SHARE: f64 = 0.15;
/// See [`SIDE_SHARE`].
pub const CLEARED_SHARE: f64 = 0.5;
/// The threshold draws' share `sft-lora data` draws by default: none. At
/// 0.1 on quick (1539 more records, 528 of them `brake`; the defaults'
/// data, base and seed otherwise) the same 10 of the 24 braking decisions
/// answered `follow` while 38 following ones answered `brake` (11
/// without): macro maneuver 85.1 against 84.3 %, speed MAE 0.376 against
/// 0.366 m/s (car following 0.395 against 0.321), closed loop 99 / 92 /
/// 94 % with collisions 0 / 6 / 1 % against 100 / 96 / 92 % and 0 / 4 /
/// 1 %.
pub const THRESHOLD_SHARE: f64 = 0.0;
/// The passing-threshold draws' share `sft-lora data` draws by default.
/// Alone at 0.1 on quick (279 more records, 248 of them `follow`; the
/// earlier defaults' data, base and seed otherwise) the episode's wrong
/// passes fell from 113 to 68 and the speed MAE to 0.344 m/s (copy 0.347;
/// 0.366 without), but macro maneuver accuracy to 81.4 % (`brake` 12 of 24,
/// `change_right` 78.2 %) and the closed loop to 95 / 91 / 93 % with
/// collisions 0 / 5 / 0 %; beside the ego-speed draws see [`SPEED_SHARE`].
pub const PASSING_SHARE: f64 = 0.1;
/// The ego-speed draws' share `sft-lora data` draws by default. At 0.05
/// beside the passing draws at 0.1 (894 more records) on quick: macro
/// maneuver 79.1 %, speed MAE 0.337 m/s, closed loop 100 / 96 / 95 % with
/// collisions 0 / 0 / 0 % on SFT seed 0 (a whole pipeline run reproduced
/// it byte for byte, 37.0 minutes through `quantize-gptq`), and macro
/// 89.2 %, speed MAE 0.350 m/s, closed loop 100 / 98 / 92 % with
/// collisions 0 / 1 / 0 % on seed 1; without either draw 100 / 96 / 92 %
/// with 0 / 4 / 1 % (seed 0).
pub const SPEED_SHARE: f64 = 0.05;
/// The pass-braking draws' share `sft-lora data` draws by default: none.
/// At 0.3 beside the defaults on quick (291 more records, all `brake`;
/// the same data, base and seed otherwise, on an AVX2 machine, under the
/// expert's earlier nearer-lead rule) the split's
/// braking decisions answered `brake` 21 of 25 times against 16, but 84
/// following ones did against 19: macro maneuver 85.4 against 86.4 %,
/// speed MAE 0.439 against 0.391 m/s, closed loop 97 / 85 / 89 % with
/// collisions 0 / 3 / 0 % against 96 / 84 / 92 % and 0 / 7 / 1 %; on the
/// second held-out set `brake` 31 of 49 against 22, following decisions
/// braking 358 against 141, and 7 braking decisions answered `change_left`
/// against 2.
pub const PASS_BRAKE_SHARE: f64 = 0.0;
/// How far from its own speed an ego-speed counterfactual's ego speed is
/// drawn, on either side [m/s].
pub const SPEED_SPREAD_MPS: f64 = 5.0;
/// How far from the expert's passing threshold a passing counterfactual's
/// lead speed is drawn, on either side [m/s].
pub const PASSING_SPREAD_MPS: f64 = 4.0;
/// Closing speeds a counterfactual lead draws from [m/s].
pub const CLOSING_MPS: (f64, f64) = (2.0, 10.0);
/// Times to collision a counterfactual lead draws from [s].
pub const TTC_S: (f64, f64) = (0.8, 5.0);
/// Times to collision a threshold counterfactual's lead draws from [s].
pub const THRESHOLD_TTC_S: (f64, f64) = (5.0, 10.0);
/// Shortest bumper gap a counterfactual places the lead at [m].
pub const MIN_GAP_M: f64 = 2.0;
/// Slowest ego a counterfactual is made for [m/s]: below it no lead can
/// close by the smallest closing speed without moving backwards.
pub const MIN_EGO_SPEED_MPS: f64 = CLOSING_MPS.0 + 1.0;

/// How many counterfactuals the training split gets.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Closing {
    /// Share of the eligible training decisions given one with the lead in
    /// the ego's lane closing [0, 1] (0: none).
    pub share: f64,
    /// Share given one with the nearest vehicle ahead in a neighbouring
    /// lane closing instead [0, 1] (0: none): the same draw in the lane
    /// beside, which the expert does not brake for, so the model learns
    /// which lane's closing means braking. Written only when on, so
    /// records made before it existed stay complete.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub side_share: f64,
    /// Share of the overtaking decisions waiting behind a lead worth
    /// passing given one with the passing lane cleared [0, 1] (0: none;
    /// [`Closing::cleared`]). Written only when on.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub cleared_share: f64,
    /// Share given one with the lead in the ego's lane closing at a time
    /// to collision in `THRESHOLD_TTC_S` [0, 1] (0: none), near the
    /// expert's braking threshold. Written only when on.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub threshold_share: f64,
    /// Share of the overtaking decisions behind a tracked lead in the lane
    /// to return to given one with the lead's speed near the passing
    /// threshold [0, 1] (0: none; [`Closing::passing`]). Written only when on.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub passing_share: f64,
    /// Share of the training decisions given one with the ego's speed
    /// changed [0, 1] (0: none; [`Closing::speed`]). Written only when on.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub speed_share: f64,
    /// Share of the lane-change decisions with a tracked lead in the ego's
    /// lane given the ego lane's closing draw, kept only where the rule
    /// brakes [0, 1] (0: none; [`Closing::pass_brake`]). Written only when on.
    #[serde(default, skip_serializing_if = "bevpilot_core::config::is_default")]
    pub pass_brake_share: f64,
}

/// Seed of the draws of decision `step` of `episode`.
fn seed(episode: u64, step: u32) -> u64 {
    episode.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ u64::from(step)
}

/// Seed offsets of the neighbouring lanes' and the cleared lane's draws
/// (streams of their own, so the ego lane's draws are the same with them
/// or without).
const SIDE_STREAM: u64 = 0x5DEE_CE66_D1CE_4E5B;
const CLEARED_STREAM: u64 = 0x2545_F491_4F6C_DD1D;
const THRESHOLD_STREAM: u64 = 0x94D0_49BB_1331_11EB;
const PASSING_STREAM: u64 = 0xD6E8_FEB8_6659_FD93;
const SPEED_STREAM: u64 = 0xA076_1D64_78BD_642F;
const PASS_BRAKE_STREAM: u64 = 0xE703_7ED1_A0B4_28DB;

impl Closing {
    pub fn is_off(&self) -> bool {
        self.shares().iter().all(|&(_, s)| s == 0.0)
    }

    /// Every share with its field's name.
    fn shares(&self) -> [(&'static str, f64); 7] {
        [
            ("closing_share", self.share),
            ("closing_side_share", self.side_share),
            ("cleared_share", self.cleared_share),
            ("threshold_share", self.threshold_share),
            ("passing_share", self.passing_share),
            ("speed_share", self.speed_share),
            ("pass_brake_share", self.pass_brake_share),
        ]
    }

    /// An error naming the share unless it lies in [0, 1].
    pub fn check(&self) -> Result<()> {
        for (name, share) in self.shares() {
            Bound::Share
                .check(name, share)
                .map_err(|e| Error::Invalid(e.to_string()))?;
        }
        Ok(())
    }

    /// The ego-lane counterfactual of `scene` (decision `step` of
    /// `episode`), or None when it draws none: no tracked lead, an ego too
    /// slow, or not drawn. Deterministic in (episode, step).
    pub fn scene(&self, scene: &Scene, episode: u64, step: u32) -> Option<Scene> {
        closer(scene, scene.ego.lane, self.share, CLOSING, seed(episode, step))
    }

    /// Every counterfactual of `scene` that keeps to its lane: the ego
    /// lane's ([`Closing::scene`]), the neighbouring lanes' (the nearer of
    /// their vehicles ahead), the ego lane's near the braking threshold and
    /// the ego-speed one ([`Closing::speed`]).
    pub fn scenes(&self, scene: &Scene, episode: u64, step: u32) -> Vec<Scene> {
        let lane = scene.ego.lane as i64;
        let side = [lane - 1, lane + 1]
            .into_iter()
            .filter(|&l| l >= 0 && l < scene.road.lanes as i64)
            .filter_map(|l| scene.neighbour(l as usize, true).map(|(_, gap)| (l as usize, gap)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .and_then(|(l, _)| closer(scene, l, self.side_share, CLOSING, seed(episode, step) ^ SIDE_STREAM));
        let threshold = closer(
            scene,
            scene.ego.lane,
            self.threshold_share,
            THRESHOLD,
            seed(episode, step) ^ THRESHOLD_STREAM,
        );
        self.scene(scene, episode, step)
            .into_iter()
            .chain(side)
            .chain(threshold)
            .chain(self.speed(scene, episode, step))
            .collect()
    }

    /// The pass-braking counterfactual of `scene`, a lane-change decision:
    /// the ego lane's closing draw ([`Closing::scene`]) from a stream of
    /// its own at `pass_brake_share`; the caller keeps it only where the
    /// rule brakes. Deterministic in (episode, step).
    pub fn pass_brake(&self, scene: &Scene, episode: u64, step: u32) -> Option<Scene> {
        let seed = seed(episode, step) ^ PASS_BRAKE_STREAM;
        closer(scene, scene.ego.lane, self.pass_brake_share, CLOSING, seed)
    }

    /// The cleared-lane counterfactual of `scene`: an overtaking decision
    /// in the lane to return to, behind a tracked lead slower than the set
    /// speed by more than the expert's passing margin, with a vehicle in
    /// the passing lane, gets the passing lane emptied; None when it draws
    /// none (a vehicle across the ego's lane and the passing lane stays, so
    /// it draws none either). Deterministic in (episode, step).
    pub fn cleared(&self, scene: &Scene, episode: u64, step: u32) -> Option<Scene> {
        let Task::Overtake { back_to } = scene.task else {
            return None;
        };
        let (ego, road) = (&scene.ego, &scene.road);
        if self.cleared_share == 0.0 || ego.lane != back_to {
            return None;
        }
        let pass = passing_lane(ego.lane, road.lanes)?;
        let worth_passing = ego.speed + scene.lead()?.vs? < ego.set_speed - PASS_MARGIN_MPS;
        let occupying = |a: &SceneAgent, lane: usize| occupies(road.lane_width, a.d, a.w, lane);
        let in_pass = |a: &SceneAgent| occupying(a, pass);
        // A vehicle across the ego's lane and the passing lane cannot be
        // removed from the one lane only: none is drawn.
        let across = |a: &SceneAgent| in_pass(a) && occupying(a, ego.lane);
        let agents = &scene.agents;
        if !worth_passing || !agents.iter().any(in_pass) || agents.iter().any(across) {
            return None;
        }
        drawn(self.cleared_share, seed(episode, step) ^ CLEARED_STREAM)?;
        let mut out = scene.clone();
        out.agents.retain(|a| !in_pass(a));
        Some(out)
    }

    /// The passing-threshold counterfactual of `scene`: an overtaking
    /// decision in the lane to return to, with a passing lane and a tracked
    /// lead, gets the lead's speed drawn uniformly within
    /// `PASSING_SPREAD_MPS` of the set speed less `PASS_MARGIN_MPS` (at
    /// least 1 m/s); None when it draws none. Deterministic in (episode,
    /// step).
    pub fn passing(&self, scene: &Scene, episode: u64, step: u32) -> Option<Scene> {
        let Task::Overtake { back_to } = scene.task else {
            return None;
        };
        let ego = &scene.ego;
        if self.passing_share == 0.0 || ego.lane != back_to {
            return None;
        }
        passing_lane(ego.lane, scene.road.lanes)?;
        let lead = scene.lead()?;
        lead.vs?;
        let mut rng = drawn(self.passing_share, seed(episode, step) ^ PASSING_STREAM)?;
        let threshold = ego.set_speed - PASS_MARGIN_MPS;
        let speed = (threshold + rng.random_range(-PASSING_SPREAD_MPS..PASSING_SPREAD_MPS)).max(1.0);
        let index = scene.agents.iter().position(|a| std::ptr::eq(a, lead))?;
        let mut out = scene.clone();
        out.agents[index].vs = Some(speed - ego.speed);
        Some(out)
    }

    /// The ego-speed counterfactual of `scene`: the ego's speed drawn
    /// uniformly within `SPEED_SPREAD_MPS` of its own and from
    /// `MIN_EGO_SPEED_MPS` up (none for an ego slower than that), every
    /// tracked vehicle's relative speed shifted
    /// so that its speed over the ground stays (an untracked one's stays
    /// unknown); None when it draws none. Deterministic in (episode, step).
    pub fn speed(&self, scene: &Scene, episode: u64, step: u32) -> Option<Scene> {
        let v = scene.ego.speed;
        if v < MIN_EGO_SPEED_MPS {
            return None;
        }
        let mut rng = drawn(self.speed_share, seed(episode, step) ^ SPEED_STREAM)?;
        let low = (v - SPEED_SPREAD_MPS).max(MIN_EGO_SPEED_MPS);
        let speed = rng.random_range(low..v + SPEED_SPREAD_MPS);
        let mut out = scene.clone();
        out.ego.speed = speed;
        for vs in out.agents.iter_mut().filter_map(|a| a.vs.as_mut()) {
            *vs -= speed - v;
        }
        Some(out)
    }
}

/// The generator of a draw from `seed` when the draw is made (with
/// probability `share`, its first number), else None.
fn drawn(share: f64, seed: u64) -> Option<ChaCha8Rng> {
    if share == 0.0 {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (rng.random::<f64>() < share).then_some(rng)
}

/// How a counterfactual lead closes on the ego.
#[derive(Debug, Clone, Copy)]
struct Draw {
    /// Times to collision it draws from [s].
    ttc_s: (f64, f64),
    /// Where its own gap is shorter than the drawn time to collision asks
    /// for, it closes slower to keep that time (the threshold draws);
    /// otherwise the gap stays and the time shortens.
    hold_ttc: bool,
}

const CLOSING: Draw = Draw {
    ttc_s: TTC_S,
    hold_ttc: false,
};
const THRESHOLD: Draw = Draw {
    ttc_s: THRESHOLD_TTC_S,
    hold_ttc: true,
};

/// `scene` with the nearest tracked vehicle ahead in `lane` moved closer
/// and made slower as `draw` says, drawn with probability `share` from
/// `seed`.
fn closer(scene: &Scene, lane: usize, share: f64, draw: Draw, seed: u64) -> Option<Scene> {
    if share == 0.0 || scene.ego.speed < MIN_EGO_SPEED_MPS {
        return None;
    }
    let (lead, gap) = scene.neighbour(lane, true)?;
    lead.vs?;
    let mut rng = drawn(share, seed)?;
    // The vehicle moves at least 1 m/s forward.
    let mut closing = rng
        .random_range(CLOSING_MPS.0..CLOSING_MPS.1)
        .min(scene.ego.speed - 1.0);
    let ttc = rng.random_range(draw.ttc_s.0..draw.ttc_s.1);
    if draw.hold_ttc && gap <= MIN_GAP_M {
        return None;
    }
    if draw.hold_ttc && ttc * closing > gap {
        closing = gap / ttc;
    }
    // Only closer: it stays the nearest vehicle in its lane.
    let new_gap = (ttc * closing).max(MIN_GAP_M).min(gap);
    let index = scene.agents.iter().position(|a| std::ptr::eq(a, lead))?;
    let mut out = scene.clone();
    let a = &mut out.agents[index];
    a.ds -= gap - new_gap;
    a.vs = Some(-closing);
    Some(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::prompt::{SceneAgent, EGO_LENGTH};
    use dataset_gen::schema::{EgoState, RoadInfo};
    use dataset_gen::sim::expert::{decide, ExpertControl, ExpertParams, Maneuver, Reason};
    use dataset_gen::sim::scenario::EgoConfig;
    use dataset_gen::sim::Task;

    /// An overtaking decision in the lane to return to (1): the ego at 20
    /// m/s, set 25; the lead at 14 m/s, 60 m ahead; a car in the passing
    /// lane 10 m ahead.
    fn overtaking() -> Scene {
        Scene {
            task: Task::Overtake { back_to: 1 },
            ..scene(Some(-6.0), 20.0)
        }
    }

    /// The expert's rule on `s` for the default ego.
    fn rule(s: &Scene) -> ExpertControl {
        let params = ExpertParams::new(&EgoConfig::default());
        s.observed(|obs| decide(&params, obs))
    }

    fn scene(lead_vs: Option<f64>, speed: f64) -> Scene {
        let car = |ds: f64, d: f64, vs: Option<f64>| SceneAgent {
            ds,
            d,
            w: 1.9,
            l: 4.6,
            vs,
            vd: Some(0.0),
        };
        Scene {
            task: Task::KeepLane,
            ego: EgoState::on_straight(100.0, 1, 3.5, speed),
            road: RoadInfo {
                lanes: 3,
                lane_width: 3.5,
                curvature: 0.0,
            },
            // The lead 60 m ahead, one further ahead, one in the left lane.
            agents: vec![
                car(60.0, 3.5, lead_vs),
                car(90.0, 3.5, Some(0.0)),
                car(10.0, 7.0, Some(1.0)),
            ],
        }
    }

    #[test]
    fn the_lead_closes_within_the_drawn_ranges_and_nothing_else_moves() {
        let all = Closing {
            share: 1.0,
            ..Closing::default()
        };
        let base = scene(Some(0.5), 20.0);
        let mut drawn = 0;
        for step in 0..200 {
            let cf = all.scene(&base, 7, step).expect("share 1 draws every decision");
            let (lead, gap) = cf.neighbour(1, true).unwrap();
            let closing = -lead.vs.unwrap();
            assert!((CLOSING_MPS.0..CLOSING_MPS.1).contains(&closing), "{closing}");
            assert!((MIN_GAP_M - 1e-9..=60.0 - EGO_LENGTH).contains(&gap), "{gap}");
            assert!(gap <= TTC_S.1 * closing + 1e-9 || gap <= MIN_GAP_M + 1e-9);
            assert_eq!(lead.ds, cf.agents[0].ds);
            assert_eq!(cf.agents[1..], base.agents[1..]);
            assert_eq!((cf.ego.clone(), cf.task), (base.ego.clone(), base.task));
            drawn += 1;
        }
        assert_eq!(drawn, 200);
        // The same decision draws the same counterfactual.
        assert_eq!(all.scene(&base, 7, 3), all.scene(&base, 7, 3));
        assert_ne!(all.scene(&base, 7, 3), all.scene(&base, 8, 3));
    }

    #[test]
    fn only_a_share_of_tracked_leads_ahead_of_a_moving_ego_is_drawn() {
        let some = Closing {
            share: 0.25,
            ..Closing::default()
        };
        let base = scene(Some(0.0), 20.0);
        let n = (0..2000).filter(|&s| some.scene(&base, 1, s).is_some()).count();
        assert!((400..600).contains(&n), "{n} of 2000");
        assert!(Closing::default().scene(&base, 1, 0).is_none());
        let all = Closing {
            share: 1.0,
            ..Closing::default()
        };
        assert!(all.scene(&scene(None, 20.0), 1, 0).is_none(), "an untracked lead");
        assert!(all.scene(&scene(Some(0.0), 2.0), 1, 0).is_none(), "an ego at 2 m/s");
        let mut no_lead = scene(Some(0.0), 20.0);
        no_lead.agents.retain(|a| a.d != 3.5);
        assert!(all.scene(&no_lead, 1, 0).is_none());
        // Neighbouring lanes' draws: the nearer vehicle ahead beside (the
        // left lane's, 10 m ahead), and the ego lane's draws unchanged.
        let both = Closing {
            share: 0.25,
            side_share: 1.0,
            ..Closing::default()
        };
        for step in 0..200 {
            let v = both.scenes(&base, 1, step);
            let own = some.scene(&base, 1, step);
            assert_eq!(v.len(), 1 + usize::from(own.is_some()));
            assert_eq!(v[..v.len() - 1], own.into_iter().collect::<Vec<_>>()[..]);
            let side = v.last().unwrap();
            assert_eq!(side.agents[..2], base.agents[..2]);
            assert!(side.agents[2].vs.unwrap() < 0.0 && side.agents[2].ds <= 10.0);
        }
        // A slow ego's lead still moves forward.
        let slow = all.scene(&scene(Some(0.0), 5.0), 1, 0).unwrap();
        assert!(5.0 + slow.agents[0].vs.unwrap() >= 1.0 - 1e-9);
    }

    /// Threshold draws close at 5-10 s and fall on both sides of the
    /// expert's braking threshold; the other draws are the same with them.
    #[test]
    fn threshold_draws_straddle_the_braking_threshold() {
        let only = Closing {
            threshold_share: 1.0,
            ..Closing::default()
        };
        let closing = Closing {
            share: 0.3,
            side_share: 0.3,
            ..Closing::default()
        };
        let both = Closing {
            threshold_share: 1.0,
            ..closing
        };
        // The lead 60 m ahead, and 25 m ahead: too near for most draws,
        // which then close slower.
        let far = scene(Some(0.0), 20.0);
        let mut near = far.clone();
        near.agents[0].ds = 25.0;
        let mut brakes = 0;
        for (step, base) in (0..200).zip([&far, &near].into_iter().cycle()) {
            let v = only.scenes(base, 2, step);
            assert_eq!(v.len(), 1, "one threshold draw and nothing else");
            let (lead, gap) = v[0].neighbour(1, true).unwrap();
            let ttc = gap / -lead.vs.unwrap();
            let (lo, hi) = THRESHOLD_TTC_S;
            assert!((lo - 1e-9..=hi + 1e-9).contains(&ttc), "{ttc}");
            brakes += usize::from(rule(&v[0]).maneuver == Maneuver::Brake);
            let mut with = both.scenes(base, 2, step);
            assert_eq!(with.pop().as_ref(), v.first());
            assert_eq!(with, closing.scenes(base, 2, step));
        }
        assert!((20..180).contains(&brakes), "{brakes} of 200 brake");
    }

    /// Passing draws put the lead's speed on both sides of the passing
    /// threshold: below it the rule passes (the passing lane is free), above
    /// it it follows; nothing is drawn outside the lane to return to.
    #[test]
    fn passing_draws_straddle_the_passing_threshold() {
        let all = Closing {
            passing_share: 1.0,
            ..Closing::default()
        };
        // Threshold 21 m/s; the passing lane empty.
        let mut base = overtaking();
        base.agents.truncate(2);
        let threshold = base.ego.set_speed - PASS_MARGIN_MPS;
        let (mut passes, mut follows) = (0, 0);
        for step in 0..200 {
            let cf = all.passing(&base, 4, step).expect("share 1 draws every decision");
            let speed = base.ego.speed + cf.agents[0].vs.unwrap();
            assert!((speed - threshold).abs() <= PASSING_SPREAD_MPS, "{speed}");
            assert_eq!(cf.agents[1..], base.agents[1..]);
            assert_eq!(cf.agents[0].ds, base.agents[0].ds);
            let answer = rule(&cf);
            if speed < threshold - 0.1 {
                assert_eq!(answer.maneuver, Maneuver::ChangeLeft, "{speed}");
                passes += 1;
            } else if speed > threshold + 0.1 {
                assert_eq!(answer.maneuver, Maneuver::Follow, "{speed}");
                follows += 1;
            }
        }
        assert!(passes > 60 && follows > 60, "{passes} passes, {follows} follows");
        assert_eq!(all.passing(&base, 4, 9), all.passing(&base, 4, 9));
        let changed = |f: &dyn Fn(&mut Scene)| {
            let mut s = base.clone();
            f(&mut s);
            all.passing(&s, 4, 0)
        };
        assert!(Closing::default().passing(&base, 4, 0).is_none());
        assert!(changed(&|s| s.task = Task::KeepLane).is_none());
        assert!(changed(&|s| s.task = Task::Overtake { back_to: 0 }).is_none());
        assert!(changed(&|s| s.agents[0].vs = None).is_none());
        assert!(changed(&|s| s.agents.clear()).is_none());
    }

    /// Pass-braking draws close the ego lane's lead on a pass start from a
    /// stream of their own: the rule brakes for most of them although the
    /// passing lane stays free, and nothing else is drawn.
    #[test]
    fn pass_braking_draws_turn_pass_starts_into_brakes() {
        let all = Closing {
            pass_brake_share: 1.0,
            ..Closing::default()
        };
        let mut base = overtaking();
        base.agents.truncate(2);
        assert_eq!(rule(&base).maneuver, Maneuver::ChangeLeft);
        let closing = Closing {
            share: 1.0,
            ..Closing::default()
        };
        let (mut brakes, mut differ) = (0, 0);
        for step in 0..200 {
            let cf = all.pass_brake(&base, 6, step).expect("share 1 draws every decision");
            assert_eq!(cf.agents[1..], base.agents[1..]);
            assert!(all.scenes(&base, 6, step).is_empty() && all.passing(&base, 6, step).is_none());
            differ += usize::from(closing.scene(&base, 6, step).as_ref() != Some(&cf));
            brakes += usize::from(rule(&cf).maneuver == Maneuver::Brake);
        }
        assert!(brakes > 140, "{brakes} of 200 brake");
        assert!(differ > 190, "a stream of its own: {differ} of 200 differ");
        assert!(Closing::default().pass_brake(&base, 6, 0).is_none());
    }

    /// Ego-speed draws move the ego's speed alone: every tracked vehicle
    /// keeps its speed over the ground, an untracked one stays unknown, and
    /// the rule's answer follows the speed (it brakes harder behind the
    /// same lead the faster the ego drives).
    #[test]
    fn speed_draws_change_the_ego_speed_alone() {
        let all = Closing {
            speed_share: 1.0,
            ..Closing::default()
        };
        // A lead 20 m ahead at 14 m/s; the second car untracked.
        let mut base = scene(Some(-6.0), 20.0);
        base.agents[0].ds = 25.0;
        base.agents[1].vs = None;
        let mut draws = Vec::new();
        for step in 0..200 {
            let cf = all.scenes(&base, 5, step);
            assert_eq!(cf.len(), 1, "the speed draw alone");
            let cf = &cf[0];
            let v = cf.ego.speed;
            assert!((v - base.ego.speed).abs() <= SPEED_SPREAD_MPS && v >= MIN_EGO_SPEED_MPS);
            for (a, b) in cf.agents.iter().zip(&base.agents) {
                assert_eq!((a.ds, a.d), (b.ds, b.d));
                match (a.vs, b.vs) {
                    (Some(x), Some(y)) => assert!((v + x - (base.ego.speed + y)).abs() < 1e-9),
                    (x, y) => assert_eq!(x, y),
                }
            }
            let ego = EgoState {
                speed: v,
                ..base.ego.clone()
            };
            assert_eq!(cf.ego, ego);
            draws.push((v, rule(cf).target_speed - v));
        }
        draws.sort_by(|a, b| a.0.total_cmp(&b.0));
        let (slow, fast) = (draws[..50].iter(), draws[150..].iter());
        let mean = |it: std::slice::Iter<(f64, f64)>| it.map(|d| d.1).sum::<f64>() / 50.0;
        assert!(mean(fast) < mean(slow) - 0.5, "faster egos brake harder");
        assert!(Closing::default().speed(&base, 5, 0).is_none());
    }

    /// An overtaking decision waiting behind a slow lead (the left lane's car
    /// 10 m ahead blocks it) gets the passing lane emptied, which the rule
    /// answers with the start of the pass; nothing else is drawn.
    #[test]
    fn a_cleared_lane_turns_a_wait_behind_a_slow_lead_into_a_pass() {
        let all = Closing {
            cleared_share: 1.0,
            ..Closing::default()
        };
        let base = overtaking();
        let wait = rule(&base);
        assert_eq!(
            (wait.maneuver, wait.reason),
            (Maneuver::Follow, Reason::LeftLaneBlocked)
        );
        let cf = all
            .cleared(&base, 3, 0)
            .expect("a slow lead and a car in the passing lane");
        assert_eq!(cf.agents, base.agents[..2]);
        assert_eq!((cf.ego.clone(), cf.task), (base.ego.clone(), base.task));
        let pass = rule(&cf);
        assert_eq!(
            (pass.maneuver, pass.reason),
            (Maneuver::ChangeLeft, Reason::LeftLaneFree)
        );
        assert_eq!(all.cleared(&base, 3, 0), Some(cf));
        // Not drawn: off; another task; in the passing lane already; a lead
        // not worth passing (21 m/s, set 25) or untracked; a passing lane
        // with nothing in it; a car across both lanes.
        assert!(Closing::default().cleared(&base, 3, 0).is_none());
        let changed = |f: &dyn Fn(&mut Scene)| {
            let mut s = base.clone();
            f(&mut s);
            all.cleared(&s, 3, 0)
        };
        assert!(changed(&|s| s.task = Task::KeepLane).is_none());
        assert!(changed(&|s| s.task = Task::Overtake { back_to: 0 }).is_none());
        assert!(changed(&|s| s.agents[0].vs = Some(1.0)).is_none());
        assert!(changed(&|s| s.agents[0].vs = None).is_none());
        assert!(changed(&|s| s.agents.truncate(2)).is_none());
        let across = |s: &mut Scene| {
            s.agents[2].d = 5.25;
            s.agents[2].ds = -15.0;
        };
        assert!(changed(&across).is_none());
        let some = Closing {
            cleared_share: 0.3,
            ..Closing::default()
        };
        let n = (0..1000).filter(|&step| some.cleared(&base, 3, step).is_some()).count();
        assert!((230..370).contains(&n), "{n} of 1000");
    }
}
