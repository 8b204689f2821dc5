//! Scenes for every logged decision, from ground truth or from the trained
//! detector run on the logged images, with a tracker that places each
//! detection on the road and estimates its speed.
//!
//! Placing: a detection's ego-frame centre goes to the world through the
//! ego's pose, then to road coordinates (s, d) through the road's geometry
//! (the map), so `ds` is the distance along the road and `d` the lateral
//! position that decides its lane, on curves too.
//!
//! Tracking: detections of consecutive decisions are paired with the tracks
//! by minimum total distance to where each track predicts them
//! (Hungarian), within `MAX_JUMP_M`; a track unseen for more than
//! `MAX_MISSES` decisions ends. A track's velocity is the least-squares
//! slope of its last `WINDOW` positions (about 0.7 s), reported once it has
//! `MIN_POINTS` of them: one 0.1 s difference of positions with 0.1 m of
//! noise would be +-1 m/s of noise, the fit over 8 is about +-0.2 m/s.

use std::collections::VecDeque;

use bevpilot_core::assign::assign;
use dataset_gen::camera::EgoPose;
use dataset_gen::schema::{EgoState, FrameRecord};
use dataset_gen::sim::Road;
use serde::{Deserialize, Serialize};
use train_bev::Detection;

use crate::prompt::{Scene, SceneAgent};

/// Farthest a tracked vehicle moves from where it was predicted between decisions [m].
pub const MAX_JUMP_M: f64 = 3.0;
/// Positions the velocity fit uses.
pub const WINDOW: usize = 8;
/// Positions a track needs before it reports a velocity.
pub const MIN_POINTS: usize = 3;
/// Decisions a track survives without a detection.
pub const MAX_MISSES: usize = 2;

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
                ds: o.ds,
                d: o.d,
                w: o.w,
                l: o.l,
                vs: Some(o.vs),
                vd: Some(o.vd),
            })
            .collect(),
    }
}

/// Road coordinates (ds ahead of the ego, d) of an ego-frame point.
pub fn on_road(road: &Road, ego: &EgoState, x: f64, y: f64) -> (f64, f64) {
    let pose = EgoPose {
        x: ego.x,
        y: ego.y,
        theta: ego.psi.to_radians(),
    };
    let (wx, wy) = pose.to_world(x, y);
    let f = road.to_frenet(wx, wy, 0);
    (f.s - ego.s, f.d)
}

#[derive(Debug, Clone)]
struct Track {
    /// (time [s], ds, d), oldest first, at most `WINDOW`.
    history: VecDeque<(f64, f64, f64)>,
    misses: usize,
}

/// Least-squares slope of `y` over `t`.
fn slope(points: impl Iterator<Item = (f64, f64)> + Clone) -> f64 {
    let n = points.clone().count() as f64;
    let (mt, my) = points.clone().fold((0.0, 0.0), |(a, b), (t, y)| (a + t / n, b + y / n));
    let (num, den) = points.fold((0.0, 0.0), |(a, b), (t, y)| {
        (a + (t - mt) * (y - my), b + (t - mt) * (t - mt))
    });
    if den > 0.0 {
        num / den
    } else {
        0.0
    }
}

impl Track {
    fn velocity(&self) -> (f64, f64) {
        (
            slope(self.history.iter().map(|&(t, s, _)| (t, s))),
            slope(self.history.iter().map(|&(t, _, d)| (t, d))),
        )
    }

    /// Where the track expects its vehicle at time `t`.
    fn predict(&self, t: f64) -> (f64, f64) {
        let &(t0, s, d) = self.history.back().expect("a track has a position");
        let (vs, vd) = if self.history.len() >= 2 {
            self.velocity()
        } else {
            (0.0, 0.0)
        };
        (s + vs * (t - t0), d + vd * (t - t0))
    }
}

/// The tracker of one episode.
#[derive(Debug, Clone, Default)]
pub struct Tracker {
    tracks: Vec<Track>,
}

impl Tracker {
    pub fn new() -> Self {
        Self::default()
    }

