//! A synthetic stereo generator: textured layered scenes with exact dense disparity, for
//! quick training runs and tests (no real scene needed).
//!
//! A scene is a background whose disparity varies linearly with the row (a ground-plane-like
//! slant) and a few foreground layers (rectangles and ellipses; with [`SyntheticConfig::thin`]
//! also thin bars and spoked wheels) at larger disparities, fronto-parallel by default or,
//! with [`SyntheticConfig::slant`], slanted planes. Every layer
//! carries a continuous procedural texture defined in left-image coordinates, so the right
//! image is rendered exactly: right pixel `(x, y)` shows the front-most layer (largest
//! disparity) whose left position `x_l` with `x_l - d(x_l, y) = x` it covers, with that
//! layer's texture at `x_l`. Occlusions follow from the depth order. Ground truth is the
//! left-view disparity.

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
    /// Largest disparity gradient of a foreground layer, px per px along x and along y (each
    /// drawn uniformly in `[-slant, slant]`): slanted surfaces like walls seen at an angle,
    /// table tops and car sides, where the disparity of one surface changes across it. 0 (the
    /// default and every shipped checkpoint's setting) keeps the layers fronto-parallel and
    /// the scenes exactly as before. Below 1 so that every layer stays visible in the right
    /// view in order.
    #[serde(default)]
    pub slant: f32,
    /// Probability that a foreground layer is a thin structure instead of a rectangle or an
    /// ellipse: a bar 1.5-7.5 px wide (poles, handlebars, fence posts) or a wheel (an
    /// elliptical rim 2-8 px wide with up to 12 spokes 1-3 px wide). Real scenes are full of
    /// them, and their depth edges and the occlusions beside them are where most of the error
    /// left on a held-out scene is (`benches/error_anatomy.py`); blocks and discs have few
    /// such pixels. 0 (the default and the setting of every checkpoint before
    /// `configs/guided_prior_thin.toml`) gives exactly the scenes as before.
    #[serde(default)]
    pub thin: f32,
    /// Largest curvature of a foreground layer, px of disparity per px² along x and along y
    /// (each drawn uniformly in `[-curve, curve]`, then scaled down so that the layer keeps
    /// its disparity in range and its view in order): bulging and hollow surfaces (car
    /// bodies, cylinders, a motorcycle's tank), on which a plane fitted to a few hints is only
    /// right near them. 0 (the default and every checkpoint's setting) gives exactly the
    /// scenes as before.
    #[serde(default)]
    pub curve: f32,
    /// Contrast of the richly textured surfaces: their sinusoids' and value noise's
    /// amplitudes times this (weak surfaces keep theirs). At 1 (the default and every
    /// checkpoint's setting) the colour varies so fast that the first expansion layer reaches
    /// 12 % of the pixels from 0.5 % hints, against 54-89 % on real images
    /// (`benches/expansion_coverage.py`); 0.5 reaches 49 %.
    #[serde(default = "unit_contrast")]
    pub texture_contrast: f32,
    /// Probability that a foreground layer takes the background's texture (another noise
    /// seed): an object in front of a surface of its own colour, whose edge no colour region
    /// stops at, as on real images where colour and depth edges part. 0 (the default and
    /// every checkpoint's setting) gives exactly the scenes as before.
    #[serde(default)]
    pub camouflage: f32,
}

/// The default `texture_contrast`: the generator's textures as they always were.
fn unit_contrast() -> f32 {
    1.0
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
            slant: 0.0,
            thin: 0.0,
            curve: 0.0,
            texture_contrast: 1.0,
            camouflage: 0.0,
        }
    }
}

impl SyntheticConfig {
    /// The validation scenes of the tuning examples (`examples/tune_prior.rs`,
    /// `examples/write_scenes.rs`; seeds 90000.., far from every training seed): 512 x 256
    /// like the training crops, 8 layers at 4-96 px, half the surfaces weakly textured,
    /// fronto-parallel.
    pub const VALIDATION: Self = Self {
        width: 512,
        height: 256,
        min_disp: 4.0,
        max_disp: 96.0,
        layers: 8,
        weak_texture: 0.5,
        slant: 0.0,
        thin: 0.0,
        curve: 0.0,
        texture_contrast: 1.0,
        camouflage: 0.0,
    };

    /// The scenes of the video measurements (`examples/temporal.rs`, `bench --stream`):
    /// 5 layers at 4-80 px, half the surfaces weakly textured, slants up to 0.2 px/px.
    pub fn video(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            min_disp: 4.0,
            max_disp: 80.0,
            layers: 5,
            weak_texture: 0.5,
            slant: 0.2,
            thin: 0.0,
            curve: 0.0,
            texture_contrast: 1.0,
            camouflage: 0.0,
        }
    }
}

