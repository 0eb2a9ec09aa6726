//! Guidance against the official-code fixtures (`guidance.safetensors`): expansion fields,
//! 1/4 fields, and the guided Motorcycle disparities for `fs` and `gsm`; the weight volume of
//! every mode against the formulas computed independently (`guidance_weights.json`).

use guided_stereo::burn::prelude::*;
use guided_stereo::guidance::{
    cross_expand, hint_only, Downsample, GuidanceConfig, GuidanceMode, QuarterFields, SparseHints,
};
use guided_stereo::{evaluate, read_pair, Disparity, DisparityBand, StereoModel};

use crate::common::{data, diff, fixture, read_tensor};

fn motorcycle() -> (
    guided_stereo::RgbImage,
    guided_stereo::RgbImage,
    SparseHints,
) {
    let (l, r) = read_pair(&data("motorcycle/left.png"), &data("motorcycle/right.png")).unwrap();
    let hints = SparseHints::read(&fixture("hints_p05.png"), 192).unwrap();
    (l, r, hints)
}

#[test]
fn expansion_and_quarter_fields_equal_the_fixture_exactly() {
    let (l, _, hints) = motorcycle();
    assert_eq!(hints.count(), 17164);
    let fields = cross_expand(&l.to_rgb8(), &hints, 15.0, 30).unwrap();
    let (_, disp) = read_tensor("guidance.safetensors", "expanded_disp");
    let (_, dist2) = read_tensor("guidance.safetensors", "expanded_dist2");
    let mut mismatches = 0;
    for i in 0..disp.len() {
        let ours_dist2 = if fields.in_region(i) {
            fields.dist2[i] as f32
        } else {
            65535.0
        };
        if fields.disp[i] != disp[i] || ours_dist2 != dist2[i] {
            mismatches += 1;
        }
    }
    assert_eq!(
        mismatches, 0,
        "expanded fields differ at {mismatches} pixels"
    );
    assert_eq!(fields.region_px(), 291345);

    let q = fields.pad(12, 11).downsample(Downsample::Closest).unwrap();
    assert_eq!((q.width, q.height), (188, 128));
    let (_, qd) = read_tensor("guidance.safetensors", "q_closest_disp");
    let (_, qdist) = read_tensor("guidance.safetensors", "q_closest_dist");
    let (_, qr) = read_tensor("guidance.safetensors", "q_closest_region");
    for i in 0..qd.len() {
        assert_eq!(q.region[i], qr[i] == 1.0, "closest region at cell {i}");
        assert_eq!(q.disp[i], qd[i], "closest disp at cell {i}");
        let expect = if q.region[i] { qdist[i] } else { 0.0 };
        assert_eq!(q.dist[i], expect, "closest dist at cell {i}");
    }

    let qn = hint_only(&hints)
        .pad(12, 11)
        .downsample(Downsample::Nearest)
        .unwrap();
    let (_, nd) = read_tensor("guidance.safetensors", "q_nearest_hint_disp");
    let (_, nr) = read_tensor("guidance.safetensors", "q_nearest_hint_region");
    for i in 0..nd.len() {
        assert_eq!(qn.region[i], nr[i] == 1.0, "nearest region at cell {i}");
        assert_eq!(qn.disp[i], nd[i], "nearest disp at cell {i}");
    }
}

/// Guided Motorcycle disparities of the official code (post hoc on the KITTI 2015 weights):
/// `fs` (h 20, w 1, v 1, b 0.1; expansion tau 15, L 30; closest) and `gsm` (k 10, c 1;
/// hint-only; nearest).
#[test]
fn guided_disparities_match_the_fixture() {
    let device = Device::flex();
    let model = StereoModel::kitti2015(&device).unwrap();
    let (l, r, hints) = motorcycle();
    let gt = Disparity::read(&data("motorcycle/disp_gt.png")).unwrap();
    for (mode, name, epe) in [
        (GuidanceMode::Fs, "disp_fs", 3.839332839517762),
        (GuidanceMode::Gsm, "disp_gsm", 1.8302062548716052),
    ] {
        let guidance = model
            .guidance(GuidanceConfig::new().with_mode(mode))
            .unwrap();
        let disp = model.predict_guided(&l, &r, &hints, &guidance).unwrap();
        let (max, mean, _) = diff(&disp.data, &read_tensor("guidance.safetensors", name).1);
        let m = evaluate(&disp, &gt, None).unwrap();
        println!(
            "{name}: max |d| {max:.3e} px, mean {mean:.3e} px, EPE {:.6} (official {epe:.6})",
            m.epe
        );
        // Per pixel, not only on average (measured on an AVX2 Zen 1: max 2.0e-3 px, mean
        // 1e-5 px for both modes).
        assert!(
            max <= 5e-3 && mean <= 1e-4,
            "{name}: max |d| {max} px, mean {mean} px against the official code"
        );
        assert!(
            (m.epe - epe).abs() <= 1e-3,
            "{name}: EPE {} vs {epe}",
            m.epe
        );
    }
}

