//! Grid search of the guidance settings beyond the paper (the hint prior before the
//! soft-argmin and the hint-consistency check) on generated scenes only: the data policy
//! keeps every real scene out of tuning.
//!
//! For each scene, hint set and consistency setting the network runs once (with and without
//! f^s in the volume, the guided checkpoint's trained parameters); the final cost is kept and
//! the regression is repeated with every prior setting through the same code as inference
//! (`hint_prior`), so the grid costs little more than the forwards. Hint sets: clean 5 %
//! uniform; noisy (N(0, 0.5 px) and 5 % uniform outliers); LiDAR-like (32 beams, 5 %,
//! parallax outliers at depth edges, N(0, 0.3 px)). Paste and unguided are scored on the same
//! hints; every score is split into the expanded region (tau 15, L 30) and the rest.
//!
//!     cargo run --release --example tune_prior -- [SCENES] [--stage 1] [--json]
//!     cargo run --release --example tune_prior -- [SCENES] --recommended | --weights W.safetensors
//!     cargo run --release --example tune_prior -- [SCENES] --sparse [--slant G] [--json]
//!
//! `--sparse`: the recommended model's guidance at every density of issue 13's sweep (0.5 to
//! 5 %, clean and with heavy noise) and on the noisy and LiDAR-like sets, with each
//! consistency fit (`median`, `plane`) and without the check; also how many correct hints
//! (within 1 px of the truth) each fit drops and how many outliers (3 px off or more) it
//! keeps. `--slant G`: foreground layers slanted up to G px per px (`SyntheticConfig::slant`).

use guided_stereo::burn::prelude::*;
use guided_stereo::data::synthetic::{generate, SyntheticConfig};
use guided_stereo::eval::paste;
use guided_stereo::guidance::consistency::ConsistencyFit;
use guided_stereo::guidance::patterns::{valid_range, HintNoise, HintPattern};
use guided_stereo::guidance::{
    cross_expand, hint_prior, quarter_fields, CheckedGuidance, GuidanceConfig, GuidanceMode,
    HintPrior, SparseHints,
};
use guided_stereo::inference::{crop_prediction, image_tensor};
use guided_stereo::net::regression::regress_fused;
use guided_stereo::{evaluate, Disparity, PsmNetConfig, StereoModel, WeightsSource};

type Cost = (Vec<f32>, [usize; 5]);

/// The sparse heavy-noise sets of `--recommended` / `--weights`: 1 % and 0.5 % hints with
/// N(0, 1 px) noise and 10 % outliers (where a consistency check has few neighbours).
fn sparse_noisy_sets(gt: &Disparity, seed: u64) -> guided_stereo::Result<[SparseHints; 2]> {
    let noise = HintNoise {
        sigma: 1.0,
        outliers: 0.1,
    };
    Ok([0.01, 0.005]
        .map(|p| {
            SparseHints::sample_from_gt(gt, p, seed)
                .and_then(|h| noise.apply(&h, valid_range(gt), 192, seed))
        })
        .into_iter()
        .collect::<guided_stereo::Result<Vec<_>>>()?
        .try_into()
        .expect("two sets"))
}

/// The three hint sets of a scene: clean 5 %, noisy, LiDAR-like.
fn hint_sets(gt: &Disparity, seed: u64) -> guided_stereo::Result<[SparseHints; 3]> {
    let clean = SparseHints::sample_from_gt(gt, 0.05, seed)?;
    let noisy = HintNoise {
        sigma: 0.5,
        outliers: 0.05,
    }
    .apply(&clean, valid_range(gt), 192, seed)?;
    let lidar = HintNoise {
        sigma: 0.3,
        outliers: 0.0,
    }
    .apply(
        &HintPattern::Lidar { beams: 32 }.sample(gt, 0.05, seed)?,
        valid_range(gt),
        192,
        seed,
    )?;
    Ok([clean, noisy, lidar])
}

/// The validation scenes: seeds 90000.. (far from every training seed).
const SCENES: SyntheticConfig = SyntheticConfig::VALIDATION;

