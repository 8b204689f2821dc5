//! Ego-frame labels (study section 3.2).
//!
//! World frame: x, y [m], headings counter-clockwise from +x. With the rotation
//! R(theta) = [[cos, sin], [-sin, cos]], `R(theta) (p_w - p_e)` gives the
//! (forward, left) components of a relative position; labels use the study's
//! BEV axes, **x to the right and y forward**: x = -left, y = forward.
//! The relative heading psi_rel = psi_w - theta is normalized to [-180, 180) deg,
//! counter-clockwise positive (0 = same direction as the ego).

use serde::{Deserialize, Serialize};

use crate::camera::{EgoPose, View};
use crate::math::{box_corners, round4, wrap_deg};
use crate::schema::ObjectLabel;
use crate::sim::World;

/// Which objects a frame's labels keep.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FilterMode {
    /// Keep an object when its centre is visible (full box size).
    Center,
    /// Keep only objects whose whole box is visible.
    Full,
    /// Keep partly visible objects, with the box clipped to the view.
    Clip,
}

/// Ego-frame position (x right, y forward) [m] of world point `(x, y)`.
pub fn to_ego_frame(ego: &EgoPose, x: f64, y: f64) -> (f64, f64) {
    let (dx, dy) = (x - ego.x, y - ego.y);
    let (c, s) = (ego.theta.cos(), ego.theta.sin());
    let forward = c * dx + s * dy;
    let left = -s * dx + c * dy;
    (-left, forward)
}

/// Relative heading [deg] in [-180, 180).
pub fn relative_heading_deg(psi_world: f64, theta: f64) -> f64 {
    wrap_deg((psi_world - theta).to_degrees())
}

/// Corners of an ego-frame box: centre `(x, y)`, relative heading [deg], width
/// `w` across and length `l` along the heading.
pub fn ego_box_corners(x: f64, y: f64, yaw_deg: f64, w: f64, l: f64) -> [(f64, f64); 4] {
    box_corners(x, y, yaw_deg.to_radians() + std::f64::consts::FRAC_PI_2, l, w)
}

fn polygon_area(p: &[(f64, f64)]) -> f64 {
    let n = p.len();
    0.5 * (0..n)
        .map(|i| p[i].0 * p[(i + 1) % n].1 - p[(i + 1) % n].0 * p[i].1)
        .sum::<f64>()
        .abs()
}

/// Sutherland-Hodgman clip of a convex polygon to the view's rectangle.
fn clip_to_view(poly: &[(f64, f64)], view: &View) -> Vec<(f64, f64)> {
    let (y0, y1) = view.y_range();
    // Each half plane as (axis, sign, bound): sign * coord <= bound.
    let planes = [
        (0, 1.0, view.half_x),
        (0, -1.0, view.half_x),
        (1, 1.0, y1),
        (1, -1.0, -y0),
    ];
    let mut out: Vec<(f64, f64)> = poly.to_vec();
    for (axis, sign, bound) in planes {
        let coord = |p: &(f64, f64)| sign * if axis == 0 { p.0 } else { p.1 };
        let input = std::mem::take(&mut out);
        for i in 0..input.len() {
            let (a, b) = (input[i], input[(i + 1) % input.len()]);
            let (ia, ib) = (coord(&a) <= bound, coord(&b) <= bound);
            if ia {
                out.push(a);
            }
            if ia != ib {
                let t = (bound - coord(&a)) / (coord(&b) - coord(&a));
                out.push((a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1)));
            }
        }
        if out.is_empty() {
            break;
        }
    }
    out
}