/// The recommended guided model (`--weights guided`: the checkpoint fine-tuned with the hint
/// prior before the soft-argmin, its wide layer and the consistency check) against the simplest thing a user could do
/// instead, pasting the expanded hints over the same network's unguided output, on a crop of
/// the real Motorcycle pair (held out of training and tuning): clean hints, and noisy hints
/// with outliers, where paste collapses; and against completing the hints alone (IP-Basic),
/// each row set against the best of them, and scored inside and outside a hint region.
#[test]
fn the_recommended_guidance_beats_paste_and_survives_noisy_hints() {
    use guided_stereo::eval::{complete, evaluate_modes, paste, EvalMode};
    use guided_stereo::guidance::patterns::{valid_range, HintNoise, HintRegion};
    use guided_stereo::{PsmNetConfig, WeightsSource};
    let device = Device::flex();
    let model = StereoModel::load(&PsmNetConfig::new(), WeightsSource::Guided, &device).unwrap();
    // What `--weights guided` runs by default: the guidance the file records.
    let rec = model.default_guidance(GuidanceConfig::new());
    assert_eq!(rec.mode, GuidanceMode::None);
    assert_eq!(rec.prior_logit, Some(40.0));
    assert_eq!(rec.prior_temp, Some(3.0));
    assert_eq!(rec.prior_wide_logit, Some(15.0));
    assert_eq!(rec.reject, Some(3.0));
    // A value set by the caller wins over the recorded one.
    let mine = model.default_guidance(GuidanceConfig::new().with_prior_temp(Some(1.0)));
    assert_eq!(mine.prior_temp, Some(1.0));

    let (l, r, hints) = motorcycle();
    let gt = Disparity::read(&data("motorcycle/disp_gt.png")).unwrap();
    let (x, y, w, h) = (250, 90, 320, 256);
    let (l, r, gt) = (
        l.crop(x, y, w, h).unwrap(),
        r.crop(x, y, w, h).unwrap(),
        gt.crop(x, y, w, h).unwrap(),
    );
    let mut crop = SparseHints::empty(w, h);
    for yy in 0..h {
        for xx in 0..w {
            crop.data[yy * w + xx] = hints.data[(y + yy) * hints.width + x + xx];
        }
    }
    let noisy = HintNoise {
        sigma: 0.5,
        outliers: 0.05,
    }
    .apply(&crop, valid_range(&gt), 192, 1)
    .unwrap();
    let modes = [
        EvalMode::Net(GuidanceMode::None),
        EvalMode::Paste,
        EvalMode::Guided,
        EvalMode::Complete,
    ];
    let base = GuidanceConfig::new();
    let pair = (&l, &r, &gt);
    let clean = evaluate_modes(&model, pair, &crop, &modes, &base, None, None, None).unwrap();
    let (none, pasted, guided, completed) = (&clean[0], &clean[1], &clean[2], &clean[3]);
    println!(
        "clean: none {:.3}, paste {:.3}, complete {:.3}, guided {:.3} (region {:.1} %)",
        none.all.epe,
        pasted.all.epe,
        completed.all.epe,
        guided.all.epe,
        100.0 * guided.region_share
    );
    // `complete` is the hints completed alone, and every row is set against the best of the
    // three simple ones.
    assert_eq!(
        evaluate(&complete(&crop).unwrap(), &gt, None).unwrap(),
        completed.all
    );
    assert!(completed.sparsification.is_none() && completed.band.is_none());
    let best = none.all.epe.min(pasted.all.epe).min(completed.all.epe);
    for rec in &clean {
        let want = rec.all.epe / best;
        assert!(
            (rec.epe_vs_best_simple.unwrap() - want).abs() < 1e-12,
            "{want}"
        );
        assert!(rec.covered.is_none() && rec.uncovered.is_none());
    }
    assert!(guided.epe_vs_best_simple.unwrap() < 0.9);
    // Paste is what it says: the expanded hints where they cover, unguided elsewhere.
    let unguided = model.predict(&l, &r).unwrap();
    let fields = cross_expand(&l.to_rgb8(), &crop, 15.0, 30).unwrap();
    let manual = paste(&unguided, &fields).unwrap();
    // `none` is the unguided network although the weights record a prior.
    assert_eq!(evaluate(&unguided, &gt, None).unwrap(), none.all);
    assert_eq!(evaluate(&manual, &gt, None).unwrap(), pasted.all);
    assert_eq!(
        pasted.outside, none.outside,
        "paste leaves the rest unguided"
    );
    assert!(
        guided.all.epe < 0.9 * pasted.all.epe,
        "{} vs paste {}",
        guided.all.epe,
        pasted.all.epe
    );
    assert!(guided.all.bad3 <= pasted.all.bad3);
    let noisy = evaluate_modes(&model, pair, &noisy, &modes, &base, None, None, None).unwrap();
    let best_simple = noisy[0].all.epe.min(noisy[1].all.epe).min(noisy[3].all.epe);
    println!(
        "noisy: none {:.3}, paste {:.3}, complete {:.3}, guided {:.3}",
        noisy[0].all.epe, noisy[1].all.epe, noisy[3].all.epe, noisy[2].all.epe
    );
    assert!(
        noisy[2].all.epe < 0.9 * best_simple,
        "{} vs {best_simple}",
        noisy[2].all.epe
    );
    // Hints in the lower half only: each row is also scored inside and outside that half.
    let lower: HintRegion = "rows:0.5:1".parse().unwrap();
    let partial = lower.apply(&crop);
    assert!(partial.count() > 0 && partial.count() < crop.count());
    let recs = evaluate_modes(
        &model,
        pair,
        &partial,
        &[EvalMode::Complete],
        &base,
        None,
        None,
        Some(&lower),
    )
    .unwrap();
    let filled = complete(&partial).unwrap();
    let mask = lower.mask(w, h);
    let outside: Vec<bool> = mask.iter().map(|m| !m).collect();
    assert_eq!(
        recs[0].covered,
        Some(evaluate(&filled, &gt, Some(&mask)).unwrap())
    );
    assert_eq!(
        recs[0].uncovered,
        Some(evaluate(&filled, &gt, Some(&outside)).unwrap())
    );
    assert_eq!(
        recs[0].epe_vs_best_simple,
        Some(1.0),
        "its own best simple row"
    );
}