/// Unguided, paste and the model's own default guidance on each hint set (mean EPE).
/// `reject_radius` (`--reject-radius R`): a fixed radius to compare with the default
/// (adaptive) one.
fn score_recorded(
    model: &StereoModel,
    scenes: u64,
    reject_radius: Option<usize>,
    json: bool,
) -> guided_stereo::Result<()> {
    let mut cfg = model.default_guidance(GuidanceConfig::new());
    if reject_radius.is_some() {
        cfg.reject_radius = reject_radius;
    }
    let guidance = model.guidance(cfg)?;
    let cfg = &guidance.config;
    let mut sums = [[0f64; 3]; 5];
    for s in 0..scenes {
        let seed = 90_000 + s;
        let pair = generate(&SCENES, seed);
        let gt = &pair.disparity;
        let unguided = model.predict(&pair.left, &pair.right)?;
        let sets: Vec<SparseHints> = hint_sets(gt, seed)?
            .into_iter()
            .chain(sparse_noisy_sets(gt, seed)?)
            .collect();
        for (k, hints) in sets.iter().enumerate() {
            let fields = cross_expand(&pair.left.to_rgb8(), hints, cfg.tau as f32, cfg.length)?;
            let guided = model.predict_guided(&pair.left, &pair.right, hints, &guidance)?;
            sums[k][0] += evaluate(&unguided, gt, None)?.epe;
            sums[k][1] += evaluate(&paste(&unguided, &fields)?, gt, None)?.epe;
            sums[k][2] += evaluate(&guided, gt, None)?.epe;
        }
        eprintln!("scene {seed} done");
    }
    let n = scenes as f64;
    let rows: Vec<_> = [
        "clean",
        "noisy",
        "lidar",
        "1% heavy noise",
        "0.5% heavy noise",
    ]
    .iter()
    .zip(sums)
    .map(|(set, v)| {
        serde_json::json!({"hints": set, "unguided": v[0] / n, "paste": v[1] / n,
                "guided": v[2] / n})
    })
    .collect();
    if json {
        println!(
            "{}",
            serde_json::json!({"scenes": scenes, "guidance": cfg, "rows": rows})
        );
    } else {
        for r in &rows {
            println!("{r}");
        }
    }
    Ok(())
}