/// A foreground layer: disparity `d + gx u + gy v + kx u² + ky v²` (`u = x - cx`,
/// `v = y - cy`; a plane where `kx = ky = 0`) over a shape.
#[derive(Debug, Clone)]
struct Layer {
    d: f32,
    gx: f32,
    gy: f32,
    kx: f32,
    ky: f32,
    cx: f32,
    cy: f32,
    shape: Shape,
    tex: Texture,
}

impl Layer {
    fn disp(&self, x: f32, y: f32) -> f32 {
        // A plane's value is unchanged: kx = ky = 0 adds exact zeros.
        let (u, v) = (x - self.cx, y - self.cy);
        self.d + self.gx * u + self.gy * v + self.kx * u * u + self.ky * v * v
    }

    /// The left position `x_l` this layer shows at right pixel `(x, y)`: the solution of
    /// `x_l - disp(x_l, y) = x` (one within the layer, as `|gx| + 2 |kx| |u| < 1` there);
    /// NaN where a curved layer has none (its shape contains no NaN).
    fn left_x(&self, x: f32, y: f32) -> f32 {
        if self.kx == 0.0 && self.ky == 0.0 {
            // The plane's closed form, exactly as before curvature existed.
            return (x + self.d - self.gx * self.cx + self.gy * (y - self.cy)) / (1.0 - self.gx);
        }
        // kx u² - (1 - gx) u + c = 0 with c = x - cx + d + gy v + ky v²; the root on the
        // increasing branch of x_l - disp, in the form that stays exact as kx -> 0.
        let v = y - self.cy;
        let c = x - self.cx + self.d + self.gy * v + self.ky * v * v;
        let b = 1.0 - self.gx;
        let disc = b * b - 4.0 * self.kx * c;
        if disc < 0.0 {
            return f32::NAN;
        }
        self.cx + 2.0 * c / (b + disc.sqrt())
    }
}

/// A continuous random texture: a few sinusoids plus bilinear value noise, per channel.
#[derive(Debug, Clone)]
struct Texture {
    /// The texture is drawn at `(x - shift.0, y - shift.1)`: moved with its layer.
    shift: (f32, f32),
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
    /// A random texture whose sinusoids and value noise have `contrast` times their usual
    /// amplitudes (`SyntheticConfig::texture_contrast`).
    fn random(rng: &mut SplitMix64, contrast: f32) -> Self {
        let c = contrast;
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
                    [0.25 * u() * c, 0.25 * u() * c, 0.25 * u() * c],
                )
            })
            .collect();
        Self {
            shift: (0.0, 0.0),
            base,
            waves,
            noise_scale: 1.0 + 6.0 * u(),
            noise_amp: (0.1 + 0.3 * u()) * c,
            seed: rng.next_u64(),
        }
    }

    fn sample(&self, x: f32, y: f32) -> [f32; 3] {
        let (x, y) = (x - self.shift.0, y - self.shift.1);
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
    Rect {
        x0: f32,
        y0: f32,
        x1: f32,
        y1: f32,
    },
    Ellipse {
        cx: f32,
        cy: f32,
        rx: f32,
        ry: f32,
    },
    /// A straight bar through `(cx, cy)` along `(cos, sin)`: `half_len` along it,
    /// `half_width` across.
    Bar {
        cx: f32,
        cy: f32,
        cos: f32,
        sin: f32,
        half_len: f32,
        half_width: f32,
    },
    /// A wheel: the `rim` px inside the ellipse's boundary and `spokes` lines through the
    /// hub at angles `phase + k pi / spokes`, each `spoke` px wide, within the ellipse.
    Wheel {
        cx: f32,
        cy: f32,
        rx: f32,
        ry: f32,
        rim: f32,
        spokes: u32,
        spoke: f32,
        phase: f32,
    },
}

impl Shape {
    fn contains(&self, x: f32, y: f32) -> bool {
        match *self {
            Shape::Rect { x0, y0, x1, y1 } => x >= x0 && x < x1 && y >= y0 && y < y1,
            Shape::Ellipse { cx, cy, rx, ry } => {
                let (dx, dy) = ((x - cx) / rx, (y - cy) / ry);
                dx * dx + dy * dy <= 1.0
            }
            Shape::Bar {
                cx,
                cy,
                cos,
                sin,
                half_len,
                half_width,
            } => {
                let (dx, dy) = (x - cx, y - cy);
                (dx * cos + dy * sin).abs() <= half_len && (dy * cos - dx * sin).abs() <= half_width
            }
            Shape::Wheel {
                cx,
                cy,
                rx,
                ry,
                rim,
                spokes,
                spoke,
                phase,
            } => {
                let (dx, dy) = (x - cx, y - cy);
                let rho = ((dx / rx).powi(2) + (dy / ry).powi(2)).sqrt();
                if rho > 1.0 {
                    return false;
                }
                // Distance to the boundary, px, along the ray (exact on a circle).
                if (1.0 - rho) * rx.min(ry) <= rim {
                    return true;
                }
                (0..spokes).any(|k| {
                    let a = phase + k as f32 * std::f32::consts::PI / spokes as f32;
                    (dx * a.sin() - dy * a.cos()).abs() <= spoke / 2.0
                })
            }
        }
    }