/// The weight volume of every mode (`GuidanceLayer::weights`) against values computed from
/// the paper's formulas in SPEC 2.1's units alone, in double precision, by
/// `tests/fixtures/make_guidance_weights.py` (no project code): `f` and `expand` have no
/// official-code fixture, so this is their reference; guided and unguided cells, distances
/// below and beyond `v`, both level mappings.
#[test]
fn weight_volumes_equal_the_formulas_computed_independently() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/guidance_weights.json");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    let size = |k: &str| v[k].as_u64().unwrap() as usize;
    let floats = |k: &str| -> Vec<f32> {
        v[k].as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    let q = QuarterFields {
        width: size("width"),
        height: size("height"),
        disp: floats("disp"),
        dist: floats("dist"),
        region: v["region"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| r.as_bool().unwrap())
            .collect(),
    };
    let cells = q.width * q.height;
    let device = Device::flex();
    let mut modes = std::collections::BTreeSet::new();
    for case in v["cases"].as_array().unwrap() {
        let mode: GuidanceMode = case["mode"].as_str().unwrap().parse().unwrap();
        let p = |k: &str| case["params"][k].as_f64();
        let exact = case["exact_levels"].as_bool().unwrap();
        let config = GuidanceConfig::new()
            .with_mode(mode)
            .with_k(p("k"))
            .with_c(p("c"))
            .with_h(p("h"))
            .with_w(p("w"))
            .with_v(p("v"))
            .with_b(p("b"))
            .with_exact_levels(exact);
        let layer = config.init(&device).unwrap();
        let got = layer
            .weights(
                std::slice::from_ref(&q),
                DisparityBand::full(size("max_disp")),
                &device,
            )
            .unwrap();
        let levels = size("max_disp") / 4;
        assert_eq!(got.dims(), [1, 1, levels, q.height, q.width]);
        let got = got.into_data().try_to_vec::<f32>().unwrap();
        let want = case["weights"].as_array().unwrap();
        let mut worst = 0.0f64;
        for (l, row) in want.iter().enumerate() {
            for (c, w) in row.as_array().unwrap().iter().enumerate() {
                let (w, g) = (w.as_f64().unwrap(), got[l * cells + c] as f64);
                let err = (g - w).abs() / w.abs().max(1.0);
                worst = worst.max(err);
                assert!(
                    err <= 2e-5,
                    "{mode:?} exact {exact}: level {l} cell {c}: {g} vs {w} (formula)"
                );
            }
        }
        println!("{mode:?} exact levels {exact}: worst relative difference {worst:.2e}");
        modes.insert(mode.name());
    }
    assert_eq!(modes.len(), 4, "every guided mode has a case: {modes:?}");
}