/// `--sparse` (module doc): one forward per scene, the regression repeated per hint set and
/// consistency setting (the recommended guidance has no volume modulation).
fn score_sparse(
    model: &StereoModel,
    scenes: u64,
    slant: f32,
    fixed_width: Option<f64>,
    json: bool,
) -> guided_stereo::Result<()> {
    let device = Device::flex();
    let base = model.default_guidance(GuidanceConfig::new());
    assert!(
        !base.mode.expands() && base.mode != GuidanceMode::Gsm,
        "--sparse expects guidance without volume modulation"
    );
    let gen = SyntheticConfig { slant, ..SCENES };
    let heavy = HintNoise {
        sigma: 1.0,
        outliers: 0.1,
    };
    let fits: [(&str, Option<f64>, ConsistencyFit); 3] = [
        ("no check", Some(0.0), ConsistencyFit::Plane),
        ("median", None, ConsistencyFit::Median),
        ("plane", None, ConsistencyFit::Plane),
    ];
    // Per set: [unguided, paste, guided per fit] EPE sums, and per fit (correct dropped,
    // correct total, outliers kept, outliers total).
    let mut names: Vec<String> = Vec::new();
    let mut epe: Vec<[f64; 5]> = Vec::new();
    let mut counts: Vec<[[usize; 4]; 3]> = Vec::new();
    let mut noise: Vec<f64> = Vec::new();
    for s in 0..scenes {
        let seed = 90_000 + s;
        let pair = generate(&gen, seed);
        let gt = &pair.disparity;
        let mut sets: Vec<(String, SparseHints)> = Vec::new();
        for p in [0.005, 0.01, 0.02, 0.05] {
            let clean = SparseHints::sample_from_gt(gt, p, seed)?;
            let noisy = heavy.apply(&clean, valid_range(gt), 192, seed)?;
            sets.push((format!("clean {}%", p * 100.0), clean));
            sets.push((format!("heavy noise {}%", p * 100.0), noisy));
        }
        let [_, noisy, lidar] = hint_sets(gt, seed)?;
        sets.push(("noisy 5%".into(), noisy));
        sets.push(("lidar 5%".into(), lidar));
        let pad = model.check_pair(&pair.left, &pair.right)?;
        let (h, w) = (pair.left.height + pad.top, pair.left.width + pad.right);
        let l = image_tensor(&pair.left, pad, &device);
        let r = image_tensor(&pair.right, pad, &device);
        let (fl, fr) = model.net.features(l, r);
        let c = model
            .net
            .aggregate(model.net.cost_volume(fl, fr), false)
            .pop()
            .expect("one head");
        let dims = c.dims();
        let cost = c.into_data().try_to_vec::<f32>().expect("f32 cost");
        let predict = |prior: Option<&HintPrior>| -> guided_stereo::Result<Disparity> {
            let out = regress_fused(&cost, dims, [192, h, w], true, prior);
            let t = Tensor::<3>::from_data(TensorData::new(out, [1, h, w]), &device);
            crop_prediction(t, pad, pair.left.height, pair.left.width)
        };
        let unguided = predict(None)?;
        for (k, (name, hints)) in sets.iter().enumerate() {
            if s == 0 {
                names.push(name.clone());
                epe.push([0.0; 5]);
                counts.push([[0; 4]; 3]);
                noise.push(0.0);
            }
            let fields = cross_expand(&pair.left.to_rgb8(), hints, base.tau as f32, base.length)?;
            epe[k][0] += evaluate(&unguided, gt, None)?.epe;
            epe[k][1] += evaluate(&paste(&unguided, &fields)?, gt, None)?.epe;
            for (f, &(_, reject, fit)) in fits.iter().enumerate() {
                let mut cfg = base
                    .clone()
                    .with_reject(reject.or(base.reject))
                    .with_reject_fit(Some(fit));
                // `--fixed-width W`: the prior width W, not widened by the noise estimate.
                if let Some(w) = fixed_width {
                    cfg = cfg.with_prior_width(Some(w)).with_prior_noise(Some(0.0));
                }
                let checked = CheckedGuidance::check(&pair.left, hints, &cfg, 192)?;
                let kept = checked.hints.as_ref();
                if fit == ConsistencyFit::Plane && reject.is_none() {
                    noise[k] += checked.report().noise_px.unwrap_or(0.0);
                }
                for (i, &d) in hints.data.iter().enumerate() {
                    if d <= 0.0 {
                        continue;
                    }
                    let err = (d - gt.data[i]).abs();
                    let dropped = kept.data[i] <= 0.0;
                    let c = &mut counts[k][f];
                    if err < 1.0 {
                        c[0] += dropped as usize;
                        c[1] += 1;
                    } else if err >= 3.0 {
                        c[2] += !dropped as usize;
                        c[3] += 1;
                    }
                }
                let prior = checked.inputs(&pair.left, pad)?.prior;
                epe[k][2 + f] += evaluate(&predict(prior.as_ref())?, gt, None)?.epe;
            }
        }
        eprintln!("scene {seed} done");
    }
    let n = scenes as f64;
    let rows: Vec<_> = names
        .iter()
        .zip(&epe)
        .zip(&counts)
        .zip(&noise)
        .map(|(((name, e), c), noise)| {
            let per_fit: Vec<_> = fits
                .iter()
                .enumerate()
                .map(|(f, (fit, _, _))| {
                    serde_json::json!({"fit": fit, "epe": e[2 + f] / n,
                        "correct_dropped": c[f][0], "correct": c[f][1],
                        "outliers_kept": c[f][2], "outliers": c[f][3]})
                })
                .collect();
            serde_json::json!({"hints": name, "unguided": e[0] / n, "paste": e[1] / n,
                "guided": per_fit, "noise_estimate": noise / n})
        })
        .collect();
    if json {
        println!(
            "{}",
            serde_json::json!({"scenes": scenes, "slant": slant, "guidance": base, "rows": rows})
        );
    } else {
        println!("scenes {scenes}, slant {slant}: EPE unguided / paste / guided (no check, median, plane); correct dropped, outliers kept");
        for r in &rows {
            let g = r["guided"].as_array().expect("fits");
            let f = |i: usize, k: &str| g[i][k].as_f64().unwrap_or(0.0);
            println!(
                "{:>18}: {:.3} / {:.3} / {:.3} {:.3} {:.3}; median {}/{} {}/{}, plane {}/{} {}/{}; noise {:.2}",
                r["hints"].as_str().unwrap_or(""),
                r["unguided"].as_f64().unwrap_or(0.0),
                r["paste"].as_f64().unwrap_or(0.0),
                f(0, "epe"),
                f(1, "epe"),
                f(2, "epe"),
                g[1]["correct_dropped"], g[1]["correct"], g[1]["outliers_kept"], g[1]["outliers"],
                g[2]["correct_dropped"], g[2]["correct"], g[2]["outliers_kept"], g[2]["outliers"],
                r["noise_estimate"].as_f64().unwrap_or(0.0),
            );
        }
    }
    Ok(())
}

/// The flags that take a value (SCENES is never one of their values).
const VALUE_FLAGS: [&str; 5] = [
    "--weights",
    "--slant",
    "--fixed-width",
    "--reject-radius",
    "--stage",
];

