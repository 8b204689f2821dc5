//! Structured scenes and their prompt text (study section 3.3).
//!
//! A scene S_t = {(v_t, dy_t), A_t, task}: the ego's speed, set speed,
//! lane and offset in it and heading, the road, the agents
//! around it and the task. Agents are placed on the road (the map a car
//! has): the lanes they occupy, their distance ahead along the road `ds`
//! (centre to centre, negative behind), their size and their along-road
//! speed relative to the ego `dv` as the tracker estimates it.
//!
//! The BEV prompt gives the agents lane-relative, as highway-env's
//! kinematics observation does: the nearest vehicle ahead in the ego's lane,
//! and the nearest ahead and behind in the lanes to its left and right (or
//! `no lane` where the road ends), each as its bumper-to-bumper gap [m] and
//! `dv` [m/s]. These five neighbours are every vehicle the expert's
//! decision reads (its lead, the gaps it changes lanes into, the lane it
//! returns to; see dataset-gen's README), so the answer is a function of
//! the prompt, and a small model reads them at fixed places instead of
//! searching a list. The vehicle behind in the ego's own lane is left out
//! (since v7): no decision reads it. The text is compact and deterministic
//! (fixed order and precision); `PROMPT_VERSION` changes whenever the
//! format does.
//!
//! Each neighbour also carries its time headway `thw` = gap / v [s] at the
//! ego's speed and, when the gap closes, its time to collision `ttc` = gap
//! / closing speed [s] (ahead since v6, behind since v7). They are what the
//! expert weighs: IDM's desired gap over the actual one is s0 / gap + T /
//! thw + v / (2 sqrt(a b) ttc), a lane change needs `thw` above 0.6 s to
//! the vehicles it cuts in between on its return, and the new follower's
//! braking grows as its `ttc` shrinks. Each is a ratio of two printed
//! numbers a small model would otherwise have to compute digit by digit;
//! without them the speed token stayed at holding the speed (v5), and
//! returns after a pass came late (v6: 38 of 119 validation decisions to
//! change right answered keep_lane). A `ttc` signed for an opening gap
//! ahead (negative: IDM's last term lowers the desired gap behind a car
//! that pulls away) was tried with v8 and left out: on the same data and
//! base it learned the maneuvers no better (macro 83.9 against 84.3 %) and
//! drove into more side collisions (6 / 6 against 4 / 1 per 100 overtaking
//! and mixed episodes; sft-lora's README). So was IDM's desired gap behind
//! the lead, or behind every vehicle ahead (`desired 54`, the ego car's own
//! law on the printed speeds): it answered better open loop (macro up to
//! 88.3 %, speed MAE 0.323-0.334 m/s against v8's 84.3 % and 0.366) and
//! left overtakes unfinished closed loop (overtaking 69-88 % against 96 %).
//!
//! The ego's own acceleration is left out (since v4). The expert does not
//! read it, and it is the previous command (the speed controller follows it
//! within tau): with it in the prompt, copying it is the cheapest way to
//! predict the next one, and a copying policy never starts to brake
//! (causal confusion, de Haan et al. 2019; the inertia problem of Codevilla
//! et al. 2019). Without it the speed token must come from the gaps.
//!
//! `InputMode::BevGaps` adds one word per neighbouring lane, `free` or
//! `blocked`: whether the expert's gap check (dataset-gen's
//! `expert::gap_available`, the ego's own car and driving style, a generic
//! driver behind) would let a lane change into it start now. It is a
//! function of the neighbours the prompt already prints, but a
//! threshold on several of them (gaps, speeds, the follower's braking) that
//! a small model reads wrong: traced, the agents start lane changes beside a
//! car in the passing lane (`left behind: gap 0.1`) and answer "left lane
//! is free". The word moves that comparison from the model into the scene
//! builder, as an occupancy grid would; the model still decides when to
//! change, at what speed and how to steer.
//!
//! `InputMode::Simplified` is the study's 1-D ablation: only the ego's speed
//! and set speed and the lead vehicle's gap and relative speed.

use dataset_gen::schema::{EgoState, ObjectLabel, RoadInfo};
use dataset_gen::sim::expert::{gap_available, gap_holds, ExpertParams, Observation};
use dataset_gen::sim::neighbours::{self, Body, RoadBody};
use dataset_gen::sim::scenario::{EgoConfig, Task};
use serde::{Deserialize, Serialize};

pub const PROMPT_VERSION: u32 = 8;