#[test]
fn residual_propagation_changes_only_pixels_the_prior_leaves_and_is_off_by_default() {
    use guided_stereo::{PsmNetConfig, WeightsSource};
    let device = Device::flex();
    let model = StereoModel::load(&PsmNetConfig::new(), WeightsSource::Guided, &device).unwrap();
    let (l, r, hints) = motorcycle();
    let (x, y, w, h) = (250, 90, 256, 256);
    let (l, r) = (l.crop(x, y, w, h).unwrap(), r.crop(x, y, w, h).unwrap());
    // Every fourth hint of the fixture's: the prior leaves part of the crop uncovered.
    let mut crop = SparseHints::empty(w, h);
    let mut n = 0;
    for yy in 0..h {
        for xx in 0..w {
            let v = hints.data[(y + yy) * hints.width + x + xx];
            if v > 0.0 {
                n += 1;
                if n % 4 == 0 {
                    crop.data[yy * w + xx] = v;
                }
            }
        }
    }
    let run = |cfg: GuidanceConfig| {
        let g = model.guidance(cfg).unwrap();
        model.predict_guided(&l, &r, &crop, &g).unwrap()
    };
    let default = run(GuidanceConfig::new());
    let off = run(GuidanceConfig::new().with_residual_sigma(Some(0.0)));
    assert_eq!(default.data, off.data, "off unless asked for");
    let on = run(GuidanceConfig::new().with_residual_sigma(Some(20.0)));
    // The prior of the hints that pass the consistency check, as inference builds it.
    let cfg = model.guidance(GuidanceConfig::new()).unwrap().config;
    let checked = guided_stereo::guidance::CheckedGuidance::check(&l, &crop, &cfg, 192).unwrap();
    let pad = guided_stereo::io::image::Padding::to_multiple(h, w, 16);
    let prior = guided_stereo::guidance::hint_prior(&l, &checked.hints, &checked.config, pad)
        .unwrap()
        .expect("the guided weights record the prior");
    let (mut changed, mut uncovered) = (0, 0);
    for yy in 0..h {
        for xx in 0..w {
            let i = yy * w + xx;
            let covered = prior.has_prior((yy + pad.top) * (w + pad.right) + xx);
            uncovered += usize::from(!covered);
            if on.data[i] != off.data[i] {
                changed += 1;
                assert!(!covered, "({xx}, {yy}) is covered by the prior yet changed");
                assert!((on.data[i] - off.data[i]).abs() < 60.0);
            }
        }
    }
    println!(
        "{changed} of {uncovered} uncovered pixels changed ({} hints)",
        crop.count()
    );
    assert!(uncovered > 500, "{uncovered}");
    assert!(changed > uncovered / 4, "{changed} of {uncovered}");
    let e = model
        .guidance(GuidanceConfig::new().with_residual_disp(Some(-1.0)))
        .unwrap_err()
        .to_string();
    assert!(e.contains("residual_disp"), "{e}");
}