/// The value after `flag` on the command line, if it is given.
fn flag_value<'a>(args: &'a [String], flag: &str) -> Option<&'a str> {
    debug_assert!(VALUE_FLAGS.contains(&flag));
    args.windows(2)
        .find(|w| w[0] == flag)
        .map(|w| w[1].as_str())
}

fn main() -> guided_stereo::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    // SCENES: the first argument that is neither a flag nor a flag's value.
    let scenes: u64 = args
        .iter()
        .enumerate()
        .find(|&(i, a)| {
            !a.starts_with("--") && (i == 0 || !VALUE_FLAGS.contains(&args[i - 1].as_str()))
        })
        .map(|(_, a)| a.parse().expect("SCENES is a number"))
        .unwrap_or(4);
    let json = args.iter().any(|a| a == "--json");
    let device = Device::flex();
    // `--weights FILE`: score another checkpoint (e.g. a fine-tuning run's export) with its
    // recorded guidance only (`--recommended` does the same for the bundled guided model).
    let weights = flag_value(&args, "--weights").map(std::path::PathBuf::from);
    let sparse = args.iter().any(|a| a == "--sparse");
    let only_recorded = weights.is_some() || sparse || args.iter().any(|a| a == "--recommended");
    let model = match &weights {
        Some(p) => StereoModel::load(&PsmNetConfig::new(), WeightsSource::File(p), &device)?,
        None if only_recorded => {
            StereoModel::load(&PsmNetConfig::new(), WeightsSource::Guided, &device)?
        }
        None => StereoModel::load(&PsmNetConfig::new(), WeightsSource::GuidedFs, &device)?,
    };
    if sparse {
        let slant =
            flag_value(&args, "--slant").map_or(0.0, |v| v.parse().expect("a slant in px per px"));
        let fixed_width: Option<f64> =
            flag_value(&args, "--fixed-width").map(|v| v.parse().expect("a width in px"));
        return score_sparse(&model, scenes, slant, fixed_width, json);
    }
    if only_recorded {
        let reject_radius =
            flag_value(&args, "--reject-radius").map(|v| v.parse().expect("a radius in px"));
        return score_recorded(&model, scenes, reject_radius, json);
    }
    let guidance = model.guidance(GuidanceConfig::new().with_mode(GuidanceMode::Fs))?;
    let (fs, layer) = (&guidance.config, &guidance.layer);
    let gen = SCENES;
    // The grid, from the command line (`--stage 1`: log-odds x temperature x wide-layer
    // log-odds; default, stage 2: around stage 1's best, the wide layer's reach and the
    // consistency threshold): (log-odds, temperature, wide log-odds, wide tau, wide L).
    // Width 0.5 px and v 30 px throughout (a first grid showed v from 10 to 30 px changing
    // nothing and widths above 0.5 px losing).
    let stage1 = flag_value(&args, "--stage") == Some("1");
    let grid: Vec<(f64, f64, f64, f64, usize)> = if stage1 {
        [20.0, 40.0, 80.0]
            .iter()
            .flat_map(|&l| [1.0, 3.0, 10.0].map(move |t| (l, t)))
            .flat_map(|(l, t)| [0.0, 5.0, 15.0].map(move |wl| (l, t, wl, 40.0, 60)))
            .collect()
    } else {
        [3.0, 5.0]
            .iter()
            .flat_map(|&t| {
                [
                    (15.0, 40.0, 60),
                    (30.0, 40.0, 60),
                    (15.0, 80.0, 60),
                    (15.0, 40.0, 120),
                    (30.0, 80.0, 120),
                ]
                .map(move |(wl, wt, wlen)| (40.0, t, wl, wt, wlen))
            })
            .collect()
    };
    let rejects: &[f64] = if stage1 {
        &[0.0, 3.0]
    } else {
        &[2.0, 3.0, 5.0]
    };
    let sets = ["clean", "noisy", "lidar"];
    let mut rows: Vec<serde_json::Value> = Vec::new();
    let mut acc = std::collections::BTreeMap::<String, [f64; 3]>::new();
    let mut add = |key: String, v: [f64; 3]| {
        let e = acc.entry(key).or_insert([0.0; 3]);
        for i in 0..3 {
            e[i] += v[i];
        }
    };
    for s in 0..scenes {
        let seed = 90_000 + s;
        let pair = generate(&gen, seed);
        let gt = &pair.disparity;
        let [clean, noisy, lidar] = hint_sets(gt, seed)?;
        let pad = model.check_pair(&pair.left, &pair.right)?;
        let (h, w) = (pair.left.height + pad.top, pair.left.width + pad.right);
        let cost = |hints: Option<&SparseHints>| -> guided_stereo::Result<Cost> {
            let l = image_tensor(&pair.left, pad, &device);
            let r = image_tensor(&pair.right, pad, &device);
            let (fl, fr) = model.net.features(l, r);
            let mut v = model.net.cost_volume(fl, fr);
            if let Some(hints) = hints {
                let q = quarter_fields(&pair.left, hints, fs, pad)?;
                v = layer
                    .volume_hook(&[q], model.net.full_band(), &device)
                    .apply(v);
            }
            let c = model.net.aggregate(v, false).pop().expect("one head");
            let dims = c.dims();
            Ok((c.into_data().try_to_vec::<f32>().expect("f32 cost"), dims))
        };
        let predict = |c: &Cost, prior: Option<&HintPrior>| -> guided_stereo::Result<Disparity> {
            let out = regress_fused(&c.0, c.1, [192, h, w], true, prior);
            let t = Tensor::<3>::from_data(TensorData::new(out, [1, h, w]), &device);
            crop_prediction(t, pad, pair.left.height, pair.left.width)
        };
        let plain = cost(None)?;
        let unguided = predict(&plain, None)?;
        for (set, hints) in sets.iter().zip([&clean, &noisy, &lidar]) {
            // The region split of the raw hints' expansion (what paste uses).
            let fields = cross_expand(&pair.left.to_rgb8(), hints, fs.tau as f32, fs.length)?;
            let region: Vec<bool> = (0..fields.disp.len())
                .map(|i| fields.in_region(i))
                .collect();
            let outside: Vec<bool> = region.iter().map(|r| !r).collect();
            let split = |d: &Disparity| -> guided_stereo::Result<[f64; 3]> {
                Ok([
                    evaluate(d, gt, None)?.epe,
                    evaluate(d, gt, Some(&region)).map_or(0.0, |m| m.epe),
                    evaluate(d, gt, Some(&outside)).map_or(0.0, |m| m.epe),
                ])
            };
            add(format!("{set}|paste"), split(&paste(&unguided, &fields)?)?);
            add(format!("{set}|unguided"), split(&unguided)?);
            for &reject in rejects {
                let cfg = fs.clone().with_reject(Some(reject));
                // The grid sets the width itself: the noise estimate is left out. The check
                // runs once per threshold; the prior grid below shares its kept hints (each
                // prior by `hint_prior`, the pipeline's prior step alone).
                let kept = CheckedGuidance::check(&pair.left, hints, &cfg, 192)?.hints;
                let guided = cost(Some(&kept))?;
                add(
                    format!("{set}|fs|reject {reject}"),
                    split(&predict(&guided, None)?)?,
                );
                for (vol, c) in [("none", &plain), ("fs", &guided)] {
                    for &(logit, temp, wide, wide_tau, wide_len) in &grid {
                        let cfg = cfg
                            .clone()
                            .with_prior_logit(Some(logit))
                            .with_prior_temp(Some(temp))
                            .with_prior_width(Some(0.5))
                            .with_prior_wide_logit(Some(wide))
                            .with_prior_wide_tau(Some(wide_tau))
                            .with_prior_wide_length(Some(wide_len));
                        let prior = hint_prior(&pair.left, &kept, &cfg, pad)?;
                        let key = format!(
                            "{set}|{vol}+prior|reject {reject}|logit {logit}|T {temp}|wide {wide} tau {wide_tau} L {wide_len}"
                        );
                        add(key, split(&predict(c, prior.as_ref())?)?);
                    }
                }
            }
        }
        eprintln!("scene {seed} done");
    }
    let n = scenes as f64;
    for (k, v) in &acc {
        rows.push(
            serde_json::json!({"key": k, "epe": v[0] / n, "region": v[1] / n,
            "outside": v[2] / n}),
        );
    }
    if json {
        println!("{}", serde_json::json!({"scenes": scenes, "rows": rows}));
    } else {
        for r in &rows {
            println!(
                "{}: {:.3} (region {:.3}, outside {:.3})",
                r["key"].as_str().unwrap_or(""),
                r["epe"].as_f64().unwrap_or(0.0),
                r["region"].as_f64().unwrap_or(0.0),
                r["outside"].as_f64().unwrap_or(0.0)
            );
        }
    }
    Ok(())
}