/// Visible share of a box and, for `clip`, the box shrunk to its visible part
/// (centre, w, l), measured along the box's own axes.
fn visible_part(x: f64, y: f64, yaw_deg: f64, w: f64, l: f64, view: &View) -> (f64, (f64, f64, f64, f64)) {
    let corners = ego_box_corners(x, y, yaw_deg, w, l);
    let clipped = clip_to_view(&corners, view);
    if clipped.len() < 3 {
        return (0.0, (x, y, w, l));
    }
    let vis = (polygon_area(&clipped) / (w * l)).min(1.0);
    let a = yaw_deg.to_radians() + std::f64::consts::FRAC_PI_2;
    let (fx, fy) = (a.cos(), a.sin());
    let (mut f0, mut f1, mut s0, mut s1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for (px, py) in &clipped {
        let (dx, dy) = (px - x, py - y);
        let f = dx * fx + dy * fy;
        let s = -dx * fy + dy * fx;
        f0 = f0.min(f);
        f1 = f1.max(f);
        s0 = s0.min(s);
        s1 = s1.max(s);
    }
    let (fc, sc) = (0.5 * (f0 + f1), 0.5 * (s0 + s1));
    let cx = x + fc * fx - sc * fy;
    let cy = y + fc * fy + sc * fx;
    (vis, (cx, cy, s1 - s0, f1 - f0))
}

/// Labels of every non-ego vehicle kept by `mode` in `view`.
pub fn label_objects(world: &World, view: &View, mode: FilterMode) -> Vec<ObjectLabel> {
    let ego = EgoPose::of(world);
    let e = world.ego();
    let (evx, evy) = e.state.velocity();
    let (ego_vs, _) = world
        .road
        .frenet_velocity(e.frenet.s, e.frenet.d, e.state.v, e.state.psi);
    let mut out = Vec::new();
    for agent in world.agents.iter().skip(1) {
        let st = &agent.state;
        let (x, y) = to_ego_frame(&ego, st.x, st.y);
        let reach = 0.5 * agent.params.length.hypot(agent.params.width);
        if !view.inside(x, y, reach) {
            continue;
        }
        let yaw = relative_heading_deg(st.psi, ego.theta);
        let (w, l) = (agent.params.width, agent.params.length);
        let (vis, clipped) = visible_part(x, y, yaw, w, l, view);
        let keep = match mode {
            FilterMode::Center => view.contains(x, y),
            FilterMode::Full => vis >= 1.0 - 1e-9,
            FilterMode::Clip => vis > 0.0,
        };
        if !keep {
            continue;
        }
        let (bx, by, bw, bl) = if mode == FilterMode::Clip {
            clipped
        } else {
            (x, y, w, l)
        };
        let (vx, vy) = st.velocity();
        // Relative velocity rotated like positions (ego at the origin).
        let rel_v = to_ego_frame(
            &EgoPose {
                x: 0.0,
                y: 0.0,
                theta: ego.theta,
            },
            vx - evx,
            vy - evy,
        );
        let f = &agent.frenet;
        let (vs, vd) = world.road.frenet_velocity(f.s, f.d, st.v, st.psi);
        out.push(ObjectLabel {
            id: agent.id,
            x: round4(bx),
            y: round4(by),
            w: round4(bw),
            l: round4(bl),
            yaw: round4(yaw),
            speed: round4(st.v),
            vx: round4(rel_v.0),
            vy: round4(rel_v.1),
            ds: round4(f.s - e.frenet.s),
            d: round4(f.d),
            vs: round4(vs - ego_vs),
            vd: round4(vd),
            visibility: round4(vis),
            color: agent.params.color,
        });
    }
    out
}

/// Whether a label lies inside the view as its filter mode promises (with a
/// tolerance for the 1e-4 rounding of written labels).
pub fn label_in_view(o: &ObjectLabel, view: &View, mode: FilterMode) -> bool {
    let tol = 1e-3;
    let inside = |(x, y): (f64, f64), slack: f64| view.inside(x, y, slack);
    let vis_ok = o.visibility > 0.0 && o.visibility <= 1.0 + tol;
    match mode {
        FilterMode::Center => vis_ok && inside((o.x, o.y), tol),
        FilterMode::Full => {
            vis_ok
                && o.visibility >= 1.0 - tol
                && ego_box_corners(o.x, o.y, o.yaw, o.w, o.l)
                    .iter()
                    .all(|&c| inside(c, tol))
        }
        FilterMode::Clip => {
            // A box fitted along its own axes around a clipped polygon may stick
            // out by its rotation against the view axes: each corner by at
            // most (w + l) |sin yaw|.
            let slack = (o.w + o.l) * o.yaw.to_radians().sin().abs() + tol;
            vis_ok
                && ego_box_corners(o.x, o.y, o.yaw, o.w, o.l)
                    .iter()
                    .all(|&c| inside(c, slack))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::CameraConfig;
    use std::f64::consts::FRAC_PI_2;

    fn close(a: (f64, f64), b: (f64, f64)) -> bool {
        (a.0 - b.0).abs() < 1e-9 && (a.1 - b.1).abs() < 1e-9
    }

    #[test]
    fn ego_frame_hand_computed() {
        // Ego heading +x: a vehicle 10 m ahead and 2 m to the left.
        let ego = EgoPose {
            x: 5.0,
            y: 5.0,
            theta: 0.0,
        };
        assert!(close(to_ego_frame(&ego, 15.0, 7.0), (-2.0, 10.0)));
        // theta = 90 deg (heading +y): world +y is forward, world +x is to the right.
        let ego = EgoPose {
            x: 0.0,
            y: 0.0,
            theta: FRAC_PI_2,
        };
        assert!(close(to_ego_frame(&ego, 0.0, 10.0), (0.0, 10.0)));
        assert!(close(to_ego_frame(&ego, 10.0, 0.0), (10.0, 0.0)));
        assert!(close(to_ego_frame(&ego, -3.0, -4.0), (-3.0, -4.0)));
        // theta = 180 deg: world -x is forward.
        let ego = EgoPose {
            x: 1.0,
            y: 0.0,
            theta: std::f64::consts::PI,
        };
        assert!(close(to_ego_frame(&ego, -9.0, 1.0), (1.0, 10.0)));
        // Round trip through the camera's inverse.
        let ego = EgoPose {
            x: 3.0,
            y: -2.0,
            theta: 0.7,
        };
        let (wx, wy) = ego.to_world(1.5, -4.0);
        assert!(close(to_ego_frame(&ego, wx, wy), (1.5, -4.0)));
    }

    #[test]
    fn relative_heading_wraps() {
        assert!((relative_heading_deg(0.0, 0.0)).abs() < 1e-12);
        // 170 deg - (-170 deg) = 340 deg -> -20 deg.
        assert!((relative_heading_deg(170f64.to_radians(), -170f64.to_radians()) + 20.0).abs() < 1e-9);
        assert!((relative_heading_deg(-170f64.to_radians(), 170f64.to_radians()) - 20.0).abs() < 1e-9);
        // Exactly opposite is -180 (the interval is half open).
        assert_eq!(relative_heading_deg(std::f64::consts::PI, 0.0), -180.0);
    }

    #[test]
    fn fov_ranges() {
        let cam = CameraConfig {
            height_m: 20.0,
            fov_x_deg: 90.0,
            fov_y_deg: 60.0,
            forward_offset_m: 0.0,
            width_px: 100,
            height_px: 50,
            ..Default::default()
        };
        let v = cam.view();
        assert!((v.half_x - 20.0).abs() < 1e-9);
        assert!((v.half_y - 20.0 * (30f64).to_radians().tan()).abs() < 1e-9);
        assert!((v.res_x - 0.4).abs() < 1e-9);
        let (u, vv) = v.to_pixel(4.0, 2.0 * v.res_y);
        assert!((u - 60.0).abs() < 1e-9 && (vv - 23.0).abs() < 1e-9);
        // A forward offset moves the ego below the centre of the image.
        let ahead = CameraConfig {
            forward_offset_m: 5.0,
            ..cam
        }
        .view();
        let (_, v_ego) = ahead.to_pixel(0.0, 0.0);
        assert!((v_ego - (25.0 + 5.0 / ahead.res_y)).abs() < 1e-9);
        assert!(close(ahead.to_ego(60.0, 23.0), (4.0, 5.0 + 2.0 * ahead.res_y)));
        assert_eq!(ahead.y_range(), (5.0 - ahead.half_y, 5.0 + ahead.half_y));
        assert!(ahead.contains(0.0, 5.0 + ahead.half_y - 0.1) && !ahead.contains(0.0, -ahead.half_y));
    }

    #[test]
    fn the_quick_view_covers_what_the_expert_reacts_to() {
        let (behind, ahead) = CameraConfig::default().view().y_range();
        assert!(ahead >= 90.0 - 1e-3 && behind <= -30.0 + 1e-3, "{behind} .. {ahead}");
    }

    #[test]
    fn filter_modes() {
        let cam = CameraConfig {
            fov_x_deg: 90.0,
            fov_y_deg: 90.0,
            forward_offset_m: 0.0,
            ..Default::default()
        };
        let view = cam.view(); // |x|, |y| <= 20 m
                               // A 2 x 4 m box, aligned, centre at y = 19 (front 2 m cut off).
        let (vis, (cx, cy, w, l)) = visible_part(0.0, 19.0, 0.0, 2.0, 4.0, &view);
        assert!((vis - 0.75).abs() < 1e-9);
        assert!(close((cx, cy), (0.0, 18.5)) && (w - 2.0).abs() < 1e-9 && (l - 3.0).abs() < 1e-9);
        // Fully inside.
        assert_eq!(visible_part(5.0, 5.0, 30.0, 2.0, 4.0, &view).0, 1.0);
        // Centre outside, partly visible.
        let (vis, _) = visible_part(0.0, 21.0, 0.0, 2.0, 4.0, &view);
        assert!((vis - 0.25).abs() < 1e-9);
        // Completely outside.
        assert_eq!(visible_part(0.0, 30.0, 0.0, 2.0, 4.0, &view).0, 0.0);
    }

    #[test]
    fn each_filter_mode_on_a_world() {
        use crate::sim::idm::Idm;
        use crate::sim::vehicle::VehicleParams;
        use crate::sim::world::{Driver, World};
        use crate::sim::{Density, Road, ScenarioConfig};
        let cam = CameraConfig {
            fov_y_deg: 126.87,
            forward_offset_m: 0.0,
            ..CameraConfig::default()
        };
        let view = cam.view();
        assert!((view.half_y - 40.0).abs() < 1e-3);
        let road = Road::straight(3, 3.5, 3000.0);
        let mut world = World::new(
            ScenarioConfig::default(),
            road,
            Density::Low,
            1,
            (500.0, 1, 20.0),
            Idm::highway(25.0),
        );
        // Centres 10 m (inside), 39.5 m (front cut off), 41.5 m (centre out, rear in), 50 m (out) ahead.
        for ahead in [10.0, 39.5, 41.5, 50.0] {
            world.spawn(
                VehicleParams::car([200, 30, 30]),
                500.0 + ahead,
                1,
                20.0,
                Idm::highway(25.0),
                Driver::External,
            );
        }
        let ys = |mode| {
            label_objects(&world, &view, mode)
                .iter()
                .map(|o| o.y)
                .collect::<Vec<_>>()
        };
        assert_eq!(ys(FilterMode::Center), vec![10.0, 39.5]);
        assert_eq!(ys(FilterMode::Full), vec![10.0]);
        let clip = label_objects(&world, &view, FilterMode::Clip);
        assert_eq!(clip.len(), 3);
        // Clipped to the view edge at y = 40: 39.5 - 2.3 .. 40 and 41.5 - 2.3 .. 40.
        assert!(
            (clip[1].l - 2.8).abs() < 1e-3 && (clip[1].y - 38.6).abs() < 1e-3,
            "{:?}",
            clip[1]
        );
        assert!(
            (clip[2].l - 0.8).abs() < 1e-3 && (clip[2].visibility - 0.8 / 4.6).abs() < 1e-3,
            "{:?}",
            clip[2]
        );
        for mode in [FilterMode::Center, FilterMode::Full, FilterMode::Clip] {
            for o in label_objects(&world, &view, mode) {
                assert!(label_in_view(&o, &view, mode), "{mode:?} {o:?}");
            }
        }
        // A full-mode label that sticks out is caught.
        let mut out = label_objects(&world, &view, FilterMode::Center)[1].clone();
        assert!(!label_in_view(&out, &view, FilterMode::Full));
        out.y = 45.0;
        assert!(!label_in_view(&out, &view, FilterMode::Center));
    }
}
