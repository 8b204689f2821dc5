//! Multi-lane road made of straight and constant-curvature segments, with exact
//! Frenet coordinates.
//!
//! The reference line is the centre of lane 0 (the rightmost lane). `s` is the arc
//! length along it [m], `d` the signed lateral offset [m], positive to the left.
//! Lane `i` has its centre at `d = i * lane_width`.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::math::wrap_pi;

/// How far a body must reach into a lane to occupy it [m].
pub const LANE_OVERLAP_M: f64 = 0.3;

/// Road geometry and its random generation ranges.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoadConfig {
    /// Number of lanes (lane 0 is the rightmost).
    pub lanes: usize,
    /// Lane width [m].
    pub lane_width_m: f64,
    /// Total length of the reference line [m].
    pub length_m: f64,
    /// Length of the first, straight segment where episodes start [m].
    pub lead_in_m: f64,
    /// Length range of straight segments [m].
    pub straight_m: [f64; 2],
    /// Radius range of curved segments [m].
    pub curve_radius_m: [f64; 2],
    /// Turning-angle range of one curved segment [deg].
    pub curve_angle_deg: [f64; 2],
    /// Probability that a segment after a straight one is curved.
    pub curve_probability: f64,
    /// Length of one lane-marking dash and of the gap after it [m].
    pub dash_m: [f64; 2],
}

impl Default for RoadConfig {
    fn default() -> Self {
        Self {
            lanes: 3,
            lane_width_m: 3.5,
            length_m: 3000.0,
            lead_in_m: 400.0,
            straight_m: [150.0, 400.0],
            curve_radius_m: [300.0, 900.0],
            curve_angle_deg: [8.0, 35.0],
            curve_probability: 0.7,
            dash_m: [3.0, 9.0],
        }
    }
}

/// One segment of the reference line: constant curvature `kappa` [1/m]
/// (0 for straight, > 0 turning left).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Segment {
    pub s0: f64,
    pub length: f64,
    pub kappa: f64,
    pub x0: f64,
    pub y0: f64,
    pub psi0: f64,
}

impl Segment {
    /// Point and heading of the reference line at arc length `ds` into the segment.
    fn at(&self, ds: f64) -> (f64, f64, f64) {
        let psi = self.psi0 + self.kappa * ds;
        if self.kappa == 0.0 {
            (self.x0 + ds * self.psi0.cos(), self.y0 + ds * self.psi0.sin(), psi)
        } else {
            let r = 1.0 / self.kappa;
            (
                self.x0 + r * (psi.sin() - self.psi0.sin()),
                self.y0 - r * (psi.cos() - self.psi0.cos()),
                psi,
            )
        }
    }

    /// The segment's start direction and (for an arc) circle centre, which
    /// every local lookup needs.
    fn frame(&self) -> SegmentFrame {
        let (c, s) = (self.psi0.cos(), self.psi0.sin());
        let centre = if self.kappa == 0.0 {
            (0.0, 0.0)
        } else {
            // Centre of the circle: p0 + r * n0 with n0 = (-sin, cos).
            let r = 1.0 / self.kappa;
            (self.x0 - r * s, self.y0 + r * c)
        };
        SegmentFrame { c, s, centre }
    }

    /// Local Frenet coordinates `(ds, d)` of a world point relative to this
    /// segment, given its `frame`.
    fn local(&self, f: &SegmentFrame, x: f64, y: f64) -> (f64, f64) {
        if self.kappa == 0.0 {
            let (dx, dy) = (x - self.x0, y - self.y0);
            return (f.c * dx + f.s * dy, -f.s * dx + f.c * dy);
        }
        let r = 1.0 / self.kappa;
        let (rx, ry) = (x - f.centre.0, y - f.centre.1);
        let dist = rx.hypot(ry);
        let sign = self.kappa.signum();
        // Point = C + (r - d) * u(psi), u = (sin psi, -cos psi).
        let (ux, uy) = (sign * rx / dist, sign * ry / dist);
        let psi = ux.atan2(-uy);
        (wrap_pi(psi - self.psi0) / self.kappa, r - sign * dist)
    }
}

/// What a segment's local lookups share: cos and sin of its start heading
/// and its circle's centre (unused when straight).
#[derive(Debug, Clone, Copy)]
struct SegmentFrame {
    c: f64,
    s: f64,
    centre: (f64, f64),
}

