//! Training-time augmentation. Every transform moves the labels with the
//! pixels, in metres, so the metric scale of the view never changes:
//! - horizontal flip: x -> -x, heading -> -heading;
//! - random crop: a window of the frame's own size taken from the frame padded
//!   by its edge pixels (a translation of up to `crop_px`);
//! - small rotation about the ego, in metres (the pixels are not square), with
//!   bilinear resampling: positions rotate, headings turn by the same angle;
//! - colour jitter: brightness, contrast and saturation.
//!
//! After a geometric transform, objects are kept, dropped or clipped by the
//! dataset's filter mode.

use dataset_gen::camera::View;
use dataset_gen::labels::FilterMode;
use dataset_gen::math::wrap_deg;
use dataset_gen::schema::ObjectLabel;
use image::RgbImage;
use rand::Rng;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AugmentConfig {
    /// Probability of a horizontal flip.
    pub flip_prob: f64,
    /// Probability and largest shift [px] of the random crop.
    pub crop_prob: f64,
    pub crop_px: u32,
    /// Probability and largest angle [deg] of the rotation.
    pub rotate_prob: f64,
    pub rotate_deg: f64,
    /// Probability and strength (relative change, e.g. 0.2) of the colour jitter.
    pub jitter_prob: f64,
    pub jitter: f64,
}

impl AugmentConfig {
    pub fn none() -> Self {
        Self {
            flip_prob: 0.0,
            crop_prob: 0.0,
            crop_px: 0,
            rotate_prob: 0.0,
            rotate_deg: 0.0,
            jitter_prob: 0.0,
            jitter: 0.0,
        }
    }
}

/// Applies the configured transforms to one training sample.
pub fn augment<R: Rng>(
    img: &RgbImage,
    objects: &[ObjectLabel],
    view: &View,
    mode: FilterMode,
    cfg: &AugmentConfig,
    rng: &mut R,
) -> (RgbImage, Vec<ObjectLabel>) {
    let mut img = img.clone();
    let mut objs = objects.to_vec();
    if rng.random_bool(cfg.flip_prob.clamp(0.0, 1.0)) {
        (img, objs) = flip(&img, &objs);
    }
    if cfg.crop_px > 0 && rng.random_bool(cfg.crop_prob.clamp(0.0, 1.0)) {
        let c = cfg.crop_px as i64;
        let (du, dv) = (rng.random_range(-c..=c), rng.random_range(-c..=c));
        (img, objs) = translate(&img, &objs, view, mode, du, dv);
    }
    if cfg.rotate_deg > 0.0 && rng.random_bool(cfg.rotate_prob.clamp(0.0, 1.0)) {
        let a = rng.random_range(-cfg.rotate_deg..=cfg.rotate_deg);
        (img, objs) = rotate(&img, &objs, view, mode, a);
    }
    if cfg.jitter > 0.0 && rng.random_bool(cfg.jitter_prob.clamp(0.0, 1.0)) {
        let j = cfg.jitter;
        let mut f = || rng.random_range(1.0 - j..=1.0 + j) as f32;
        let (b, c, s) = (f(), f(), f());
        jitter(&mut img, b, c, s);
    }
    (img, objs)
}

pub fn flip(img: &RgbImage, objects: &[ObjectLabel]) -> (RgbImage, Vec<ObjectLabel>) {
    let out = image::imageops::flip_horizontal(img);
    let objs = objects
        .iter()
        .map(|o| ObjectLabel {
            x: -o.x,
            yaw: wrap_deg(-o.yaw),
            vx: -o.vx,
            ..o.clone()
        })
        .collect();
    (out, objs)
}

