//! Structured scenes and their prompt text (study section 3.3).
//!
//! A scene S_t = {(v_t, dy_t), A_t, task}: the ego's speed, set speed,
//! acceleration, lane and offset in it and heading, the road, the agents
//! around it and the task. Agents are placed on the road (the map a car
//! has): the lanes they occupy, their distance ahead along the road `ds`
//! (centre to centre, negative behind), their size and their along-road
//! speed relative to the ego `dv` as the tracker estimates it. The text is
//! compact and deterministic (fixed field order and precision, agents sorted
//! by distance); `PROMPT_VERSION` changes whenever the format does.
//!
//! `InputMode::Simplified` is the study's 1-D ablation: only the ego's speed,
//! set speed and acceleration and the lead vehicle's gap and relative speed.

use dataset_gen::schema::{EgoState, RoadInfo};
use dataset_gen::sim::road::LANE_OVERLAP_M;
use dataset_gen::sim::scenario::Task;
use serde::{Deserialize, Serialize};

pub const PROMPT_VERSION: u32 = 2;

pub const SYSTEM: &str = "You are the driving policy of an automated car. Read the bird's-eye-view scene and answer with a maneuver token, a target-speed token, a steering token, then the reason.";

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
    /// Ego speed/acceleration and the lead's gap and relative speed only.
    Simplified,
}

/// Agents beyond this many are left out (the nearest are kept).
pub const MAX_AGENTS: usize = 12;

/// Length of the ego car [m], for bumper gaps.
pub const EGO_LENGTH: f64 = 4.6;

impl Scene {
    /// The lanes an agent occupies (it reaches more than 0.3 m into them).
    pub fn lanes_of(&self, a: &SceneAgent) -> Vec<usize> {
        let w = self.road.lane_width;
        (0..self.road.lanes)
            .filter(|&l| 0.5 * (w + a.w) - (a.d - l as f64 * w).abs() > LANE_OVERLAP_M)
            .collect()
    }

    /// The lead vehicle: the nearest agent ahead occupying the ego's lane.
    pub fn lead(&self) -> Option<&SceneAgent> {
        self.agents
            .iter()
            .filter(|a| a.ds > 0.0 && self.lanes_of(a).contains(&self.ego.lane))
            .min_by(|a, b| a.ds.total_cmp(&b.ds))
    }

    /// The user message for this scene.
    pub fn prompt(&self, mode: InputMode) -> String {
        let e = &self.ego;
        let mut s = format!("scene v{PROMPT_VERSION}\ntask: {}\n", self.task.text());
        let ego = format!("ego: speed {:.1} set {:.1} accel {:+.1}", e.speed, e.set_speed, e.accel);
        match mode {
            InputMode::Simplified => {
                s.push_str(&format!("{ego}\n"));
                match self.lead() {
                    Some(a) => {
                        let gap = a.ds - 0.5 * (a.l + EGO_LENGTH);
                        let rel = a.vs.map(|v| format!("{v:+.1}")).unwrap_or_else(|| "?".into());
                        s.push_str(&format!("lead: gap {gap:.1} rel_speed {rel}\n"));
                    }
                    None => s.push_str("lead: none\n"),
                }
            }
            InputMode::Bev => {
                s.push_str(&format!(
                    "{ego} lane {}/{} offset {:+.2} heading {:+.1}\n",
                    e.lane, self.road.lanes, e.lateral_offset, e.heading
                ));
                s.push_str(&format!(
                    "road: lane_width {:.1} curvature {:+.4}\n",
                    self.road.lane_width, self.road.curvature
                ));
                let mut agents: Vec<&SceneAgent> =
                    self.agents.iter().filter(|a| !self.lanes_of(a).is_empty()).collect();
                agents.sort_by(|a, b| a.ds.abs().total_cmp(&b.ds.abs()).then(a.d.total_cmp(&b.d)));
                agents.truncate(MAX_AGENTS);
                s.push_str(&format!("agents: {}\n", agents.len()));
                for a in agents {
                    let lanes: Vec<String> = self.lanes_of(a).iter().map(|l| l.to_string()).collect();
                    let v = a.vs.map(|v| format!("{v:+.1}")).unwrap_or_else(|| "?".into());
                    s.push_str(&format!(
                        "lane {} ds {:+.1} dv {v} size {:.1} {:.1}\n",
                        lanes.join("/"),
                        a.ds,
                        a.w,
                        a.l
                    ));
                }
            }
        }
        s
    }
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

    #[test]
    fn bev_prompt_golden() {
        let want = "scene v2\n\
task: change to lane 2\n\
ego: speed 22.6 set 25.0 accel -1.6 lane 1/3 offset +0.12 heading +0.4\n\
road: lane_width 3.5 curvature +0.0012\n\
agents: 3\n\
lane 1 ds -20.7 dv ? size 1.8 4.8\n\
lane 2 ds +29.6 dv +2.4 size 1.9 4.4\n\
lane 1/2 ds +34.0 dv -3.3 size 1.8 5.0\n";
        assert_eq!(scene().prompt(InputMode::Bev), want);
    }

    #[test]
    fn simplified_prompt_uses_the_lead_in_the_ego_lane() {
        // The nearest agent ahead is in lane 2; the lead is the one reaching into lane 1.
        let want =
            "scene v2\ntask: change to lane 2\nego: speed 22.6 set 25.0 accel -1.6\nlead: gap 29.2 rel_speed -3.3\n";
        assert_eq!(scene().prompt(InputMode::Simplified), want);
        let mut s = scene();
        s.agents.clear();
        assert!(s.prompt(InputMode::Simplified).ends_with("lead: none\n"));
    }
}
