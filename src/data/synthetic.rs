//! A synthetic stereo generator: textured layered scenes with exact dense disparity, for
//! quick training runs and tests (no real scene needed).
//!
//! A scene is a background whose disparity varies linearly with the row (a ground-plane-like
//! slant) and a few fronto-parallel foreground layers (rectangles and ellipses) at larger
//! disparities. Every layer carries a continuous procedural texture defined in left-image
//! coordinates, so the right image is rendered exactly: right pixel `(x, y)` shows the
//! front-most layer that covers left position `(x + d, y)`, with that layer's texture there.
//! Occlusions follow from the depth order. Ground truth is the left-view disparity.

use crate::io::disparity::Disparity;
use crate::io::image::RgbImage;
use crate::rng::SplitMix64;

/// A generated stereo pair with its exact left-view disparity.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticPair {
    /// Left image.
    pub left: RgbImage,
    /// Right image.
    pub right: RgbImage,
    /// Exact disparity of the left view (every pixel valid).
    pub disparity: Disparity,
}

/// Settings of the generator.
#[derive(Debug, Clone, Copy, serde::Serialize, serde::Deserialize, PartialEq)]
pub struct SyntheticConfig {
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Smallest disparity (background at the top row), px.
    pub min_disp: f32,
    /// Largest disparity of the nearest layer, px (below the network's max_disp).
    pub max_disp: f32,
    /// Number of foreground layers.
    pub layers: usize,
    /// Probability that a surface (the background or a layer) is weakly textured: almost
    /// uniform colour with faint noise, like walls, road and car bodies in real scenes. Such
    /// surfaces are where stereo matching is ambiguous and sparsity expansion covers large
    /// regions, i.e. where guidance carries information the images do not; without them
    /// (0, the default and the first checkpoint's setting) a network has little reason to
    /// learn to read the guidance.
    #[serde(default)]
    pub weak_texture: f32,
}

impl Default for SyntheticConfig {
    fn default() -> Self {
        Self {
            width: 512,
            height: 256,
            min_disp: 4.0,
            max_disp: 120.0,
            layers: 6,
            weak_texture: 0.0,
        }
    }
}

/// A continuous random texture: a few sinusoids plus bilinear value noise, per channel.
#[derive(Debug, Clone)]
struct Texture {
    base: [f32; 3],
    waves: Vec<(f32, f32, f32, [f32; 3])>, // (kx, ky, phase, amplitude per channel)
    noise_scale: f32,
    noise_amp: f32,
    seed: u64,
}

fn hash(seed: u64, x: i64, y: i64) -> f32 {
    let mut s = SplitMix64(
        seed ^ (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F),
    );
    (s.next_u64() >> 40) as f32 / (1u64 << 24) as f32
}