    /// The agents at time `t` from this decision's detections, placed on
    /// `road` from the ego state `ego`.
    pub fn update(&mut self, t: f64, road: &Road, ego: &EgoState, dets: &[Detection]) -> Vec<SceneAgent> {
        let placed: Vec<(f64, f64)> = dets.iter().map(|d| on_road(road, ego, d.x, d.y)).collect();
        let predicted: Vec<(f64, f64)> = self.tracks.iter().map(|tr| tr.predict(t)).collect();
        let cost: Vec<f32> = placed
            .iter()
            .flat_map(|p| predicted.iter().map(move |q| (p.0 - q.0).hypot(p.1 - q.1) as f32))
            .collect();
        let mut matched = vec![None; placed.len()];
        for (i, j) in assign(&cost, placed.len(), predicted.len()) {
            if (cost[i * predicted.len() + j] as f64) <= MAX_JUMP_M {
                matched[i] = Some(j);
            }
        }
        let mut seen = vec![false; self.tracks.len()];
        let mut agents = Vec::with_capacity(dets.len());
        for (i, (det, &(ds, d))) in dets.iter().zip(&placed).enumerate() {
            let track = match matched[i] {
                Some(j) => {
                    seen[j] = true;
                    j
                }
                None => {
                    self.tracks.push(Track {
                        history: VecDeque::with_capacity(WINDOW),
                        misses: 0,
                    });
                    seen.push(true);
                    self.tracks.len() - 1
                }
            };
            let tr = &mut self.tracks[track];
            if tr.history.len() == WINDOW {
                tr.history.pop_front();
            }
            tr.history.push_back((t, ds, d));
            tr.misses = 0;
            let v = (tr.history.len() >= MIN_POINTS).then(|| tr.velocity());
            agents.push(SceneAgent {
                ds,
                d,
                w: det.w,
                l: det.l,
                vs: v.map(|v| v.0),
                vd: v.map(|v| v.1),
            });
        }
        for (tr, seen) in self.tracks.iter_mut().zip(&seen) {
            if !seen {
                tr.misses += 1;
            }
        }
        self.tracks.retain(|tr| tr.misses <= MAX_MISSES);
        agents
    }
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

    fn ego(s: f64) -> EgoState {
        EgoState::on_straight(s, 1, 3.5, 20.0)
    }

    #[test]
    fn detections_are_placed_on_the_road_and_tracked_to_a_filtered_velocity() {
        let road = Road::straight(3, 3.5, 3000.0);
        let mut tr = Tracker::new();
        // The ego at 20 m/s; a lead 30 m ahead in its lane at 17 m/s (closing
        // at 3 m/s), seen with +-0.1 m of noise; a car in the lane to the left.
        let noise = [0.08, -0.1, 0.05, -0.06, 0.1, -0.03, 0.07, -0.09, 0.02, 0.0];
        let mut last = Vec::new();
        for (k, n) in noise.iter().enumerate() {
            let t = 0.1 * k as f64;
            let e = ego(500.0 + 20.0 * t);
            let dets = [det(0.0, 30.0 - 3.0 * t + n), det(-3.5, -10.0 + 1.0 * t)];
            last = tr.update(t, &road, &e, &dets);
            if k + 1 < MIN_POINTS {
                assert!(last.iter().all(|a| a.vs.is_none()), "step {k}");
            }
        }
        let lead = last[0];
        assert!(
            (lead.d - 3.5).abs() < 1e-6 && (lead.ds - (30.0 - 2.7)).abs() < 0.01,
            "{lead:?}"
        );
        assert!((lead.vs.unwrap() + 3.0).abs() < 0.25, "{lead:?}");
        // x -3.5 (to the left) is lane 2, d = 7.
        assert!((last[1].d - 7.0).abs() < 1e-6 && (last[1].vs.unwrap() - 1.0).abs() < 1e-6);
        // A detection far from every track starts a new one, without a velocity.
        let e = ego(500.0 + 20.0);
        let fresh = tr.update(1.0, &road, &e, &[det(3.5, 60.0)]);
        assert_eq!(fresh[0].vs, None);
    }

    #[test]
    fn on_a_curve_the_road_decides_the_lane() {
        // A left curve of radius 300 m from s = 0: a car 60 m ahead in the
        // ego's lane sits about 6 m to the left of the ego's straight-ahead line.
        let mut road = Road::straight(3, 3.5, 3000.0);
        road.segments[0].kappa = 1.0 / 300.0;
        let (wx, wy, psi) = road.to_world(0.0, 3.5);
        let e = EgoState {
            x: wx,
            y: wy,
            psi: psi.to_degrees(),
            s: 0.0,
            ..ego(0.0)
        };
        let (x_lead, y_lead, _) = road.to_world(60.0, 3.5);
        let (x, y) = dataset_gen::labels::to_ego_frame(
            &EgoPose {
                x: e.x,
                y: e.y,
                theta: psi,
            },
            x_lead,
            y_lead,
        );
        assert!(x < -5.0, "the lead is {x} m to the side in the ego frame");
        let (ds, d) = on_road(&road, &e, x, y);
        assert!((ds - 60.0).abs() < 1e-6 && (d - 3.5).abs() < 1e-6, "{ds} {d}");
    }
}