/// Shifts the content by (du, dv) pixels (right, down), padding with edge pixels.
pub fn translate(
    img: &RgbImage,
    objects: &[ObjectLabel],
    view: &View,
    mode: FilterMode,
    du: i64,
    dv: i64,
) -> (RgbImage, Vec<ObjectLabel>) {
    let (w, h) = img.dimensions();
    let out = RgbImage::from_fn(w, h, |u, v| {
        let su = (u as i64 - du).clamp(0, w as i64 - 1) as u32;
        let sv = (v as i64 - dv).clamp(0, h as i64 - 1) as u32;
        *img.get_pixel(su, sv)
    });
    let moved = objects.iter().map(|o| ObjectLabel {
        x: o.x + du as f64 * view.res_x,
        y: o.y - dv as f64 * view.res_y,
        ..o.clone()
    });
    (out, filter(moved, view, mode))
}

/// Rotates the scene by `deg` counter-clockwise about the ego (below the
/// image centre when the view looks ahead of it).
pub fn rotate(
    img: &RgbImage,
    objects: &[ObjectLabel],
    view: &View,
    mode: FilterMode,
    deg: f64,
) -> (RgbImage, Vec<ObjectLabel>) {
    let (w, h) = img.dimensions();
    let (s, c) = deg.to_radians().sin_cos();
    let out = RgbImage::from_fn(w, h, |u, v| {
        // Output pixel centre -> metres -> rotate back by -deg -> source pixel.
        let (x, y) = view.to_ego(u as f64 + 0.5, v as f64 + 0.5);
        let (sx, sy) = (x * c + y * s, -x * s + y * c);
        let (su, sv) = view.to_pixel(sx, sy);
        bilinear(img, su - 0.5, sv - 0.5)
    });
    let turned = objects.iter().map(|o| ObjectLabel {
        x: o.x * c - o.y * s,
        y: o.x * s + o.y * c,
        yaw: wrap_deg(o.yaw + deg),
        vx: o.vx * c - o.vy * s,
        vy: o.vx * s + o.vy * c,
        ..o.clone()
    });
    (out, filter(turned, view, mode))
}

fn bilinear(img: &RgbImage, u: f64, v: f64) -> image::Rgb<u8> {
    let (w, h) = img.dimensions();
    let u = u.clamp(0.0, w as f64 - 1.0);
    let v = v.clamp(0.0, h as f64 - 1.0);
    let (u0, v0) = (u.floor() as u32, v.floor() as u32);
    let (u1, v1) = ((u0 + 1).min(w - 1), (v0 + 1).min(h - 1));
    let (fu, fv) = (u - u0 as f64, v - v0 as f64);
    let p = |a: u32, b: u32| img.get_pixel(a, b).0.map(|x| x as f64);
    let (p00, p10, p01, p11) = (p(u0, v0), p(u1, v0), p(u0, v1), p(u1, v1));
    image::Rgb(std::array::from_fn(|i| {
        let top = p00[i] * (1.0 - fu) + p10[i] * fu;
        let bottom = p01[i] * (1.0 - fu) + p11[i] * fu;
        (top * (1.0 - fv) + bottom * fv).round().clamp(0.0, 255.0) as u8
    }))
}

/// Brightness `b`, contrast `c` (about the image mean) and saturation `s` (about each pixel's grey).
pub fn jitter(img: &mut RgbImage, b: f32, c: f32, s: f32) {
    let n = (img.width() * img.height()).max(1) as f32;
    let mean = img
        .pixels()
        .map(|p| p.0.iter().map(|&x| x as f32).sum::<f32>() / 3.0)
        .sum::<f32>()
        / n;
    for p in img.pixels_mut() {
        let grey = 0.299 * p.0[0] as f32 + 0.587 * p.0[1] as f32 + 0.114 * p.0[2] as f32;
        for ch in p.0.iter_mut() {
            let x = grey + (*ch as f32 - grey) * s;
            let x = mean + (x - mean) * c;
            *ch = (x * b).round().clamp(0.0, 255.0) as u8;
        }
    }
}