/// The system message: one word since v8 (v5-v7: "Drive: answer speed,
/// maneuver and steering tokens, then the reason.", 32 words before). It is
/// the same in every record, so its tokens carry nothing; each one costs
/// every training step (130.4 prompt tokens a record against 142.4), while
/// the agent's engine holds it in its prefix cache for free.
pub const SYSTEM: &str = "Drive.";

/// One agent as the scene builder sees it (road frame, metres, m/s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SceneAgent {
    /// Arc length ahead of the ego, centre to centre [m].
    pub ds: f64,
    /// Lateral position from the lane-0 centre [m].
    pub d: f64,
    pub w: f64,
    pub l: f64,
    /// Along-road speed relative to the ego and lateral speed [m/s]; None
    /// until the tracker has seen it long enough.
    pub vs: Option<f64>,
    pub vd: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub task: Task,
    pub ego: EgoState,
    pub road: RoadInfo,
    pub agents: Vec<SceneAgent>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum InputMode {
    /// The full structured BEV scene.
    #[default]
    Bev,
    /// The BEV scene and, for each neighbouring lane, whether a lane change
    /// into it could start now (`left gap: free`).
    BevGaps,
    /// Ego speed and set speed and the lead's gap and relative speed only.
    Simplified,
}

/// Length of the ego car [m], for bumper gaps.
pub const EGO_LENGTH: f64 = 4.6;

/// The lanes the BEV prompt describes, relative to the ego's, and their names.
const SIDES: [(i64, &str); 3] = [(0, ""), (1, "left "), (-1, "right ")];

impl RoadBody for SceneAgent {
    fn body(&self) -> Body {
        Body::new(self.ds, self.d, self.w, self.l)
    }
}

impl Scene {
    /// The nearest agent ahead (`ahead`) or behind occupying `lane`, by
    /// bumper gap, with that gap [m] (the expert's neighbour).
    pub fn neighbour(&self, lane: usize, ahead: bool) -> Option<(&SceneAgent, f64)> {
        neighbours::neighbour(&self.agents, self.road.lane_width, lane, ahead, EGO_LENGTH)
    }

    /// The lead vehicle: the nearest agent ahead occupying the ego's lane.
    pub fn lead(&self) -> Option<&SceneAgent> {
        self.neighbour(self.ego.lane, true).map(|(a, _)| a)
    }

    /// The agents as the expert's labels (an unknown relative speed counts
    /// as the ego's).
    pub fn labels(&self) -> Vec<ObjectLabel> {
        self.agents
            .iter()
            .enumerate()
            .map(|(i, a)| ObjectLabel {
                id: i as u32,
                x: 0.0,
                y: a.ds,
                w: a.w,
                l: a.l,
                yaw: 0.0,
                speed: 0.0,
                vx: 0.0,
                vy: a.vs.unwrap_or(0.0),
                ds: a.ds,
                d: a.d,
                vs: a.vs.unwrap_or(0.0),
                vd: a.vd.unwrap_or(0.0),
                visibility: 1.0,
                color: [0, 0, 0],
            })
            .collect()
    }

    /// `f` of the expert's observation of this scene (its agents as
    /// [`Scene::labels`]).
    pub fn observed<R>(&self, f: impl FnOnce(&Observation) -> R) -> R {
        let objects = self.labels();
        f(&Observation {
            ego: &self.ego,
            road: &self.road,
            objects: &objects,
            task: self.task,
        })
    }

    /// Whether the expert's gap check lets a lane change into `lane` start
    /// now, for the product's ego car (`EgoConfig::default`).
    pub fn gap_free(&self, lane: usize) -> bool {
        self.observed(|obs| gap_available(&ExpertParams::new(&EgoConfig::default()), obs, lane))
    }

    /// Whether the expert's gap check lets a lane change into `lane` it is
    /// committed to go on, for the product's ego car.
    pub fn gap_holds(&self, lane: usize) -> bool {
        self.observed(|obs| gap_holds(&ExpertParams::new(&EgoConfig::default()), obs, lane))
    }

