//! Writes generated validation scenes to disk for the benchmark scripts: `DIR/s<i>/left.png`,
//! `right.png` and `gt.pfm` (exact disparity) for seeds 90000.. (`tune_prior`'s validation
//! seeds, far from every training seed: [`SyntheticConfig::VALIDATION`]), slants up to
//! `SLANT` px per px, a share `THIN` of the layers thin bars and wheels
//! (`SyntheticConfig::thin`), a share `WEAK` of the surfaces weakly textured
//! (`SyntheticConfig::weak_texture`), curvatures up to `CURVE` px per px²
//! (`SyntheticConfig::curve`), `LAYERS` foreground layers, rich textures at `CONTRAST`
//! (`SyntheticConfig::texture_contrast`), a share `CAMOUFLAGE` of the layers in the
//! background's texture (`SyntheticConfig::camouflage`).
//!
//!     cargo run --release --example write_scenes -- DIR [COUNT] [SLANT] [THIN] [WEAK] [CURVE] [LAYERS] [CONTRAST] [CAMOUFLAGE]
//!
//! Defaults: 8 scenes, slant 0.2, no thin structures, half the surfaces weakly textured, flat,
//! 8 layers, contrast 1, no camouflage
//! (`benches/generated_scenes.py` runs it so; `--thin 0.4` there for scenes like
//! `configs/guided_prior_thin.toml`'s, `--weak 0` for richly textured ones).

use std::path::PathBuf;

use guided_stereo::data::synthetic::{generate, SyntheticConfig};
use guided_stereo::{Error, Result};

/// Argument `i`, or `default` where it is not given; one that does not parse is the usage.
fn arg<T: std::str::FromStr>(
    args: &[String],
    i: usize,
    default: T,
    usage: impl Fn() -> Error,
) -> Result<T> {
    args.get(i)
        .map_or(Ok(default), |s| s.parse().map_err(|_| usage()))
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = || {
        Error::invalid(
            "arguments",
            "usage: write_scenes DIR [COUNT] [SLANT] [THIN] [WEAK] [CURVE] [LAYERS] [CONTRAST] \
             [CAMOUFLAGE]",
        )
    };
    let dir = PathBuf::from(args.first().ok_or_else(usage)?);
    let v = SyntheticConfig::VALIDATION;
    let count: u64 = arg(&args, 1, 8, usage)?;
    let slant: f32 = arg(&args, 2, 0.2, usage)?;
    let thin: f32 = arg(&args, 3, 0.0, usage)?;
    let weak_texture: f32 = arg(&args, 4, v.weak_texture, usage)?;
    let curve: f32 = arg(&args, 5, 0.0, usage)?;
    let layers: usize = arg(&args, 6, v.layers, usage)?;
    let texture_contrast: f32 = arg(&args, 7, 1.0, usage)?;
    let camouflage: f32 = arg(&args, 8, 0.0, usage)?;
    let config = SyntheticConfig {
        layers,
        texture_contrast,
        camouflage,
        slant,
        thin,
        weak_texture,
        curve,
        ..SyntheticConfig::VALIDATION
    };
    for i in 0..count {
        let pair = generate(&config, 90000 + i);
        let d = dir.join(format!("s{i}"));
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
        pair.left.write_png(&d.join("left.png"))?;
        pair.right.write_png(&d.join("right.png"))?;
        pair.disparity.write_pfm(&d.join("gt.pfm"))?;
    }
    println!("{count} scenes in {}", dir.display());
    Ok(())
}