/// Frenet lookups of many points on one road (a rendered frame's pixel
/// grid): the same results as `Road::to_frenet`, bit for bit, with every
/// segment's frame computed once and, for a point well inside the hinted
/// segment, without evaluating its neighbours.
pub struct FrenetLookup<'a> {
    road: &'a Road,
    frames: Vec<SegmentFrame>,
    /// Per segment: how far from the reference line [m] a point well inside
    /// it can only belong to it.
    reach: Vec<f64>,
}

/// A point this far [m] past a segment's ends, or closer, may also lie in
/// its neighbour's range.
const JOINT_MARGIN_M: f64 = 1.0;

impl<'a> FrenetLookup<'a> {
    pub fn new(road: &'a Road) -> Self {
        let segs = &road.segments;
        let frames = segs.iter().map(Segment::frame).collect();
        // Laterally within half the tightest radius among a segment and its
        // neighbours, a point well inside the segment lies in neither
        // neighbour's range: the segments join tangentially, so their end
        // normals separate the ranges that far out.
        let reach = (0..segs.len())
            .map(|i| {
                let near = &segs[i.saturating_sub(1)..(i + 2).min(segs.len())];
                let kappa = near.iter().map(|g| g.kappa.abs()).fold(0.0, f64::max);
                0.5 / kappa
            })
            .collect();
        Self { road, frames, reach }
    }

    /// `Road::to_frenet(x, y, hint)`.
    pub fn to_frenet(&self, x: f64, y: f64, hint: usize) -> Frenet {
        let i = hint.min(self.frames.len() - 1);
        let seg = &self.road.segments[i];
        let (ds, d) = seg.local(&self.frames[i], x, y);
        if ds > JOINT_MARGIN_M && ds < seg.length - JOINT_MARGIN_M && d.abs() < self.reach[i] {
            // The search's only candidate.
            return Frenet {
                s: seg.s0 + ds,
                d,
                segment: i,
            };
        }
        self.road.frenet_with(hint, |i, seg| seg.local(&self.frames[i], x, y))
    }
}

/// Frenet position on the road.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frenet {
    /// Arc length along the reference line [m].
    pub s: f64,
    /// Lateral offset from the lane-0 centre, positive to the left [m].
    pub d: f64,
    /// Index of the segment that holds `s` (a hint for the next lookup).
    pub segment: usize,
}

/// The road: its lanes and the segments of its reference line (what a map
/// holds; serialised with each episode).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Road {
    pub lanes: usize,
    pub lane_width: f64,
    pub segments: Vec<Segment>,
    pub dash: [f64; 2],
}

impl Road {
    /// A straight road (used by tests and benchmarks).
    pub fn straight(lanes: usize, lane_width: f64, length: f64) -> Self {
        let seg = Segment {
            s0: 0.0,
            length,
            kappa: 0.0,
            x0: 0.0,
            y0: 0.0,
            psi0: 0.0,
        };
        Self {
            lanes,
            lane_width,
            segments: vec![seg],
            dash: [3.0, 9.0],
        }
    }

    /// A random road: a straight lead-in, then straight and curved segments.
    pub fn generate(cfg: &RoadConfig, rng: &mut impl Rng) -> Self {
        let mut road = Self::straight(cfg.lanes, cfg.lane_width_m, cfg.lead_in_m.min(cfg.length_m));
        road.dash = cfg.dash_m;
        let mut last_curved = false;
        while road.length() < cfg.length_m {
            let curved = !last_curved && rng.random_bool(cfg.curve_probability.clamp(0.0, 1.0));
            let (length, kappa) = if curved {
                let radius = uniform(rng, cfg.curve_radius_m);
                let angle = uniform(rng, cfg.curve_angle_deg).to_radians();
                let sign = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
                (radius * angle, sign / radius)
            } else {
                (uniform(rng, cfg.straight_m), 0.0)
            };
            let length = length.min(cfg.length_m - road.length()).max(1.0);
            road.push(length, kappa);
            last_curved = curved;
        }
        road
    }

