//! The disparity search band (`guided_stereo::band`, `inference::band`): a band that holds
//! the scene against every level, a band that cuts it off and is widened, hints with outliers,
//! and what `infer --json` says about the band.

use guided_stereo::burn::prelude::*;
use guided_stereo::inference::band::{BandSource, EDGE_FRACTION};
use guided_stereo::io::disparity::Disparity;
use guided_stereo::{
    evaluate, read_pair, BandChoice, HintGuidance, RgbImage, SparseHints, StereoModel,
    WeightsSource,
};

use crate::common::{cli, data};

/// A 256x256 crop of Motorcycle (its disparities 7-60 px) with its ground truth.
fn crop() -> (RgbImage, RgbImage, Disparity) {
    let (l, r) = read_pair(&data("motorcycle/left.png"), &data("motorcycle/right.png")).unwrap();
    let gt = Disparity::read(&data("motorcycle/disp_gt.pfm")).unwrap();
    let (x, y, w, h) = (250, 90, 256, 256);
    (
        l.crop(x, y, w, h).unwrap(),
        r.crop(x, y, w, h).unwrap(),
        gt.crop(x, y, w, h).unwrap(),
    )
}

fn mean_abs(a: &Disparity, b: &Disparity) -> f64 {
    a.data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| (x - y).abs() as f64)
        .sum::<f64>()
        / a.data.len() as f64
}

#[test]
fn a_band_holding_the_scene_gives_the_full_result_and_a_cut_band_is_widened() {
    let device = Device::flex();
    let model = StereoModel::kitti2015(&device).unwrap();
    let (l, r, gt) = crop();
    let top = gt
        .data
        .iter()
        .copied()
        .filter(|d| d.is_finite())
        .fold(0f32, f32::max);
    assert!(
        top > 40.0 && top < 64.0,
        "the crop's largest disparity: {top}"
    );
    let full = model
        .estimate(&l, &r, None, None, BandChoice::Full)
        .unwrap();
    assert!(full.band.band.is_full() && full.band.source == BandSource::Full);
    assert_eq!(full.band.widenings, 0);
    // Every level is what predict gives, bit for bit.
    assert_eq!(full.disparity, model.predict(&l, &r).unwrap());
    let epe_full = evaluate(&full.disparity, &gt, None).unwrap().epe;

    // 0..128: two thirds of the volume, the scene inside it with 64 px to spare.
    let in_range = |min, max| {
        let choice = BandChoice::Range { min, max };
        model.estimate(&l, &r, None, None, choice).unwrap()
    };
    let inside = in_range(0.0, 127.0);
    assert_eq!((inside.band.band.start(), inside.band.band.end()), (0, 128));
    assert_eq!(inside.band.widenings, 0, "{:?}", inside.band);
    let epe_inside = evaluate(&inside.disparity, &gt, None).unwrap().epe;
    let d = mean_abs(&inside.disparity, &full.disparity);
    println!(
        "band 0..128 vs every level: mean |d| {d:.4} px, EPE {epe_inside:.4} vs {epe_full:.4}"
    );
    assert!(d < 0.15, "mean |d| {d}");
    assert!(
        (epe_inside - epe_full).abs() < 0.05,
        "{epe_inside} vs {epe_full}"
    );

    // 0..32 cuts the scene off: its pixels pile up at the edge, the band is widened until it
    // holds them, and the result is then as good as the full one.
    let cut = in_range(0.0, 31.0);
    let b = cut.band;
    println!("cut band: {b:?}");
    assert_eq!((b.initial.start(), b.initial.end()), (0, 32));
    assert!(b.widenings >= 1, "{b:?}");
    assert!(b.band.end() as f32 > top + 2.0, "{b:?}");
    assert!(b.edge_fraction.1 <= EDGE_FRACTION, "{b:?}");
    let epe_cut = evaluate(&cut.disparity, &gt, None).unwrap().epe;
    assert!(epe_cut < epe_full + 0.3, "{epe_cut} vs {epe_full}");
    // Without the widening that band would have been much worse: its pixels sit at 30 px.
    let at_edge = guided_stereo::inference::band::edge_fraction(&cut.disparity, b.initial);
    assert!(at_edge.1 > 0.2, "{at_edge:?}");
}