    /// Half the width and half the height of the bounding box.
    fn half_extent(&self) -> (f32, f32) {
        match *self {
            Shape::Rect { x0, y0, x1, y1 } => ((x1 - x0) / 2.0, (y1 - y0) / 2.0),
            Shape::Ellipse { rx, ry, .. } | Shape::Wheel { rx, ry, .. } => (rx, ry),
            Shape::Bar {
                cos,
                sin,
                half_len,
                half_width,
                ..
            } => (
                half_len * cos.abs() + half_width * sin.abs(),
                half_len * sin.abs() + half_width * cos.abs(),
            ),
        }
    }

    /// The same shape moved by `(dx, dy)`.
    fn moved(&self, dx: f32, dy: f32) -> Self {
        let mut s = self.clone();
        match &mut s {
            Shape::Rect { x0, y0, x1, y1 } => {
                (*x0, *y0, *x1, *y1) = (*x0 + dx, *y0 + dy, *x1 + dx, *y1 + dy);
            }
            Shape::Ellipse { cx, cy, .. }
            | Shape::Bar { cx, cy, .. }
            | Shape::Wheel { cx, cy, .. } => {
                (*cx, *cy) = (*cx + dx, *cy + dy);
            }
        }
        s
    }

    /// A thin structure centred at `(cx, cy)` of a `w x h` scene: a bar (half the time) or
    /// a wheel, sizes as [`SyntheticConfig::thin`] says.
    fn thin(cx: f32, cy: f32, w: f32, h: f32, rng: &mut SplitMix64) -> Self {
        let mut u = || (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
        if u() < 0.5 {
            let a = u() * std::f32::consts::PI;
            Shape::Bar {
                cx,
                cy,
                cos: a.cos(),
                sin: a.sin(),
                half_len: (0.05 + 0.3 * u()) * w,
                half_width: 0.75 + 3.0 * u(),
            }
        } else {
            let r = (0.06 + 0.2 * u()) * w.min(h);
            Shape::Wheel {
                cx,
                cy,
                rx: r,
                ry: r * (0.6 + 0.4 * u()),
                rim: 2.0 + 6.0 * u(),
                spokes: (u() * 13.0) as u32,
                spoke: 1.0 + 2.0 * u(),
                phase: u() * std::f32::consts::PI,
            }
        }
    }
}

/// The hit with the largest disparity of `(disparity, layer, x)` hits, ties to the last.
fn nearest<'a>(hits: impl Iterator<Item = (f32, &'a Layer, f32)>) -> Option<(f32, &'a Layer, f32)> {
    hits.fold(None, |best, hit| match best {
        Some(b) if b.0 > hit.0 => Some(b),
        _ => Some(hit),
    })
}

/// A generated scene before it is rendered: the background (disparity from `bg_top` at the
/// top row to `bg_bottom` at the bottom, its texture moved by `camera * disparity`) and the
/// layers, far to near.
#[derive(Debug, Clone)]
struct Scene {
    w: usize,
    h: usize,
    bg_top: f32,
    bg_bottom: f32,
    bg_tex: Texture,
    /// Image shift of the background per px of disparity (a sideways camera motion).
    camera: f32,
    layers: Vec<Layer>,
}

/// Generates the scene numbered `seed` (the same seed always gives the same pair).
pub fn generate(config: &SyntheticConfig, seed: u64) -> SyntheticPair {
    render(&scene(config, seed)).0
}

