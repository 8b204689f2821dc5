//! Top-down RGB camera: renders the road, lane markings and vehicles as seen from
//! `height_m` above the ego, ego-aligned (forward is up), then applies weather.

mod weather;

use image::{Rgb, RgbImage};
use serde::{Deserialize, Serialize};

pub use weather::Weather;

use crate::math::box_corners;
use crate::sim::road::FrenetLookup;
use crate::sim::World;

/// Camera geometry. The camera looks straight down from `height_m` above a
/// point `forward_offset_m` ahead of the ego, so the view sees further ahead
/// than behind. Visible ranges: x in [-h tan(fov_x/2), h tan(fov_x/2)], y in
/// offset + [-h tan(fov_y/2), h tan(fov_y/2)].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CameraConfig {
    /// Height above the ego [m].
    pub height_m: f64,
    /// Horizontal field of view [deg], in (0, 180).
    pub fov_x_deg: f64,
    /// Vertical (forward) field of view [deg], in (0, 180).
    pub fov_y_deg: f64,
    /// How far ahead of the ego the view is centred [m].
    pub forward_offset_m: f64,
    /// Image width [px].
    pub width_px: u32,
    /// Image height [px].
    pub height_px: u32,
    /// Samples per pixel along each axis (anti-aliasing).
    pub supersample: u32,
}

impl Default for CameraConfig {
    fn default() -> Self {
        // 25 m across (three lanes and their verges) by 120 m along, from 30 m
        // behind the ego to 90 m ahead: every vehicle the expert reacts to is
        // in view. 0.3125 m per pixel both ways.
        Self {
            height_m: 20.0,
            fov_x_deg: 64.0108,
            fov_y_deg: 143.1301,
            forward_offset_m: 30.0,
            width_px: 80,
            height_px: 384,
            supersample: 2,
        }
    }
}

/// Half extents of the visible ground rectangle [m], its centre ahead of the
/// ego [m] and the ground size of one pixel [m/px].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    pub half_x: f64,
    pub half_y: f64,
    /// y of the view's centre in the ego frame (the camera's forward offset).
    pub center_y: f64,
    pub res_x: f64,
    pub res_y: f64,
    pub width: u32,
    pub height: u32,
}

impl View {
    /// Pixel coordinates `(u, v)` of an ego-frame point (x right, y forward):
    /// u = W/2 + x / res_x, v = H/2 - (y - centre_y) / res_y.
    pub fn to_pixel(&self, x: f64, y: f64) -> (f64, f64) {
        (
            self.width as f64 / 2.0 + x / self.res_x,
            self.height as f64 / 2.0 - (y - self.center_y) / self.res_y,
        )
    }

    /// Ego-frame point of pixel coordinates (the inverse of [`View::to_pixel`]).
    pub fn to_ego(&self, u: f64, v: f64) -> (f64, f64) {
        (
            (u - self.width as f64 / 2.0) * self.res_x,
            self.center_y + (self.height as f64 / 2.0 - v) * self.res_y,
        )
    }

    /// The visible y range [m]: (behind, ahead).
    pub fn y_range(&self) -> (f64, f64) {
        (self.center_y - self.half_y, self.center_y + self.half_y)
    }

    pub fn contains(&self, x: f64, y: f64) -> bool {
        self.inside(x, y, 0.0)
    }

    /// Whether the point lies in the view grown by `margin` on every side
    /// (shrunk for a negative margin).
    pub fn inside(&self, x: f64, y: f64, margin: f64) -> bool {
        x.abs() <= self.half_x + margin && (y - self.center_y).abs() <= self.half_y + margin
    }
}

impl CameraConfig {
    pub fn view(&self) -> View {
        let half_x = self.height_m * (0.5 * self.fov_x_deg).to_radians().tan();
        let half_y = self.height_m * (0.5 * self.fov_y_deg).to_radians().tan();
        View {
            half_x,
            half_y,
            center_y: self.forward_offset_m,
            res_x: 2.0 * half_x / self.width_px as f64,
            res_y: 2.0 * half_y / self.height_px as f64,
            width: self.width_px,
            height: self.height_px,
        }
    }
}

