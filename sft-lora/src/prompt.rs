//! Structured scenes and their prompt text (study section 3.3).
//!
//! A scene S_t = {(v_t, dy_t), A_t, task}: the ego's speed, acceleration,
//! lateral offset and lane, the road, the agents around it (position x right /
//! y ahead, size, relative velocity) and the task. The text is compact and
//! deterministic (fixed field order, fixed precision, agents sorted by
//! distance); `PROMPT_VERSION` changes whenever the format does.
//!
//! `InputMode::Simplified` is the study's 1-D ablation: only the ego's speed
//! and acceleration and the lead vehicle's gap and relative speed.

use dataset_gen::schema::{EgoState, RoadInfo};
use dataset_gen::sim::scenario::Task;
use serde::{Deserialize, Serialize};

pub const PROMPT_VERSION: u32 = 1;

pub const SYSTEM: &str = "You are the driving policy of an automated car. Read the bird's-eye-view scene and answer with a maneuver token, a target-speed token, a steering token, then the reason.";

/// One agent as the scene builder sees it (ego frame, metres, m/s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SceneAgent {
    pub x: f64,
    pub y: f64,
    pub w: f64,
    pub l: f64,
    /// Relative velocity; None when the tracker has not seen it twice.
    pub vx: Option<f64>,
    pub vy: Option<f64>,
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

use bevpilot_core::config::variant_name as name;

/// Agents beyond this many are left out (the nearest are kept).
pub const MAX_AGENTS: usize = 12;

impl Scene {
    /// The lead vehicle: the nearest agent ahead whose centre lies within half
    /// a lane of the ego's lane centre.
    pub fn lead(&self) -> Option<&SceneAgent> {
        let half = 0.5 * self.road.lane_width;
        // The ego sits `lateral_offset` left of its lane centre, so the centre is that far to its right.
        let centre = self.ego.lateral_offset;
        self.agents
            .iter()
            .filter(|a| a.y > 0.0 && (a.x - centre).abs() < half)
            .min_by(|a, b| a.y.total_cmp(&b.y))
    }

    /// The user message for this scene.
    pub fn prompt(&self, mode: InputMode) -> String {
        let e = &self.ego;
        let mut s = format!("scene v{PROMPT_VERSION}\ntask: {}\n", name(&self.task));
        match mode {
            InputMode::Simplified => {
                s.push_str(&format!("ego: speed {:.1} accel {:+.1}\n", e.speed, e.accel));
                match self.lead() {
                    Some(a) => {
                        let gap = a.y - 0.5 * a.l;
                        let rel = a.vy.map(|v| format!("{v:+.1}")).unwrap_or_else(|| "?".into());
                        s.push_str(&format!("lead: gap {gap:.1} rel_speed {rel}\n"));
                    }
                    None => s.push_str("lead: none\n"),
                }
            }
            InputMode::Bev => {
                s.push_str(&format!(
                    "ego: speed {:.1} accel {:+.1} offset {:+.2} lane {}/{} heading {:+.1}\n",
                    e.speed, e.accel, e.lateral_offset, e.lane, self.road.lanes, e.heading
                ));
                s.push_str(&format!(
                    "road: lane_width {:.1} curvature {:+.4}\n",
                    self.road.lane_width, self.road.curvature
                ));
                let mut agents: Vec<&SceneAgent> = self.agents.iter().collect();
                agents.sort_by(|a, b| a.x.hypot(a.y).total_cmp(&b.x.hypot(b.y)).then(a.y.total_cmp(&b.y)));
                agents.truncate(MAX_AGENTS);
                s.push_str(&format!("agents: {}\n", agents.len()));
                for a in agents {
                    let v = match (a.vx, a.vy) {
                        (Some(vx), Some(vy)) => format!(" v {vx:+.1} {vy:+.1}"),
                        _ => " v ?".into(),
                    };
                    s.push_str(&format!("x {:+.1} y {:+.1} size {:.1} {:.1}{v}\n", a.x, a.y, a.w, a.l));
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
            task: Task::Follow,
            ego: EgoState {
                speed: 22.5752,
                accel: -1.5967,
                lateral_offset: 0.12,
                lane: 2,
                heading: 0.4,
                x: 200.0,
                y: 7.0,
                psi: 0.0,
                s: 200.0,
                d: 7.0,
            },
            road: RoadInfo {
                lanes: 3,
                lane_width: 3.5,
                curvature: 0.0012,
            },
            agents: vec![
                SceneAgent {
                    x: 3.5,
                    y: 29.575,
                    w: 1.8544,
                    l: 4.4305,
                    vx: Some(0.0),
                    vy: Some(2.4328),
                },
                SceneAgent {
                    x: 0.1,
                    y: 33.9675,
                    w: 1.8239,
                    l: 4.9526,
                    vx: Some(-0.02),
                    vy: Some(-3.279),
                },
                SceneAgent {
                    x: 0.0,
                    y: -20.73,
                    w: 1.7783,
                    l: 4.7661,
                    vx: None,
                    vy: None,
                },
            ],
        }
    }

    #[test]
    fn bev_prompt_golden() {
        let want = "scene v1\n\
task: follow\n\
ego: speed 22.6 accel -1.6 offset +0.12 lane 2/3 heading +0.4\n\
road: lane_width 3.5 curvature +0.0012\n\
agents: 3\n\
x +0.0 y -20.7 size 1.8 4.8 v ?\n\
x +3.5 y +29.6 size 1.9 4.4 v +0.0 +2.4\n\
x +0.1 y +34.0 size 1.8 5.0 v -0.0 -3.3\n";
        assert_eq!(scene().prompt(InputMode::Bev), want);
    }

    #[test]
    fn simplified_prompt_uses_the_lead_in_the_ego_lane() {
        // The agent at x = +3.5 is in the lane to the right; the lead is the one at x = +0.1.
        let want = "scene v1\ntask: follow\nego: speed 22.6 accel -1.6\nlead: gap 31.5 rel_speed -3.3\n";
        assert_eq!(scene().prompt(InputMode::Simplified), want);
        let mut s = scene();
        s.agents.clear();
        assert!(s.prompt(InputMode::Simplified).ends_with("lead: none\n"));
    }
}
