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
/// Closing speeds a counterfactual lead draws from [m/s].
pub const CLOSING_MPS: (f64, f64) = (2.0, 10.0);
/// Times to collision a counterfactual lead draws from [s].
pub const TTC_S: (f64, f64) = (0.8, 5.0);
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

impl Closing {
    pub fn is_off(&self) -> bool {
        self.share == 0.0 && self.side_share == 0.0 && self.cleared_share == 0.0
    }

    /// An error naming the share unless it lies in [0, 1].
    pub fn check(&self) -> Result<()> {
        let invalid = |e: bevpilot_core::config::FieldError| Error::Invalid(e.to_string());
        Bound::Share.check("closing_share", self.share).map_err(invalid)?;
        Bound::Share
            .check("closing_side_share", self.side_share)
            .map_err(invalid)?;
        Bound::Share.check("cleared_share", self.cleared_share).map_err(invalid)
    }

    /// The ego-lane counterfactual of `scene` (decision `step` of
    /// `episode`), or None when it draws none: no tracked lead, an ego too
    /// slow, or not drawn. Deterministic in (episode, step).
    pub fn scene(&self, scene: &Scene, episode: u64, step: u32) -> Option<Scene> {
        closer(scene, scene.ego.lane, self.share, seed(episode, step))
    }

    /// Every counterfactual of `scene`: the ego lane's ([`Closing::scene`])
    /// and the neighbouring lanes' (the nearer of their vehicles ahead).
    pub fn scenes(&self, scene: &Scene, episode: u64, step: u32) -> Vec<Scene> {
        let lane = scene.ego.lane as i64;
        let side = [lane - 1, lane + 1]
            .into_iter()
            .filter(|&l| l >= 0 && l < scene.road.lanes as i64)
            .filter_map(|l| scene.neighbour(l as usize, true).map(|(_, gap)| (l as usize, gap)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .and_then(|(l, _)| closer(scene, l, self.side_share, seed(episode, step) ^ SIDE_STREAM));
        self.scene(scene, episode, step).into_iter().chain(side).collect()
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
        let mut rng = ChaCha8Rng::seed_from_u64(seed(episode, step) ^ CLEARED_STREAM);
        if rng.random::<f64>() >= self.cleared_share {
            return None;
        }
        let mut out = scene.clone();
        out.agents.retain(|a| !in_pass(a));
        Some(out)
    }
}

/// `scene` with the nearest tracked vehicle ahead in `lane` moved closer
/// and made slower, drawn with probability `share` from `seed`.
fn closer(scene: &Scene, lane: usize, share: f64, seed: u64) -> Option<Scene> {
    if share == 0.0 || scene.ego.speed < MIN_EGO_SPEED_MPS {
        return None;
    }
    let (lead, gap) = scene.neighbour(lane, true)?;
    lead.vs?;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    if rng.random::<f64>() >= share {
        return None;
    }
    // The vehicle moves at least 1 m/s forward.
    let closing = rng
        .random_range(CLOSING_MPS.0..CLOSING_MPS.1)
        .min(scene.ego.speed - 1.0);
    let ttc = rng.random_range(TTC_S.0..TTC_S.1);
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
    use dataset_gen::sim::Task;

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

    /// An overtaking decision waiting behind a slow lead (the left lane's car
    /// 10 m ahead blocks it) gets the passing lane emptied, which the rule
    /// answers with the start of the pass; nothing else is drawn.
    #[test]
    fn a_cleared_lane_turns_a_wait_behind_a_slow_lead_into_a_pass() {
        use dataset_gen::sim::expert::{decide, ExpertParams, Maneuver, Reason};
        use dataset_gen::sim::scenario::EgoConfig;
        let all = Closing {
            cleared_share: 1.0,
            ..Closing::default()
        };
        // The ego at 20 m/s, set 25; the lead at 14 m/s, 60 m ahead.
        let mut base = scene(Some(-6.0), 20.0);
        base.task = Task::Overtake { back_to: 1 };
        let params = ExpertParams::new(&EgoConfig::default());
        let rule = |s: &Scene| s.observed(|obs| decide(&params, obs));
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