#[test]
fn the_automatic_band_comes_from_the_kept_hints_and_infer_reports_it() {
    let device = Device::flex();
    let model = StereoModel::load(
        &guided_stereo::PsmNetConfig::new(),
        WeightsSource::Guided,
        &device,
    )
    .unwrap();
    let (l, r, gt) = crop();
    let mut hints = SparseHints::sample_from_gt(&gt, 0.05, 3).unwrap();
    // 3 % of the hints are outliers at 170-180 px: the 99 % quantile of all the hints would
    // be one of them, the consistency check drops them.
    let idx: Vec<usize> = (0..hints.data.len())
        .filter(|&i| hints.data[i] > 0.0)
        .collect();
    for (k, &i) in idx.iter().enumerate().filter(|(k, _)| k % 33 == 0) {
        hints.data[i] = 170.0 + (k % 11) as f32;
    }
    let guidance = model
        .guidance(model.default_guidance(guided_stereo::GuidanceConfig::new()))
        .unwrap();
    let g = HintGuidance {
        hints: &hints,
        guidance: &guidance,
    };
    let auto = model
        .estimate(&l, &r, Some(g), None, BandChoice::Auto)
        .unwrap();
    let b = auto.band;
    println!("automatic band: {b:?}");
    assert_eq!(b.source, BandSource::Hints);
    let (lo, hi) = b.hint_quantiles.unwrap();
    assert!(
        lo > 5.0 && hi < 64.0,
        "quantiles of the kept hints: {lo} {hi}"
    );
    assert!(b.band.end() <= 128 && !b.band.is_full(), "{b:?}");
    let full = model
        .estimate(&l, &r, Some(g), None, BandChoice::Full)
        .unwrap();
    let (ea, ef) = (
        evaluate(&auto.disparity, &gt, None).unwrap().epe,
        evaluate(&full.disparity, &gt, None).unwrap().epe,
    );
    println!("guided EPE, automatic band {ea:.4}, every level {ef:.4}");
    assert!(ea < ef + 0.05, "{ea} vs {ef}");
    // Without hints `auto` takes the band of sparse patch matches (the first pass), whose
    // quantiles lie in the scene's range; the result stays close to every level's.
    let none = model
        .estimate(&l, &r, None, None, BandChoice::Auto)
        .unwrap();
    assert_eq!(none.band.source, BandSource::Matches, "{:?}", none.band);
    assert!(!none.band.band.is_full() && none.band.first_pass_ms.is_some());
    let (lo, hi) = none.band.hint_quantiles.unwrap();
    let valid: Vec<f32> = gt
        .data
        .iter()
        .copied()
        .filter(|v| v.is_finite() && *v > 0.0)
        .collect();
    let (gmin, gmax) = valid
        .iter()
        .fold((f32::MAX, 0f32), |(a, b), &v| (a.min(v), b.max(v)));
    assert!(
        lo >= gmin - 3.0 && hi <= gmax + 3.0,
        "matches {lo}..{hi}, scene {gmin}..{gmax}"
    );
    let every = model
        .estimate(&l, &r, None, None, BandChoice::Full)
        .unwrap();
    let (en, ee) = (
        evaluate(&none.disparity, &gt, None).unwrap().epe,
        evaluate(&every.disparity, &gt, None).unwrap().epe,
    );
    println!("unguided EPE, band of the matches {en:.4}, every level {ee:.4}");
    assert!(en < ee + 0.05, "{en} vs {ee}");
    // A pair without texture has no matches: every level.
    let flat = guided_stereo::RgbImage::from_rgb8(256, 256, &[128; 256 * 256 * 3]).unwrap();
    let flat = model
        .estimate(&flat, &flat, None, None, BandChoice::Auto)
        .unwrap();
    assert!(flat.band.band.is_full() && flat.band.source == BandSource::NoHints);

    // The command line: the band in --json, `full` and ranges, bad ranges named.
    let dir = tempfile::tempdir().unwrap();
    let (lp, rp, hp) = (
        dir.path().join("l.png"),
        dir.path().join("r.png"),
        dir.path().join("h.png"),
    );
    l.write_png(&lp).unwrap();
    r.write_png(&rp).unwrap();
    hints.write_png(&hp).unwrap();
    let args = |extra: &[&str]| -> Vec<String> {
        let mut v: Vec<String> = ["infer", "--left", lp.to_str().unwrap(), "--right"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        v.push(rp.to_str().unwrap().into());
        v.extend(["--weights", "guided", "--json", "--pfm"].map(String::from));
        v.push(dir.path().join("d.pfm").to_str().unwrap().into());
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    let run = |extra: &[&str]| {
        let a = args(extra);
        let a: Vec<&str> = a.iter().map(|s| s.as_str()).collect();
        cli(&a)
    };
    let (ok, out, err) = run(&["--hints", hp.to_str().unwrap()]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["band"]["source"], "hints", "{v}");
    assert_eq!(
        v["band"]["min"].as_u64(),
        Some(b.band.start() as u64),
        "{v}"
    );
    assert_eq!(v["band"]["max"].as_u64(), Some(b.band.end() as u64), "{v}");
    // Exact hints are clean: they pin their expansion region (on by default), not with
    // `--pin off`; a bad value is refused by name.
    assert_eq!(v["pin"], true, "{v}");
    assert!(v["pinned_px"].as_u64().unwrap() > 0, "{v}");
    let (ok, out, err) = run(&["--hints", hp.to_str().unwrap(), "--pin", "off"]);
    assert!(ok, "{err}");
    let p: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(
        (&p["pin"], &p["pinned_px"]),
        (&false.into(), &0.into()),
        "{p}"
    );
    let (ok, _, err) = run(&["--pin", "maybe"]);
    assert!(!ok);
    assert!(err.contains("'maybe' (expected on or off)"), "{err}");
    let (ok, out, err) = run(&["--disp-range", "16:70"]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(v["band"]["source"], "range", "{v}");
    assert_eq!(v["band"]["initial"], serde_json::json!([16, 80]), "{v}");
    let (ok, _, err) = run(&["--disp-range", "70:16"]);
    assert!(!ok);
    assert!(err.contains("70:16") && err.contains("MIN:MAX"), "{err}");
    // The median filter: said in --json (null when off), a bad setting refused by name.
    assert_eq!(v["median"], serde_json::Value::Null, "{v}");
    let (ok, out, err) = run(&["--disp-range", "16:70", "--median", "on"]);
    assert!(ok, "{err}");
    let m: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    assert_eq!(m["median"], "3:2:20", "{m}");
    let (ok, _, err) = run(&["--median", "3:0:20"]);
    assert!(!ok);
    assert!(err.contains("stride 0"), "{err}");
    // eval's guided rows say which band they searched.
    let gp = dir.path().join("gt.pfm");
    gt.write_pfm(&gp).unwrap();
    let (ok, out, err) = cli(&[
        "eval",
        "--left",
        lp.to_str().unwrap(),
        "--right",
        rp.to_str().unwrap(),
        "--gt",
        gp.to_str().unwrap(),
        "--hints",
        hp.to_str().unwrap(),
        "--weights",
        "guided",
        "--modes",
        "guided",
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    let band = &v["records"][0]["band"];
    assert_eq!(band["source"], "hints", "{v}");
    assert_eq!(band["max"].as_u64(), Some(b.band.end() as u64), "{v}");
}