/// Clean hints pin their expansion region (`StereoModel::pin`, on by default) to the
/// expanded value, exactly `pin::pin` over the network's output, and the median filter of
/// `StereoModel::median` filters the other pixels, exactly `WeightedMedian::apply_keeping`;
/// on a Motorcycle crop with sparse hints (every 4th of the fixture's, about 1.1 %) each
/// lowers the error of the guided output; unset, nothing changes.
#[test]
fn pinning_and_the_median_filter_are_what_estimate_returns_and_lower_the_error_on_a_real_crop() {
    use guided_stereo::inference::pin;
    use guided_stereo::{PsmNetConfig, WeightedMedian, WeightsSource};
    let device = Device::flex();
    let mut model =
        StereoModel::load(&PsmNetConfig::new(), WeightsSource::Guided, &device).unwrap();
    assert!(model.pin, "on by default");
    let (l, r, hints) = motorcycle();
    let gt = Disparity::read(&data("motorcycle/disp_gt.pfm")).unwrap();
    let (x, y, w, h) = (250, 90, 256, 256);
    let (l, r) = (l.crop(x, y, w, h).unwrap(), r.crop(x, y, w, h).unwrap());
    let mut crop = SparseHints::empty(w, h);
    let mut truth = vec![0.0f32; w * h];
    let mut n = 0;
    for yy in 0..h {
        for xx in 0..w {
            let i = (y + yy) * hints.width + x + xx;
            truth[yy * w + xx] = gt.data[i];
            if hints.data[i] > 0.0 {
                n += 1;
                if n % 4 == 0 {
                    crop.data[yy * w + xx] = hints.data[i];
                }
            }
        }
    }
    let truth = Disparity::new(w, h, truth).unwrap();
    let g = model.guidance(GuidanceConfig::new()).unwrap();
    let epe = |d: &Disparity| evaluate(d, &truth, None).unwrap().epe;
    model.pin = false;
    let network = model.predict_guided(&l, &r, &crop, &g).unwrap();
    model.pin = true;
    let plain = model.predict_guided(&l, &r, &crop, &g).unwrap();
    // Clean hints: their expansion region takes the expanded values.
    let checked =
        guided_stereo::guidance::CheckedGuidance::check(&l, &crop, &g.config, 192).unwrap();
    println!("noise estimate {:?} px", checked.config.prior_noise);
    let fields = pin::clean_region(&l, &checked)
        .unwrap()
        .expect("clean hints pin their region");
    let mut want = network.clone();
    let kept = pin::pin(&mut want, &fields);
    assert!(kept > w * h / 10 && kept < w * h, "{kept}");
    assert_eq!(plain.data, want.data);
    let e = model
        .estimate(
            &l,
            &r,
            Some(guided_stereo::inference::HintGuidance {
                hints: &crop,
                guidance: &g,
            }),
            None,
            model.band,
        )
        .unwrap();
    assert_eq!(e.pinned_px, kept);
    println!(
        "{} hints; EPE {:.4} -> {:.4} pinned ({kept} px)",
        crop.count(),
        epe(&network),
        epe(&plain)
    );
    assert!(epe(&plain) < epe(&network));
    let m = WeightedMedian::default();
    model.median = Some(m);
    let filtered = model.predict_guided(&l, &r, &crop, &g).unwrap();
    let keep = fields.region_mask();
    let want = m.apply_keeping(&l, &plain, Some(&keep)).unwrap();
    assert_eq!(filtered.data, want.data);
    let changed = filtered
        .data
        .iter()
        .zip(&plain.data)
        .filter(|(a, b)| a != b)
        .count();
    let (before, after) = (epe(&plain), epe(&filtered));
    println!("EPE {before:.4} -> {after:.4} with the median filter, {changed} px changed");
    assert!(changed > w * h / 20, "{changed}");
    assert!(after < before, "{before} -> {after}");
    model.median = None;
    assert_eq!(
        model.predict_guided(&l, &r, &crop, &g).unwrap().data,
        plain.data
    );
}