fn scene(config: &SyntheticConfig, seed: u64) -> Scene {
    let (w, h) = (config.width, config.height);
    let mut rng = SplitMix64(seed ^ 0x5EED_0F5C_E4E5);
    let u = |rng: &mut SplitMix64| (rng.next_u64() >> 40) as f32 / (1u64 << 24) as f32;
    let span = config.max_disp - config.min_disp;
    // Background: disparity grows linearly from the top row to the bottom row.
    let bg_top = config.min_disp + 0.1 * span * u(&mut rng);
    let bg_bottom = bg_top + 0.35 * span * u(&mut rng);
    let mut bg_tex = Texture::random(&mut rng, config.texture_contrast);
    // Foreground layers, sorted far to near.
    let mut layers: Vec<Layer> = (0..config.layers)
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
            Layer {
                d,
                gx: 0.0,
                gy: 0.0,
                kx: 0.0,
                ky: 0.0,
                cx,
                cy,
                shape,
                tex: Texture::random(&mut rng, config.texture_contrast),
            }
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
            maybe(&mut l.tex);
        }
    }
    // Thin structures likewise: each layer, with probability `thin`, becomes a bar or a
    // wheel at the same centre and depth.
    if config.thin > 0.0 {
        let mut th = SplitMix64(seed ^ 0x7412_57A1_CE55);
        for l in &mut layers {
            if u(&mut th) < config.thin {
                l.shape = Shape::thin(l.cx, l.cy, w as f32, h as f32, &mut th);
            }
        }
    }
    // Slants likewise from their own stream. The gradient is clipped so that the layer's
    // disparity stays within [min_disp, max_disp] over its bounding box (kept in range like
    // the fronto-parallel layers).
    if config.slant > 0.0 {
        let mut sl = SplitMix64(seed ^ 0x51A7_7ED5_CE4E);
        let g = config.slant.min(0.9);
        for l in &mut layers {
            let (hx, hy) = l.shape.half_extent();
            let (gx, gy) = (g * (2.0 * u(&mut sl) - 1.0), g * (2.0 * u(&mut sl) - 1.0));
            let reach = gx.abs() * hx + gy.abs() * hy;
            let room = (l.d - config.min_disp).min(config.max_disp - l.d).max(0.0);
            let k = if reach > room { room / reach } else { 1.0 };
            (l.gx, l.gy) = (gx * k, gy * k);
        }
    }
    // Curvature likewise from its own stream, within what the slant left of the range, and
    // with `|gx| + 2 |kx| hx <= 0.9` so that the layer's view keeps its order.
    if config.curve > 0.0 {
        let mut cu = SplitMix64(seed ^ 0xC0A7_ED5C_E4E5);
        for l in &mut layers {
            let (hx, hy) = l.shape.half_extent();
            let (kx, ky) = (
                config.curve * (2.0 * u(&mut cu) - 1.0),
                config.curve * (2.0 * u(&mut cu) - 1.0),
            );
            let used = l.gx.abs() * hx + l.gy.abs() * hy;
            let room = ((l.d - config.min_disp).min(config.max_disp - l.d) - used).max(0.0);
            let reach = kx.abs() * hx * hx + ky.abs() * hy * hy;
            let mut k = if reach > room { room / reach } else { 1.0 };
            let order = (0.9 - l.gx.abs()).max(0.0) / (2.0 * hx.max(1e-3));
            if kx.abs() * k > order {
                k = order / kx.abs();
            }
            (l.kx, l.ky) = (kx * k, ky * k);
        }
    }
    // Camouflage likewise from its own stream: the background's texture (weak or not), with
    // a noise seed of the layer's own.
    if config.camouflage > 0.0 {
        let mut cm = SplitMix64(seed ^ 0xCA40_F1A6_E000);
        for l in &mut layers {
            if u(&mut cm) < config.camouflage {
                let mut t = bg_tex.clone();
                t.seed = cm.next_u64();
                l.tex = t;
            }
        }
    }
    layers.sort_by(|a, b| a.d.total_cmp(&b.d));
    Scene {
        w,
        h,
        bg_top,
        bg_bottom,
        bg_tex,
        camera: 0.0,
        layers,
    }
}

/// The pair of a scene, and which layer each left pixel shows (`None`: the background).
fn render(scene: &Scene) -> (SyntheticPair, Vec<Option<usize>>) {
    let (w, h, layers, bg_tex) = (scene.w, scene.h, &scene.layers, &scene.bg_tex);
    let (bg_top, bg_bottom, cam) = (scene.bg_top, scene.bg_bottom, scene.camera);
    let bg_disp = |y: f32| bg_top + (bg_bottom - bg_top) * y / (h.max(2) - 1) as f32;
    let mut owner = vec![None; w * h];

    let mut left = vec![0f32; w * h * 3];
    let mut right = vec![0f32; w * h * 3];
    let mut disp = vec![0f32; w * h];
    for y in 0..h {
        let yf = y as f32;
        for x in 0..w {
            let xf = x as f32;
            // Left view: the nearest layer (largest disparity here) containing the pixel.
            // Ties go to the later layer in the sorted order, so that without slants the
            // choice is exactly the former one (the last sorted layer containing the pixel).
            let (d, c) = match nearest(
                layers
                    .iter()
                    .filter(|l| l.shape.contains(xf, yf))
                    .map(|l| (l.disp(xf, yf), l, xf)),
            ) {
                Some((d, l, _)) => {
                    owner[y * w + x] = layers.iter().position(|k| std::ptr::eq(k, l));
                    (d, l.tex.sample(xf, yf))
                }
                None => (bg_disp(yf), bg_tex.sample(xf - cam * bg_disp(yf), yf)),
            };
            disp[y * w + x] = d;
            left[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&c);
            // Right view: the nearest layer whose left position x_l (x_l - d = x) covers
            // this pixel.
            let c = match nearest(layers.iter().filter_map(|l| {
                let xl = l.left_x(xf, yf);
                l.shape.contains(xl, yf).then(|| (l.disp(xl, yf), l, xl))
            })) {
                Some((_, l, xl)) => l.tex.sample(xl, yf),
                None => bg_tex.sample(xf + bg_disp(yf) - cam * bg_disp(yf), yf),
            };
            right[(y * w + x) * 3..(y * w + x) * 3 + 3].copy_from_slice(&c);
        }
    }
    // Quantise to 8 bits like a camera (and like the official preprocessing expects).
    let q = |v: Vec<f32>| v.into_iter().map(|x| (x * 255.0).round() / 255.0).collect();
    let pair = SyntheticPair {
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
    };
    (pair, owner)
}