pub const ASPHALT: [u8; 3] = [72, 74, 78];
pub const MARKING: [u8; 3] = [228, 228, 220];
pub const VERGE: [u8; 3] = [74, 112, 60];
/// Width of a painted line [m].
const LINE_W: f64 = 0.15;

/// Ego pose helpers: ego-frame (x right, y forward) to world.
#[derive(Debug, Clone, Copy)]
pub struct EgoPose {
    pub x: f64,
    pub y: f64,
    pub theta: f64,
}

impl EgoPose {
    pub fn of(world: &World) -> Self {
        let s = &world.ego().state;
        Self {
            x: s.x,
            y: s.y,
            theta: s.psi,
        }
    }

    pub fn to_world(&self, x: f64, y: f64) -> (f64, f64) {
        self.to_world_rotated(self.rotation(), x, y)
    }

    /// cos and sin of the heading, for `to_world_rotated`.
    pub fn rotation(&self) -> (f64, f64) {
        (self.theta.cos(), self.theta.sin())
    }

    /// `to_world` with the heading's `rotation` computed once for many points.
    pub fn to_world_rotated(&self, (c, s): (f64, f64), x: f64, y: f64) -> (f64, f64) {
        // Forward f = (c, s); right r = (s, -c).
        (self.x + x * s + y * c, self.y - x * c + y * s)
    }
}

fn ground_color(world: &World, s: f64, d: f64) -> [u8; 3] {
    let road = &world.road;
    let (right, left) = road.edges();
    if d < right - LINE_W || d > left + LINE_W {
        return VERGE;
    }
    if (d - right).abs() < LINE_W * 0.5 + 0.05 || (d - left).abs() < LINE_W * 0.5 + 0.05 {
        return MARKING;
    }
    for i in 0..road.lanes.saturating_sub(1) {
        let line = (i as f64 + 0.5) * road.lane_width;
        if (d - line).abs() < LINE_W * 0.5 && s.rem_euclid(road.dash[0] + road.dash[1]) < road.dash[0] {
            return MARKING;
        }
    }
    ASPHALT
}

/// Colour of a vehicle body point in its own frame (`lx` forward, `ly` left):
/// the body colour, with a dark windscreen band that marks the heading.
fn body_color(color: [u8; 3], lx: f64, l: f64) -> [u8; 3] {
    if lx > 0.12 * l && lx < 0.3 * l {
        color.map(|c| (c as f64 * 0.35) as u8)
    } else {
        color
    }
}