/// Keeps, drops or clips moved boxes by the filter mode.
fn filter(objects: impl Iterator<Item = ObjectLabel>, view: &View, mode: FilterMode) -> Vec<ObjectLabel> {
    objects
        .filter_map(|o| match mode {
            FilterMode::Center => view.contains(o.x, o.y).then_some(o),
            FilterMode::Full => dataset_gen::labels::ego_box_corners(o.x, o.y, o.yaw, o.w, o.l)
                .iter()
                .all(|&(x, y)| view.contains(x, y))
                .then_some(o),
            FilterMode::Clip => {
                let (x0, x1) = ((o.x - 0.5 * o.w).max(-view.half_x), (o.x + 0.5 * o.w).min(view.half_x));
                let (lo, hi) = view.y_range();
                let (y0, y1) = ((o.y - 0.5 * o.l).max(lo), (o.y + 0.5 * o.l).min(hi));
                (x1 > x0 && y1 > y0).then_some(ObjectLabel {
                    x: 0.5 * (x0 + x1),
                    y: 0.5 * (y0 + y1),
                    w: x1 - x0,
                    l: y1 - y0,
                    ..o
                })
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::load_frames;
    use crate::testutil::clear_quick_size;

    /// Every kept box's centre pixel shows its car's body colour.
    fn boxes_on_cars(img: &RgbImage, objs: &[ObjectLabel], view: &View) -> usize {
        let mut checked = 0;
        for o in objs
            .iter()
            .filter(|o| o.visibility >= 1.0 && view.inside(o.x, o.y, -3.0))
        {
            let (u, v) = view.to_pixel(o.x, o.y);
            let p = img.get_pixel(u as u32, v as u32).0;
            let d: i32 = (0..3).map(|i| (p[i] as i32 - o.color[i] as i32).abs()).max().unwrap();
            assert!(
                d <= 24,
                "box centre ({:.2}, {:.2}) shows {p:?}, car colour {:?}",
                o.x,
                o.y,
                o.color
            );
            checked += 1;
        }
        checked
    }

    #[test]
    fn geometric_augmentations_keep_boxes_on_the_vehicles() {
        let frames = load_frames(clear_quick_size()).unwrap();
        let (view, mode) = (frames.view, frames.filter_mode);
        let mut checked = [0usize; 4];
        for s in &frames.samples {
            assert_eq!(
                boxes_on_cars(&s.image, &s.objects, &view),
                boxes_on_cars(&s.image, &s.objects, &view)
            );
            let (img, objs) = flip(&s.image, &s.objects);
            checked[0] += boxes_on_cars(&img, &objs, &view);
            let (img, objs) = translate(&s.image, &s.objects, &view, mode, 5, -6);
            checked[1] += boxes_on_cars(&img, &objs, &view);
            let (img, objs) = rotate(&s.image, &s.objects, &view, mode, 3.0);
            checked[2] += boxes_on_cars(&img, &objs, &view);
            let (img, objs) = rotate(&s.image, &s.objects, &view, mode, -3.0);
            checked[3] += boxes_on_cars(&img, &objs, &view);
        }
        assert!(checked.iter().all(|&c| c >= 10), "too few boxes checked: {checked:?}");
    }

    #[test]
    fn shifted_out_boxes_are_dropped_and_jitter_keeps_labels() {
        let frames = load_frames(clear_quick_size()).unwrap();
        let s = frames.samples.iter().find(|s| !s.objects.is_empty()).unwrap();
        let view = frames.view;
        // A shift of a whole image width moves every centre out of view.
        let (_, objs) = translate(&s.image, &s.objects, &view, FilterMode::Center, view.width as i64, 0);
        assert!(objs.is_empty());
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let cfg = AugmentConfig {
            jitter_prob: 1.0,
            jitter: 0.3,
            ..AugmentConfig::none()
        };
        let (img, objs) = augment(&s.image, &s.objects, &view, frames.filter_mode, &cfg, &mut rng);
        assert_eq!(objs, s.objects);
        assert_ne!(img, s.image);
        // Flip twice is the identity.
        let (img2, objs2) = flip(&flip(&s.image, &s.objects).0, &flip(&s.image, &s.objects).1);
        assert_eq!(img2, s.image);
        for (a, b) in objs2.iter().zip(&s.objects) {
            assert!((a.x - b.x).abs() < 1e-12 && (a.yaw - b.yaw).abs() < 1e-9);
        }
    }

    use rand::SeedableRng;
}