    /// The user message for this scene.
    pub fn prompt(&self, mode: InputMode) -> String {
        let e = &self.ego;
        let mut s = format!("scene v{PROMPT_VERSION}\ntask: {}\n", self.task.text());
        let ego = format!("ego: speed {:.1} set {:.1}", e.speed, e.set_speed);
        match mode {
            InputMode::Simplified => {
                s.push_str(&format!("{ego}\n"));
                match self.neighbour(e.lane, true) {
                    Some((a, gap)) => s.push_str(&format!("lead: gap {gap:.1} rel_speed {}\n", rel_speed(a))),
                    None => s.push_str("lead: none\n"),
                }
            }
            InputMode::Bev | InputMode::BevGaps => {
                s.push_str(&format!(
                    "{ego} lane {}/{} offset {:+.2} heading {:+.1}\n",
                    e.lane, self.road.lanes, e.lateral_offset, e.heading
                ));
                s.push_str(&format!(
                    "road: lane_width {:.1} curvature {:+.2}/km\n",
                    self.road.lane_width,
                    1000.0 * self.road.curvature
                ));
                for (rel, side) in SIDES {
                    let lane = e.lane as i64 + rel;
                    if lane < 0 || lane >= self.road.lanes as i64 {
                        s.push_str(&format!("{side}lane: none\n"));
                        continue;
                    }
                    for (ahead, name) in [(true, "ahead"), (false, "behind")] {
                        if rel == 0 && !ahead {
                            continue;
                        }
                        match self.neighbour(lane as usize, ahead) {
                            Some((a, gap)) => {
                                // The gap closes at -dv ahead and at dv behind.
                                let closing = a.vs.map(|dv| if ahead { -dv } else { dv });
                                s.push_str(&format!("{side}{name}: gap {gap:.1} dv {}", rel_speed(a)));
                                s.push_str(&timing(gap, e.speed, closing));
                                s.push('\n');
                            }
                            None => s.push_str(&format!("{side}{name}: none\n")),
                        }
                    }
                    if mode == InputMode::BevGaps && rel != 0 {
                        let word = if self.gap_free(lane as usize) {
                            "free"
                        } else {
                            "blocked"
                        };
                        s.push_str(&format!("{side}gap: {word}\n"));
                    }
                }
            }
        }
        s
    }
}

/// Shortest speed a time headway is computed at [m/s].
const THW_MIN_SPEED_MPS: f64 = 1.0;
/// Longest time to collision the prompt names [s]; beyond it (or when not
/// closing in) `ttc none`.
const TTC_MAX_S: f64 = 60.0;

/// ` thw T ttc C` of a neighbour at bumper gap `gap` [m] that the gap
/// closes at `closing` [m/s], the ego at speed `v`: the gap in seconds at
/// the ego's speed and the time until the gap closes (`?` while the
/// tracker has no speed for it).
fn timing(gap: f64, v: f64, closing: Option<f64>) -> String {
    let thw = gap.max(0.0) / v.max(THW_MIN_SPEED_MPS);
    let ttc = match closing.map(|c| dataset_gen::math::ttc(gap, c)) {
        None => "?".to_string(),
        Some(Some(t)) if t <= TTC_MAX_S => format!("{t:.1}"),
        Some(_) => "none".to_string(),
    };
    format!(" thw {thw:.1} ttc {ttc}")
}