impl Texture {
    fn random(rng: &mut SplitMix64) -> Self {
        let mut u = || (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        let base = [u(), u(), u()];
        let n = 2 + (u() * 3.0) as usize;
        let waves = (0..n)
            .map(|_| {
                let f = 0.02 + 0.5 * u() * u();
                let a = u() * std::f32::consts::TAU;
                (
                    f * a.cos(),
                    f * a.sin(),
                    u() * std::f32::consts::TAU,
                    [0.25 * u(), 0.25 * u(), 0.25 * u()],
                )
            })
            .collect();
        Self {
            base,
            waves,
            noise_scale: 1.0 + 6.0 * u(),
            noise_amp: 0.1 + 0.3 * u(),
            seed: rng.next_u64(),
        }
    }

    fn sample(&self, x: f32, y: f32) -> [f32; 3] {
        let (gx, gy) = (x / self.noise_scale, y / self.noise_scale);
        let (ix, iy) = (gx.floor() as i64, gy.floor() as i64);
        let (fx, fy) = (gx - ix as f32, gy - iy as f32);
        let mut out = self.base;
        for (c, o) in out.iter_mut().enumerate() {
            let s = self.seed.wrapping_add(c as u64);
            let n = (hash(s, ix, iy) * (1.0 - fx) + hash(s, ix + 1, iy) * fx) * (1.0 - fy)
                + (hash(s, ix, iy + 1) * (1.0 - fx) + hash(s, ix + 1, iy + 1) * fx) * fy;
            *o += self.noise_amp * (n - 0.5);
            for &(kx, ky, ph, amp) in &self.waves {
                *o += amp[c] * (kx * x + ky * y + ph).sin();
            }
        }
        out.map(|v| v.clamp(0.0, 1.0))
    }

    /// Turns the texture into a weak one: faint noise (amplitude 0.004-0.02, i.e. 1-5 grey
    /// levels) and faint low-frequency shading, the base colour kept.
    fn weaken(&mut self, rng: &mut SplitMix64) {
        let mut u = || (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        self.noise_amp = 0.004 + 0.016 * u();
        let shade = 0.02 * u();
        for wave in &mut self.waves {
            wave.0 *= 0.1;
            wave.1 *= 0.1;
            wave.3 = [shade; 3];
        }
    }
}

#[derive(Debug, Clone)]
enum Shape {
    Rect { x0: f32, y0: f32, x1: f32, y1: f32 },
    Ellipse { cx: f32, cy: f32, rx: f32, ry: f32 },
}

impl Shape {
    fn contains(&self, x: f32, y: f32) -> bool {
        match *self {
            Shape::Rect { x0, y0, x1, y1 } => x >= x0 && x < x1 && y >= y0 && y < y1,
            Shape::Ellipse { cx, cy, rx, ry } => {
                let (dx, dy) = ((x - cx) / rx, (y - cy) / ry);
                dx * dx + dy * dy <= 1.0
            }
        }
    }
}

/// Generates the scene numbered `seed` (the same seed always gives the same pair).
pub fn generate(config: &SyntheticConfig, seed: u64) -> SyntheticPair {
    let (w, h) = (config.width, config.height);
    let mut rng = SplitMix64(seed ^ 0x5EED_0F5C_E4E5);
    let u = |rng: &mut SplitMix64| (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
    let span = config.max_disp - config.min_disp;
    // Background: disparity grows linearly from the top row to the bottom row.
    let bg_top = config.min_disp + 0.1 * span * u(&mut rng);
    let bg_bottom = bg_top + 0.35 * span * u(&mut rng);
    let mut bg_tex = Texture::random(&mut rng);
    // Foreground layers, sorted far to near.
    let mut layers: Vec<(f32, Shape, Texture)> = (0..config.layers)
        .map(|_| {
            let d = bg_bottom.max(bg_top) + (config.max_disp - bg_bottom.max(bg_top)) * u(&mut rng);
            let (cx, cy) = (u(&mut rng) * w as f32, u(&mut rng) * h as f32);
            let (sx, sy) = (
                (0.08 + 0.3 * u(&mut rng)) * w as f32,
                (0.08 + 0.4 * u(&mut rng)) * h as f32,
            );
            let shape = if u(&mut rng) < 0.5 {
                Shape::Rect {
                    x0: cx - sx / 2.0,
                    y0: cy - sy / 2.0,
                    x1: cx + sx / 2.0,
                    y1: cy + sy / 2.0,
                }
            } else {
                Shape::Ellipse {
                    cx,
                    cy,
                    rx: sx / 2.0,
                    ry: sy / 2.0,
                }
            };
            (d, shape, Texture::random(&mut rng))
        })
        .collect();
    // Weak textures come from a separate random stream, so that `weak_texture = 0` gives
    // exactly the scenes of the generator without the option.
    if config.weak_texture > 0.0 {
        let mut weak = SplitMix64(seed ^ 0x3EA6_7E47_03E5);
        let mut maybe = |t: &mut Texture| {
            if u(&mut weak) < config.weak_texture {
                t.weaken(&mut weak);
            }
        };
        maybe(&mut bg_tex);
        for l in &mut layers {
            maybe(&mut l.2);
        }
    }
    layers.sort_by(|a, b| a.0.total_cmp(&b.0));
    let bg_disp = |y: f32| bg_top + (bg_bottom - bg_top) * y / (h.max(2) - 1) as f32;

    let mut left = vec![0f32; w * h * 3];
    let mut right = vec![0f32; w * h * 3];
    let mut disp = vec![0f32; w * h];
    for y in 0..h {
        let yf = y as f32;
        for x in 0..w {
            let xf = x as f32;
            // Left view: the nearest layer containing the pixel.
            let (d, c) = match layers.iter().rev().find(|l| l.1.contains(xf, yf)) {
                Some((d, _, t)) => (*d, t.sample(xf, yf)),
                None => (bg_disp(yf), bg_tex.sample(xf, yf)),
            };
            disp[y * w + x] = d;
            left[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&c);
            // Right view: the nearest layer whose left position x + d covers this pixel.
            let c = match layers.iter().rev().find(|l| l.1.contains(xf + l.0, yf)) {
                Some((d, _, t)) => t.sample(xf + d, yf),
                None => bg_tex.sample(xf + bg_disp(yf), yf),
            };
            right[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&c);
        }
    }
    // Quantise to 8 bits like a camera (and like the official preprocessing expects).
    let q = |v: Vec<f32>| v.into_iter().map(|x| (x * 255.0).round() / 255.0).collect();
    SyntheticPair {
        left: RgbImage {
            width: w,
            height: h,
            data: q(left),
        },
        right: RgbImage {
            width: w,
            height: h,
            data: q(right),
        },
        disparity: Disparity {
            width: w,
            height: h,
            data: disp,
        },
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_are_deterministic_varied_and_within_range() {
        let cfg = SyntheticConfig {
            width: 96,
            height: 48,
            min_disp: 2.0,
            max_disp: 30.0,
            layers: 3,
            weak_texture: 0.0,
        };
        let a = generate(&cfg, 3);
        assert_eq!(a, generate(&cfg, 3));
        assert_ne!(a.left, generate(&cfg, 4).left);
        assert!(a.disparity.data.iter().all(|&d| (2.0..=30.0).contains(&d)));
        assert!(a.left.data.iter().all(|&v| (0.0..=1.0).contains(&v)));
        // Texture, not flat colour: neighbouring pixels differ somewhere.
        assert!(a.left.data.windows(6).any(|p| (p[0] - p[3]).abs() > 0.02));
    }

    #[test]
    fn weak_textures_keep_the_geometry_and_let_expansion_cover_more() {
        use crate::guidance::expansion::cross_expand;
        use crate::guidance::hints::SparseHints;
        let cfg = SyntheticConfig {
            width: 160,
            height: 96,
            min_disp: 2.0,
            max_disp: 30.0,
            layers: 3,
            weak_texture: 0.0,
        };
        let weak_cfg = SyntheticConfig {
            weak_texture: 1.0,
            ..cfg
        };
        let coverage = |p: &SyntheticPair| {
            let hints = SparseHints::sample_from_gt(&p.disparity, 0.05, 1).unwrap();
            let rgb: Vec<u8> = p
                .left
                .data
                .iter()
                .map(|v| (v * 255.0).round() as u8)
                .collect();
            let f = cross_expand(&rgb, &hints, 15.0, 30).unwrap();
            f.disp.iter().filter(|&&d| d > 0.0).count() as f64 / f.disp.len() as f64
        };
        let mut sums = (0.0, 0.0);
        for seed in 0..4 {
            let (a, b) = (generate(&cfg, seed), generate(&weak_cfg, seed));
            assert_eq!(a.disparity, b.disparity, "scene {seed}: geometry changed");
            assert_ne!(a.left, b.left);
            sums.0 += coverage(&a);
            sums.1 += coverage(&b);
        }
        // Measured: 5 % hints cover 62 % of textured scenes and all but a few pixels of weak
        // ones (tau 15, L 30).
        let (a, b) = (sums.0 / 4.0, sums.1 / 4.0);
        assert!(b > 0.95 && b > a + 0.2, "coverage {a} -> {b}");
    }
}