/// How a generated sequence moves, in px per frame.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct SequenceMotion {
    /// Sideways camera motion: everything moves by `camera * disparity` px per frame (near
    /// surfaces more than far ones, as a camera translating along its baseline sees them).
    pub camera: f32,
    /// How many of the nearest layers also move by themselves (vehicles, people).
    pub movers: usize,
    /// Their own motion, px per frame (horizontal, vertical).
    pub speed: (f32, f32),
}

impl SequenceMotion {
    /// The camera pans (0.03 px per px of disparity per frame) and the two nearest layers
    /// move by (3, 1) px per frame: the "both" sequences of the video measurements.
    pub const PAN_AND_OBJECTS: Self = Self {
        camera: 0.03,
        movers: 2,
        speed: (3.0, 1.0),
    };
}

/// One frame of a generated sequence.
#[derive(Debug, Clone, PartialEq)]
pub struct SyntheticFrame {
    /// The pair and its exact disparity.
    pub pair: SyntheticPair,
    /// Where each left pixel's surface point was in the previous frame's left image,
    /// `(x, y)`, when it was visible there on the same surface; `None` for the first frame,
    /// at disocclusions and where the point came from outside the image.
    pub previous: Vec<Option<(f32, f32)>>,
    /// Whether the pixel shows a layer that moves by itself.
    pub moving: Vec<bool>,
}