    fn push(&mut self, length: f64, kappa: f64) {
        let last = *self.segments.last().expect("road has a segment");
        let (x0, y0, psi0) = last.at(last.length);
        let s0 = last.s0 + last.length;
        self.segments.push(Segment {
            s0,
            length,
            kappa,
            x0,
            y0,
            psi0,
        });
    }

    pub fn length(&self) -> f64 {
        self.segments.last().map_or(0.0, |s| s.s0 + s.length)
    }

    /// Centre of lane `lane` as a lateral offset [m].
    pub fn lane_center(&self, lane: usize) -> f64 {
        lane as f64 * self.lane_width
    }

    /// Lateral offsets of the right and left road edges [m].
    pub fn edges(&self) -> (f64, f64) {
        let half = 0.5 * self.lane_width;
        (-half, (self.lanes as f64 - 0.5) * self.lane_width)
    }

    /// Nearest lane to a lateral offset.
    pub fn lane_of(&self, d: f64) -> usize {
        let lane = (d / self.lane_width).round();
        lane.clamp(0.0, (self.lanes - 1) as f64) as usize
    }

    pub fn on_road(&self, d: f64) -> bool {
        let (right, left) = self.edges();
        (right..=left).contains(&d)
    }

    /// Whether a body `width` wide at lateral position `d` occupies `lane`:
    /// it overlaps the lane by more than 0.3 m.
    pub fn occupies(&self, d: f64, width: f64, lane: usize) -> bool {
        super::neighbours::occupies(self.lane_width, d, width, lane)
    }

    /// The lanes a body `width` wide at lateral position `d` occupies, in order.
    pub fn occupied_lanes(&self, d: f64, width: f64) -> Vec<usize> {
        (0..self.lanes).filter(|&l| self.occupies(d, width, l)).collect()
    }

    /// Along-road and lateral speed [m/s] of a vehicle at Frenet `(s, d)`
    /// moving at `v` with world heading `psi`.
    pub fn frenet_velocity(&self, s: f64, d: f64, v: f64, psi: f64) -> (f64, f64) {
        let (road_psi, kappa) = self.heading_curvature(s);
        let rel = psi - road_psi;
        (v * rel.cos() / (1.0 - kappa * d), v * rel.sin())
    }

    fn segment_index(&self, s: f64) -> usize {
        let idx = self.segments.partition_point(|seg| seg.s0 + seg.length < s);
        idx.min(self.segments.len() - 1)
    }

    /// World position `(x, y)` and road heading [rad] at Frenet `(s, d)`.
    pub fn to_world(&self, s: f64, d: f64) -> (f64, f64, f64) {
        let seg = &self.segments[self.segment_index(s)];
        let (x, y, psi) = seg.at(s - seg.s0);
        (x - d * psi.sin(), y + d * psi.cos(), psi)
    }

    /// Road heading [rad] and curvature [1/m] at arc length `s`.
    pub fn heading_curvature(&self, s: f64) -> (f64, f64) {
        let seg = &self.segments[self.segment_index(s)];
        (seg.psi0 + seg.kappa * (s - seg.s0), seg.kappa)
    }

    /// Frenet coordinates of a world point. `hint` is the segment of a nearby
    /// earlier lookup; the search widens from there.
    pub fn to_frenet(&self, x: f64, y: f64, hint: usize) -> Frenet {
        self.frenet_with(hint, |_, seg| seg.local(&seg.frame(), x, y))
    }

    /// `to_frenet` of the point whose local coordinates relative to segment
    /// `i` are `local(i, segment)`.
    fn frenet_with(&self, hint: usize, local: impl Fn(usize, &Segment) -> (f64, f64)) -> Frenet {
        let n = self.segments.len();
        let hint = hint.min(n - 1);
        let mut best: Option<Frenet> = None;
        for radius in [1usize, n] {
            let lo = hint.saturating_sub(radius);
            let hi = (hint + radius).min(n - 1);
            for i in lo..=hi {
                let seg = &self.segments[i];
                let (ds, d) = local(i, seg);
                let first = i == 0;
                let last = i == n - 1;
                let inside = (ds >= 0.0 || first) && (ds <= seg.length || last);
                if inside && best.is_none_or(|b| d.abs() < b.d.abs()) {
                    best = Some(Frenet {
                        s: seg.s0 + ds,
                        d,
                        segment: i,
                    });
                }
            }
            if best.is_some() {
                break;
            }
        }
        // Points in the gap on the outside of a kink between two segments belong to
        // the joint between them.
        best.unwrap_or_else(|| {
            let seg = &self.segments[hint];
            let (ds, d) = local(hint, seg);
            Frenet {
                s: seg.s0 + ds.clamp(0.0, seg.length),
                d,
                segment: hint,
            }
        })
    }
}