/// Renders the clear-weather image of the current world state.
pub fn render_clear(world: &World, cam: &CameraConfig) -> RgbImage {
    let view = cam.view();
    let ego = EgoPose::of(world);
    let (w, h) = (cam.width_px as usize, cam.height_px as usize);
    let ss = cam.supersample.max(1) as usize;
    // Frenet coordinates on the grid of pixel corners, interpolated inside.
    let mut hint = world.ego().frenet.segment;
    let mut grid = vec![(0.0, 0.0); (w + 1) * (h + 1)];
    let (lookup, rotation) = (FrenetLookup::new(&world.road), ego.rotation());
    for v in 0..=h {
        for u in 0..=w {
            let (x, y) = view.to_ego(u as f64, v as f64);
            let (wx, wy) = ego.to_world_rotated(rotation, x, y);
            let f = lookup.to_frenet(wx, wy, hint);
            hint = f.segment;
            grid[v * (w + 1) + u] = (f.s, f.d);
        }
    }
    let mut acc = vec![[0u32; 3]; w * h];
    let inv = 1.0 / ss as f64;
    for v in 0..h {
        for u in 0..w {
            let g = |du: usize, dv: usize| grid[(v + dv) * (w + 1) + u + du];
            let (c00, c10, c01, c11) = (g(0, 0), g(1, 0), g(0, 1), g(1, 1));
            let px = &mut acc[v * w + u];
            for j in 0..ss {
                for i in 0..ss {
                    let (a, b) = ((i as f64 + 0.5) * inv, (j as f64 + 0.5) * inv);
                    let lerp = |p: f64, q: f64, r: f64, t: f64| {
                        (1.0 - b) * ((1.0 - a) * p + a * q) + b * ((1.0 - a) * r + a * t)
                    };
                    let s = lerp(c00.0, c10.0, c01.0, c11.0);
                    let d = lerp(c00.1, c10.1, c01.1, c11.1);
                    let c = ground_color(world, s, d);
                    for k in 0..3 {
                        px[k] += c[k] as u32;
                    }
                }
            }
        }
    }
    // Vehicles: overwrite the samples their boxes cover.
    for agent in &world.agents {
        let st = &agent.state;
        let (l, wd) = (agent.params.length, agent.params.width);
        let rel = crate::labels::to_ego_frame(&ego, st.x, st.y);
        let psi_rel = st.psi - ego.theta;
        // In the ego frame a heading of psi_rel points psi_rel + 90 deg from +x.
        let corners = box_corners(rel.0, rel.1, psi_rel + std::f64::consts::FRAC_PI_2, l, wd);
        let (mut umin, mut umax, mut vmin, mut vmax) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for (cx, cy) in corners {
            let (pu, pv) = view.to_pixel(cx, cy);
            umin = umin.min(pu);
            umax = umax.max(pu);
            vmin = vmin.min(pv);
            vmax = vmax.max(pv);
        }
        if umax < 0.0 || vmax < 0.0 || umin > w as f64 || vmin > h as f64 {
            continue;
        }
        let (u0, u1) = (umin.floor().max(0.0) as usize, (umax.ceil() as usize).min(w));
        let (v0, v1) = (vmin.floor().max(0.0) as usize, (vmax.ceil() as usize).min(h));
        // Vehicle axes in the ego frame: forward (heading psi_rel measured from +y,
        // counter-clockwise) and left.
        let (fx, fy) = (-psi_rel.sin(), psi_rel.cos());
        for v in v0..v1 {
            for u in u0..u1 {
                let mut cover = [0u32; 3];
                let mut n = 0u32;
                for j in 0..ss {
                    for i in 0..ss {
                        let (x, y) = view.to_ego(u as f64 + (i as f64 + 0.5) * inv, v as f64 + (j as f64 + 0.5) * inv);
                        let (dx, dy) = (x - rel.0, y - rel.1);
                        let lx = dx * fx + dy * fy;
                        let ly = -dx * fy + dy * fx;
                        if lx.abs() <= 0.5 * l && ly.abs() <= 0.5 * wd {
                            let c = body_color(agent.params.color, lx, l);
                            for k in 0..3 {
                                cover[k] += c[k] as u32;
                            }
                            n += 1;
                        }
                    }
                }
                if n > 0 {
                    let px = &mut acc[v * w + u];
                    let keep = (ss * ss) as u32 - n;
                    for k in 0..3 {
                        // Replace the covered share of the ground colour.
                        px[k] = px[k] * keep / (ss * ss) as u32 + cover[k];
                    }
                }
            }
        }
    }
    let n = (ss * ss) as u32;
    RgbImage::from_fn(w as u32, h as u32, |u, v| {
        let px = acc[v as usize * w + u as usize];
        Rgb([0, 1, 2].map(|k| ((px[k] + n / 2) / n) as u8))
    })
}

/// Renders the current state under `weather`; `seed` fixes its random pattern.
pub fn render(world: &World, cam: &CameraConfig, weather: Weather, seed: u64) -> RgbImage {
    let mut img = render_clear(world, cam);
    weather.apply(&mut img, seed);
    img
}