/// A sequence of `frames` views of scene `seed`: the layers and the background move as
/// `motion` says (the layers rigidly, with their textures), the disparities stay attached to
/// the surfaces. Frame 0 is [`generate`]'s pair.
pub fn generate_sequence(
    config: &SyntheticConfig,
    seed: u64,
    frames: usize,
    motion: SequenceMotion,
) -> Vec<SyntheticFrame> {
    let first = scene(config, seed);
    let n = first.layers.len();
    let mover = |k: usize| k + motion.movers >= n;
    let shift = |k: usize, t: f32| {
        let l = &first.layers[k];
        let own = if mover(k) { motion.speed } else { (0.0, 0.0) };
        (t * (motion.camera * l.d + own.0), t * own.1)
    };
    let at = |t: usize| {
        let mut s = first.clone();
        s.camera = motion.camera * t as f32;
        for (k, l) in s.layers.iter_mut().enumerate() {
            let (dx, dy) = shift(k, t as f32);
            l.cx += dx;
            l.cy += dy;
            l.shape = l.shape.moved(dx, dy);
            l.tex.shift = (dx, dy);
        }
        s
    };
    let (w, h) = (first.w, first.h);
    let mut out: Vec<SyntheticFrame> = Vec::with_capacity(frames);
    let mut prev_owner: Option<Vec<Option<usize>>> = None;
    for t in 0..frames {
        let s = at(t);
        let (pair, owner) = render(&s);
        let bg_disp =
            |y: usize| s.bg_top + (s.bg_bottom - s.bg_top) * y as f32 / (h.max(2) - 1) as f32;
        let previous = match &prev_owner {
            None => vec![None; w * h],
            Some(po) => (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as f32, (i / w) as f32);
                    let (dx, dy) = match owner[i] {
                        Some(k) => {
                            let (a, b) = (shift(k, t as f32), shift(k, t as f32 - 1.0));
                            (a.0 - b.0, a.1 - b.1)
                        }
                        None => (motion.camera * bg_disp(i / w), 0.0),
                    };
                    let (px, py) = (x - dx, y - dy);
                    let (rx, ry) = (px.round(), py.round());
                    if rx < 0.0 || ry < 0.0 || rx >= w as f32 || ry >= h as f32 {
                        return None;
                    }
                    // The same surface there in the previous frame: not a disocclusion.
                    (po[ry as usize * w + rx as usize] == owner[i]).then_some((px, py))
                })
                .collect(),
        };
        let moving = owner.iter().map(|o| o.is_some_and(mover)).collect();
        out.push(SyntheticFrame {
            pair,
            previous,
            moving,
        });
        prev_owner = Some(owner);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Small scenes of 4 layers at 2-40 px, richly textured, slanted up to 0.2 px/px: the
    /// base of the sequence and rendering tests.
    const SMALL: SyntheticConfig = SyntheticConfig {
        width: 160,
        height: 96,
        min_disp: 2.0,
        max_disp: 40.0,
        layers: 4,
        weak_texture: 0.0,
        slant: 0.2,
        thin: 0.0,
        curve: 0.0,
        texture_contrast: 1.0,
        camouflage: 0.0,
    };

    #[test]
    fn scenes_are_deterministic_varied_and_within_range() {
        let cfg = SyntheticConfig {
            width: 96,
            height: 48,
            min_disp: 2.0,
            max_disp: 30.0,
            layers: 3,
            weak_texture: 0.0,
            slant: 0.0,
            thin: 0.0,
            curve: 0.0,
            texture_contrast: 1.0,
            camouflage: 0.0,
        };
        let a = generate(&cfg, 3);
        assert_eq!(a, generate(&cfg, 3));
        assert_ne!(a.left, generate(&cfg, 4).left);
        assert!(a.disparity.data.iter().all(|&d| (2.0..=30.0).contains(&d)));
        assert!(a.left.data.iter().all(|&v| (0.0..=1.0).contains(&v)));
        // Texture, not flat colour: neighbouring pixels differ somewhere.
        assert!(a.left.data.windows(6).any(|p| (p[0] - p[3]).abs() > 0.02));
    }

    /// `texture_contrast` scales the rich textures' amplitudes and nothing else (the same
    /// geometry); `camouflage` gives layers the background's texture from its own stream
    /// (the same geometry; drawn for no layer, the same scene) so that the expansion crosses
    /// their edges: it reaches more of a richly textured scene.
    #[test]
    fn contrast_and_camouflage_change_the_textures_only() {
        use crate::guidance::expansion::cross_expand;
        use crate::guidance::hints::SparseHints;
        let cfg = SyntheticConfig {
            weak_texture: 0.0,
            slant: 0.2,
            ..SyntheticConfig::VALIDATION
        };
        let (plain, seed) = (scene(&cfg, 90001), 90001);
        let low = scene(
            &SyntheticConfig {
                texture_contrast: 0.5,
                ..cfg
            },
            seed,
        );
        let camo = scene(
            &SyntheticConfig {
                camouflage: 1.0,
                ..cfg
            },
            seed,
        );
        for (a, b) in [(&plain, &low), (&plain, &camo)] {
            assert_eq!(a.layers.len(), b.layers.len());
            for (p, q) in a.layers.iter().zip(&b.layers) {
                assert_eq!((p.d, p.gx, p.gy, p.cx, p.cy), (q.d, q.gx, q.gy, q.cx, q.cy));
            }
        }
        for (p, q) in plain.bg_tex.waves.iter().zip(&low.bg_tex.waves) {
            assert_eq!((p.0, p.1, p.2), (q.0, q.1, q.2));
            assert_eq!(p.3.map(|a| a * 0.5), q.3);
        }
        assert_eq!(plain.bg_tex.noise_amp * 0.5, low.bg_tex.noise_amp);
        for l in &camo.layers {
            assert_eq!(l.tex.base, camo.bg_tex.base);
            assert_eq!(l.tex.waves, camo.bg_tex.waves);
            assert_ne!(l.tex.seed, camo.bg_tex.seed);
        }
        // Camouflage draws from its own stream: drawing it and choosing no layer leaves the
        // scene exactly as without it.
        let drawn = SyntheticConfig {
            camouflage: 1e-9,
            ..cfg
        };
        assert_eq!(generate(&drawn, seed), generate(&cfg, seed));
        // 0.5 % hints on a grid: the first expansion layer reaches more of the camouflaged
        // scene's pixels than of the plain one's.
        let reach = |c: &SyntheticConfig| {
            let pair = generate(c, seed);
            let (w, h) = (pair.left.width, pair.left.height);
            let mut hints = SparseHints::empty(w, h);
            for y in (7..h).step_by(14) {
                for x in (7..w).step_by(14) {
                    hints.data[y * w + x] = 10.0;
                }
            }
            let fields = cross_expand(&pair.left.to_rgb8(), &hints, 15.0, 30).unwrap();
            fields.region_px() as f64 / (w * h) as f64
        };
        let (a, b) = (
            reach(&cfg),
            reach(&SyntheticConfig {
                camouflage: 1.0,
                ..cfg
            }),
        );
        assert!(b > a, "{a} -> {b}");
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
            slant: 0.0,
            thin: 0.0,
            curve: 0.0,
            texture_contrast: 1.0,
            camouflage: 0.0,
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

    /// Sequences: frame 0 is the scene `generate` gives; each later frame shows the same
    /// surfaces moved as the motion says, with the disparity attached to them, and
    /// `previous` says where each point was (its colour there is its colour now).
    #[test]
    fn sequences_move_surfaces_and_say_where_each_point_was() {
        let cfg = SMALL;
        for (camera, movers) in [(0.05, 0), (0.0, 2), (0.05, 1)] {
            let motion = SequenceMotion {
                camera,
                movers,
                speed: (2.0, 1.0),
            };
            let seq = generate_sequence(&cfg, 7, 3, motion);
            assert_eq!(seq.len(), 3);
            assert_eq!(seq[0].pair, generate(&cfg, 7));
            assert!(seq[0].previous.iter().all(Option::is_none));
            assert_ne!(
                seq[1].pair.left, seq[0].pair.left,
                "{motion:?}: nothing moved"
            );
            assert_eq!(seq[1].moving.iter().any(|&m| m), movers > 0, "{motion:?}");
            for t in 1..3 {
                let (now, before) = (&seq[t].pair, &seq[t - 1].pair);
                let (mut colour, mut disp, mut n) = (0.0f64, 0.0f64, 0usize);
                for (i, p) in seq[t].previous.iter().enumerate() {
                    let Some((px, py)) = *p else { continue };
                    if px > 158.0 || py > 94.0 {
                        continue;
                    }
                    // Bilinear in the previous frame (the shifts are sub-pixel).
                    let (x0, y0) = (px.floor() as usize, py.floor() as usize);
                    let (fx, fy) = (px - x0 as f32, py - y0 as f32);
                    let at = |c: usize| {
                        let q = |x: usize, y: usize| before.left.data[(y * 160 + x) * 3 + c];
                        (q(x0, y0) * (1.0 - fx) + q(x0 + 1, y0) * fx) * (1.0 - fy)
                            + (q(x0, y0 + 1) * (1.0 - fx) + q(x0 + 1, y0 + 1) * fx) * fy
                    };
                    for c in 0..3 {
                        colour += (now.left.data[i * 3 + c] - at(c)).abs() as f64;
                    }
                    let j = py.round() as usize * 160 + px.round() as usize;
                    disp += (now.disparity.data[i] - before.disparity.data[j]).abs() as f64;
                    n += 1;
                }
                assert!(
                    n > 160 * 96 * 8 / 10,
                    "{motion:?} frame {t}: {n} points tracked"
                );
                // Sub-pixel shifts rounded to the pixel: a small colour change, the same
                // disparity up to the slant over half a pixel.
                let (colour, disp) = (colour / (3 * n) as f64, disp / n as f64);
                assert!(
                    colour < 0.03 && disp < 0.12,
                    "{motion:?} frame {t}: colour {colour}, disparity {disp}"
                );
            }
        }
    }

    /// The mean colour difference between the left image and the right one warped back by
    /// the ground truth plus `offset` px (pixels that land outside the right image left out).
    fn warp_error(p: &SyntheticPair, offset: f32) -> f64 {
        let (w, h) = (p.left.width, p.left.height);
        let (mut sum, mut n) = (0.0f64, 0usize);
        for y in 0..h {
            for x in 0..w {
                let d = p.disparity.data[y * w + x] + offset;
                let xr = x as f32 - d;
                if xr < 0.0 || xr >= (w - 1) as f32 {
                    continue;
                }
                let (i, f) = (xr.floor() as usize, xr - xr.floor());
                for c in 0..3 {
                    let r = p.right.data[(y * w + i) * 3 + c] * (1.0 - f)
                        + p.right.data[(y * w + i + 1) * 3 + c] * f;
                    sum += (r - p.left.data[(y * w + x) * 3 + c]).abs() as f64;
                }
                n += 3;
            }
        }
        sum / n as f64
    }

    /// Thin structures: with `thin = 1` every layer is a bar or a wheel, so the scene has
    /// many foreground runs a few px wide along the rows (blocks and discs have almost none),
    /// and the right view is still the left one seen through the truth.
    #[test]
    fn thin_structures_are_thin_and_rendered_consistently() {
        let cfg = SyntheticConfig {
            width: 192,
            height: 128,
            min_disp: 2.0,
            max_disp: 40.0,
            layers: 6,
            weak_texture: 0.0,
            slant: 0.2,
            thin: 0.0,
            curve: 0.0,
            texture_contrast: 1.0,
            camouflage: 0.0,
        };
        let thin_cfg = SyntheticConfig { thin: 1.0, ..cfg };
        // Runs of pixels along a row whose disparity stands at least 2 px above both ends'
        // neighbours, at most `max` px long: foreground slivers.
        let slivers = |p: &SyntheticPair, max: usize| {
            let (w, d) = (p.disparity.width, &p.disparity.data);
            let mut n = 0;
            for row in d.chunks(w) {
                let mut x = 1;
                while x + 1 < w {
                    if row[x] > row[x - 1] + 2.0 {
                        let start = x;
                        while x + 1 < w && (row[x + 1] - row[x]).abs() < 1.0 {
                            x += 1;
                        }
                        let len = x + 1 - start;
                        if x + 1 < w && row[x + 1] + 2.0 < row[x] && len <= max {
                            n += len;
                        }
                    }
                    x += 1;
                }
            }
            n
        };
        let (mut thin_px, mut block_px) = (0, 0);
        for seed in 0..4 {
            let (a, b) = (generate(&cfg, seed), generate(&thin_cfg, seed));
            assert_eq!(
                b,
                generate(&thin_cfg, seed),
                "scene {seed}: not deterministic"
            );
            assert_ne!(
                a.disparity, b.disparity,
                "scene {seed}: thin changed nothing"
            );
            assert!(b.disparity.data.iter().all(|&d| (2.0..=40.0).contains(&d)));
            thin_px += slivers(&b, 8);
            block_px += slivers(&a, 8);
            let (right, wrong) = (warp_error(&b, 0.0), warp_error(&b, 2.0));
            assert!(
                right < 0.6 * wrong,
                "scene {seed}: warp error {right} at the truth, {wrong} 2 px off"
            );
        }
        assert!(
            thin_px > 500 && thin_px > 10 * block_px.max(1),
            "sliver pixels: {thin_px} with thin structures, {block_px} without"
        );
    }

    /// Scenes 0..4 of `cfg` against those of `simpler` (the same without the feature under
    /// test): each is deterministic, in range (2-40 px) and differs from the simpler one, and
    /// the right view is the left one seen through the ground truth (warping it back leaves
    /// no more than 1.25x what it leaves in the simpler scene, less than 0.6x what 2 px off
    /// leaves). Returns the sum over the scenes of `count` on the disparity.
    fn rendered_through_the_truth(
        cfg: SyntheticConfig,
        simpler: SyntheticConfig,
        count: impl Fn(&[f32]) -> usize,
    ) -> usize {
        let mut n = 0;
        for seed in 0..4 {
            let p = generate(&cfg, seed);
            assert_eq!(p, generate(&cfg, seed));
            assert!(p.disparity.data.iter().all(|&d| (2.0..=40.0).contains(&d)));
            n += count(&p.disparity.data);
            let plain = generate(&simpler, seed);
            assert_ne!(plain.disparity, p.disparity);
            let (right, wrong) = (warp_error(&p, 0.0), warp_error(&p, 2.0));
            let plain_right = warp_error(&plain, 0.0);
            assert!(
                right < 0.6 * wrong && right < 1.25 * plain_right,
                "scene {seed}: warp error {right} at the ground truth, {wrong} 2 px off, \
                 {plain_right} without"
            );
        }
        n
    }

    /// Slanted layers: the disparity changes across a layer (horizontal neighbours that
    /// differ by a non-zero amount below the gradient bound; fronto-parallel layers and the
    /// row-slanted background have none along x), and the scenes render through the truth
    /// like the fronto-parallel ones (measured warp errors: 0.042 vs 0.041, 0.023 vs 0.026;
    /// 2 px off 0.099, 0.044).
    #[test]
    fn slanted_layers_are_rendered_consistently() {
        let cfg = SyntheticConfig {
            slant: 0.3,
            ..SMALL
        };
        let slanted = rendered_through_the_truth(cfg, SyntheticConfig { slant: 0.0, ..cfg }, |d| {
            d.windows(2)
                .filter(|d| {
                    let g = (d[1] - d[0]).abs();
                    g > 1e-3 && g <= 0.3 + 1e-4
                })
                .count()
        });
        assert!(slanted > 1000, "{slanted} slanted pixels");
    }

    /// Curved layers: the disparity bends across a layer (three neighbours on one surface,
    /// steps below 1 px, whose steps differ: a plane has none), and the scenes render through
    /// the truth like the planar ones of the same seeds.
    #[test]
    fn curved_layers_are_rendered_consistently() {
        let cfg = SyntheticConfig {
            curve: 0.01,
            ..SMALL
        };
        let bent = rendered_through_the_truth(cfg, SyntheticConfig { curve: 0.0, ..cfg }, |d| {
            d.windows(3)
                .filter(|d| {
                    let (a, b) = (d[1] - d[0], d[2] - d[1]);
                    a.abs() < 1.0 && b.abs() < 1.0 && (b - a).abs() > 1e-3
                })
                .count()
        });
        assert!(bent > 1000, "{bent} bent pixels");
    }
}
