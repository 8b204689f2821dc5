//! Weather as image degradations: rain (darker, blur, streaks, droplets) and fog
//! (low contrast towards a patchy grey veil). Deterministic for a seed.

use image::RgbImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Weather {
    Clear,
    Rain,
    Fog,
}

impl Weather {
    pub const ALL: [Weather; 3] = [Self::Clear, Self::Rain, Self::Fog];

    pub fn apply(self, img: &mut RgbImage, seed: u64) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        match self {
            Weather::Clear => {}
            Weather::Rain => rain(img, &mut rng),
            Weather::Fog => fog(img, &mut rng),
        }
    }
}

fn clamp_u8(v: f64) -> u8 {
    v.round().clamp(0.0, 255.0) as u8
}

/// Approximately normal noise (sum of uniforms) with standard deviation `sigma`.
fn noise(rng: &mut impl Rng, sigma: f64) -> f64 {
    let s: f64 = (0..4).map(|_| rng.random_range(-1.0..1.0)).sum();
    s * sigma * (3.0f64 / 4.0).sqrt()
}

fn rain(img: &mut RgbImage, rng: &mut ChaCha8Rng) {
    let (w, h) = img.dimensions();
    // Wet, darker and slightly blue-grey surface, with a light blur.
    let src = img.clone();
    for y in 0..h {
        for x in 0..w {
            let mut sum = [0.0f64; 3];
            let mut n = 0.0;
            for (dx, dy) in [(0i32, 0i32), (-1, 0), (1, 0), (0, -1), (0, 1)] {
                let (xx, yy) = (x as i32 + dx, y as i32 + dy);
                if xx >= 0 && yy >= 0 && (xx as u32) < w && (yy as u32) < h {
                    let p = src.get_pixel(xx as u32, yy as u32);
                    let wgt = if dx == 0 && dy == 0 { 2.0 } else { 1.0 };
                    for k in 0..3 {
                        sum[k] += wgt * p[k] as f64;
                    }
                    n += wgt;
                }
            }
            let grey = (sum[0] + sum[1] + sum[2]) / (3.0 * n);
            let p = img.get_pixel_mut(x, y);
            for k in 0..3 {
                let c = 0.7 * (0.75 * sum[k] / n + 0.25 * grey) + if k == 2 { 6.0 } else { 0.0 };
                p[k] = clamp_u8(c);
            }
        }
    }
    // Droplets: sparse dark speckles on the lens.
    for _ in 0..(w * h / 200) {
        let (x, y) = (rng.random_range(0..w), rng.random_range(0..h));
        let p = img.get_pixel_mut(x, y);
        let f = 1.0 + noise(rng, 0.25).clamp(-0.5, 0.5);
        for k in 0..3 {
            p[k] = clamp_u8(p[k] as f64 * f);
        }
    }
    // Streaks: short bright slanted lines.
    let streaks = (w * h / 60) as usize;
    for _ in 0..streaks {
        let (x0, y0) = (rng.random_range(0.0..w as f64), rng.random_range(0.0..h as f64));
        let len = rng.random_range(3.0..8.0);
        let alpha = rng.random_range(0.15..0.4);
        for t in 0..len as usize {
            let (x, y) = (x0 + 0.3 * t as f64, y0 + t as f64);
            if x < w as f64 && y < h as f64 {
                let p = img.get_pixel_mut(x as u32, y as u32);
                for k in 0..3 {
                    p[k] = clamp_u8((1.0 - alpha) * p[k] as f64 + alpha * 210.0);
                }
            }
        }
    }
}

fn fog(img: &mut RgbImage, rng: &mut ChaCha8Rng) {
    let (w, h) = img.dimensions();
    // Patchy density: bilinear value noise on a coarse 5 x 5 lattice.
    let lattice: Vec<f64> = (0..25).map(|_| rng.random_range(0.45..0.7)).collect();
    for y in 0..h {
        for x in 0..w {
            let (gx, gy) = (x as f64 / w as f64 * 4.0, y as f64 / h as f64 * 4.0);
            let (ix, iy) = ((gx as usize).min(3), (gy as usize).min(3));
            let (fx, fy) = (gx - ix as f64, gy - iy as f64);
            let l = |i: usize, j: usize| lattice[j * 5 + i];
            let density = (1.0 - fy) * ((1.0 - fx) * l(ix, iy) + fx * l(ix + 1, iy))
                + fy * ((1.0 - fx) * l(ix, iy + 1) + fx * l(ix + 1, iy + 1));
            let p = img.get_pixel_mut(x, y);
            for k in 0..3 {
                let veil = [196.0, 198.0, 202.0][k];
                p[k] = clamp_u8((1.0 - density) * p[k] as f64 + density * veil);
            }
        }
    }
}