fn uniform(rng: &mut impl Rng, range: [f64; 2]) -> f64 {
    if range[1] > range[0] {
        rng.random_range(range[0]..range[1])
    } else {
        range[0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn frenet_round_trip_on_curved_road() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let road = Road::generate(&RoadConfig::default(), &mut rng);
        assert!(road.segments.iter().any(|s| s.kappa != 0.0));
        let mut hint = 0;
        for i in 0..600 {
            let s = 5.0 + i as f64 * 4.9;
            let d = -1.5 + (i % 7) as f64 * 1.5;
            let (x, y, _) = road.to_world(s, d);
            let f = road.to_frenet(x, y, hint);
            hint = f.segment;
            assert!((f.s - s).abs() < 1e-6, "s {s} -> {}", f.s);
            assert!((f.d - d).abs() < 1e-6, "d {d} -> {}", f.d);
        }
    }

    /// The lookup a frame's pixel grid uses gives `to_frenet`'s results bit
    /// for bit: points over the camera's whole range around positions along
    /// 20 random roads, joints and verges included, with the hint a grid
    /// walk carries (the previous point's segment) and a stale one.
    #[test]
    fn the_frame_lookup_is_to_frenet() {
        let mut rng = ChaCha8Rng::seed_from_u64(8);
        let mut shortcuts = 0;
        let (mut points, mut centre) = (0, 0.0);
        for _ in 0..20 {
            let road = Road::generate(&RoadConfig::default(), &mut rng);
            let lookup = FrenetLookup::new(&road);
            let mut hint = 0;
            for k in 0..20_000 {
                // Frames of 50 points each around a random position.
                if k % 50 == 0 {
                    centre = rng.random_range(0.0..road.length());
                }
                let s = (centre + rng.random_range(-40.0..100.0)).clamp(0.0, road.length());
                let d = rng.random_range(-20.0..30.0);
                let (x, y, _) = road.to_world(s, d);
                let (x, y) = (x + rng.random_range(-2.0..2.0), y + rng.random_range(-2.0..2.0));
                for h in [hint, rng.random_range(0..road.segments.len())] {
                    let want = road.to_frenet(x, y, h);
                    assert_eq!(lookup.to_frenet(x, y, h), want, "({x}, {y}) hint {h}");
                    let seg = &road.segments[h];
                    let (ds, _) = seg.local(&seg.frame(), x, y);
                    shortcuts += usize::from(ds > JOINT_MARGIN_M && ds < seg.length - JOINT_MARGIN_M);
                    points += 1;
                    hint = want.segment;
                }
            }
        }
        assert!(shortcuts > points / 3, "{shortcuts} of {points}");
    }

    #[test]
    fn arc_geometry_matches_circle() {
        let mut road = Road::straight(3, 3.5, 100.0);
        road.push(std::f64::consts::FRAC_PI_2 * 200.0, 1.0 / 200.0);
        // A quarter circle of radius 200 turning left ends at (300, 200), heading 90 deg.
        let (x, y, psi) = road.to_world(road.length(), 0.0);
        assert!((x - 300.0).abs() < 1e-9 && (y - 200.0).abs() < 1e-9);
        assert!((psi - std::f64::consts::FRAC_PI_2).abs() < 1e-12);
        // Left offset on a left curve moves towards the centre.
        let (x, y, _) = road.to_world(road.length(), 3.5);
        assert!((x - 296.5).abs() < 1e-9 && (y - 200.0).abs() < 1e-9);
    }

    #[test]
    fn lanes_and_edges() {
        let road = Road::straight(3, 3.5, 100.0);
        assert_eq!(road.edges(), (-1.75, 8.75));
        assert_eq!(road.lane_of(3.0), 1);
        assert_eq!(road.lane_of(-5.0), 0);
        assert_eq!(road.lane_of(50.0), 2);
        assert!(road.on_road(8.7) && !road.on_road(8.8));
    }
}
