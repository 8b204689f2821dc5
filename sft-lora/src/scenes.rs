//! Scenes for every logged decision, from ground truth or from the trained
//! detector run on the logged images, with a small tracker that gives each
//! detected agent a relative velocity.
//!
//! Tracker: detections of consecutive decisions of one episode are paired by
//! minimum total centre distance (Hungarian), pairs farther apart than
//! `MAX_JUMP_M` are not the same vehicle; a paired agent's relative velocity is
//! its displacement in the ego frame over the decision period.

use bevpilot_core::assign::assign;
use dataset_gen::schema::FrameRecord;
use serde::{Deserialize, Serialize};
use train_bev::Detection;

use crate::prompt::{Scene, SceneAgent};

/// Farthest a vehicle moves relative to the ego between decisions [m].
pub const MAX_JUMP_M: f64 = 3.0;

/// Where the agents of a scene come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum SceneSource {
    /// The trained detector on the logged images, plus the tracker.
    #[default]
    Detector,
    /// The labels (privileged ground truth).
    Gt,
}

/// The ground-truth scene of a logged decision.
pub fn gt_scene(rec: &FrameRecord) -> Scene {
    Scene {
        task: rec.task,
        ego: rec.ego.clone(),
        road: rec.road.clone(),
        agents: rec
            .objects
            .iter()
            .map(|o| SceneAgent {
                x: o.x,
                y: o.y,
                w: o.w,
                l: o.l,
                vx: Some(o.vx),
                vy: Some(o.vy),
            })
            .collect(),
    }
}

/// Agents of one frame from its detections and the previous frame's
/// detections (None at an episode's first decision).
pub fn track(dets: &[Detection], previous: Option<&[Detection]>, dt: f64) -> Vec<SceneAgent> {
    let mut agents: Vec<SceneAgent> = dets
        .iter()
        .map(|d| SceneAgent {
            x: d.x,
            y: d.y,
            w: d.w,
            l: d.l,
            vx: None,
            vy: None,
        })
        .collect();
    if let Some(prev) = previous {
        let cost: Vec<f32> = dets
            .iter()
            .flat_map(|d| prev.iter().map(move |p| (d.x - p.x).hypot(d.y - p.y) as f32))
            .collect();
        for (i, j) in assign(&cost, dets.len(), prev.len()) {
            let (d, p) = (&dets[i], &prev[j]);
            if (d.x - p.x).hypot(d.y - p.y) <= MAX_JUMP_M {
                agents[i].vx = Some((d.x - p.x) / dt);
                agents[i].vy = Some((d.y - p.y) / dt);
            }
        }
    }
    agents
}

#[cfg(test)]
mod tests {
    use super::*;

    fn det(x: f64, y: f64) -> Detection {
        Detection {
            x,
            y,
            w: 1.9,
            l: 4.6,
            score: 0.9,
            yaw: None,
        }
    }

    #[test]
    fn tracker_pairs_nearby_detections_and_gives_relative_velocity() {
        let prev = [det(0.0, 20.0), det(3.5, -10.0)];
        // The lead closes by 0.3 m in 0.1 s; a new car appears far away.
        let now = [det(3.5, -9.8), det(0.0, 19.7), det(-3.5, 35.0)];
        let agents = track(&now, Some(&prev), 0.1);
        assert!((agents[1].vy.unwrap() + 3.0).abs() < 1e-9);
        assert!((agents[0].vy.unwrap() - 2.0).abs() < 1e-9);
        assert_eq!(agents[2].vy, None);
        assert!(track(&now, None, 0.1).iter().all(|a| a.vx.is_none()));
    }
}