/// An agent's tracked relative speed, `?` until the tracker has one.
fn rel_speed(a: &SceneAgent) -> String {
    a.vs.map(|v| format!("{v:+.1}")).unwrap_or_else(|| "?".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scene() -> Scene {
        Scene {
            task: Task::ChangeLane { to: 2 },
            ego: EgoState {
                speed: 22.5752,
                set_speed: 25.0,
                accel: -1.5967,
                lateral_offset: 0.12,
                lane: 1,
                heading: 0.4,
                x: 200.0,
                y: 7.0,
                psi: 0.0,
                s: 200.0,
                d: 3.62,
            },
            road: RoadInfo {
                lanes: 3,
                lane_width: 3.5,
                curvature: 0.0012,
            },
            agents: vec![
                SceneAgent {
                    ds: 29.575,
                    d: 7.0,
                    w: 1.8544,
                    l: 4.4305,
                    vs: Some(2.4328),
                    vd: Some(0.0),
                },
                // Straddling lanes 1 and 2 (moving over).
                SceneAgent {
                    ds: 33.9675,
                    d: 5.3,
                    w: 1.8239,
                    l: 4.9526,
                    vs: Some(-3.279),
                    vd: Some(0.4),
                },
                SceneAgent {
                    ds: -20.73,
                    d: 3.4,
                    w: 1.7783,
                    l: 4.7661,
                    vs: None,
                    vd: None,
                },
                // Beyond the road: left out.
                SceneAgent {
                    ds: 5.0,
                    d: 14.0,
                    w: 1.8,
                    l: 4.5,
                    vs: None,
                    vd: None,
                },
            ],
        }
    }

    /// [`scene`] with one more car (1.8 x 4.6 m) at `ds`, `d`, moving at
    /// `vs` relative to the ego.
    fn with_car(ds: f64, d: f64, vs: f64) -> Scene {
        let mut s = scene();
        s.agents.push(SceneAgent {
            ds,
            d,
            w: 1.8,
            l: 4.6,
            vs: Some(vs),
            vd: Some(0.0),
        });
        s
    }

    #[test]
    fn bev_prompt_golden() {
        let want = "scene v8\n\
task: change to lane 2\n\
ego: speed 22.6 set 25.0 lane 1/3 offset +0.12 heading +0.4\n\
road: lane_width 3.5 curvature +1.20/km\n\
ahead: gap 29.2 dv -3.3 thw 1.3 ttc 8.9\n\
left ahead: gap 25.1 dv +2.4 thw 1.1 ttc none\n\
left behind: none\n\
right ahead: none\n\
right behind: none\n";
        // The straddling vehicle is the lead (nearer than the one in lane 2
        // alone), and the left lane's nearest is that one. The vehicle
        // behind in the ego's lane is not named.
        assert_eq!(scene().prompt(InputMode::Bev), want);
        // A faster vehicle behind in the left lane: its gap in seconds at
        // the ego's speed and the time until it reaches the ego.
        assert!(with_car(-12.0, 7.0, 2.0)
            .prompt(InputMode::Bev)
            .contains("\nleft behind: gap 7.4 dv +2.0 thw 0.3 ttc 3.7\n"));
        // A slower one behind falls back: no time to collision.
        assert!(with_car(-12.0, 7.0, -2.0)
            .prompt(InputMode::Bev)
            .contains("\nleft behind: gap 7.4 dv -2.0 thw 0.3 ttc none\n"));
        let mut top = scene();
        top.ego.lane = 2;
        assert!(top
            .prompt(InputMode::Bev)
            .contains("\nleft lane: none\nright ahead: gap 29.2 dv -3.3 thw 1.3 ttc 8.9\n"));
    }

    /// The gap words are the expert's gap check, placed after each
    /// neighbouring lane's two lines; the rest of the prompt is the BEV one.
    #[test]
    fn gap_words_name_the_expert_s_gap_check() {
        let with = scene().prompt(InputMode::BevGaps);
        let without: String = with
            .lines()
            .filter(|l| !l.contains("gap: "))
            .map(|l| format!("{l}\n"))
            .collect();
        assert_eq!(without, scene().prompt(InputMode::Bev));
        // The left lane's nearest is 25 m ahead, 2.4 m/s faster; nothing on the right.
        assert!(
            with.contains("left behind: none\nleft gap: free\nright ahead"),
            "{with}"
        );
        assert!(with.ends_with("right behind: none\nright gap: free\n"), "{with}");
        // A car beside the ego in the passing lane blocks it.
        let beside = with_car(-1.0, 7.0, 0.5);
        assert!(!beside.gap_free(2));
        assert!(beside.prompt(InputMode::BevGaps).contains("\nleft gap: blocked\n"));
        // The top lane has no lane to its left: no word for it.
        let mut top = scene();
        top.ego.lane = 2;
        let p = top.prompt(InputMode::BevGaps);
        assert!(
            p.contains("\nleft lane: none\nright ahead") && p.contains("right gap: "),
            "{p}"
        );
    }

    #[test]
    fn timings_name_the_headway_and_the_time_to_collision_when_closing() {
        assert_eq!(timing(30.0, 20.0, Some(3.0)), " thw 1.5 ttc 10.0");
        assert_eq!(timing(30.0, 20.0, None), " thw 1.5 ttc ?");
        assert_eq!(timing(30.0, 20.0, Some(0.0)), " thw 1.5 ttc none");
        assert_eq!(timing(30.0, 20.0, Some(-3.0)), " thw 1.5 ttc none", "opening");
        assert_eq!(timing(30.0, 20.0, Some(0.4)), " thw 1.5 ttc none", "75 s away");
        // Standing still: the headway at 1 m/s; overlapping: 0.
        assert_eq!(timing(6.0, 0.0, Some(1.0)), " thw 6.0 ttc 6.0");
        assert_eq!(timing(-0.5, 10.0, Some(1.0)), " thw 0.0 ttc 0.0");
    }

    #[test]
    fn the_ego_length_is_the_simulated_cars() {
        assert_eq!(EGO_LENGTH, dataset_gen::sim::vehicle::VehicleParams::ego().length);
    }

    #[test]
    fn simplified_prompt_uses_the_lead_in_the_ego_lane() {
        // The nearest agent ahead is in lane 2; the lead is the one reaching into lane 1.
        let want = "scene v8\ntask: change to lane 2\nego: speed 22.6 set 25.0\nlead: gap 29.2 rel_speed -3.3\n";
        assert_eq!(scene().prompt(InputMode::Simplified), want);
        let mut s = scene();
        s.agents.clear();
        assert!(s.prompt(InputMode::Simplified).ends_with("lead: none\n"));
    }
}
