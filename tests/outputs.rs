//! What `infer` writes for robotics users: point clouds (`--calib FILE --ply`, read back
//! with a PLY crate and compared with the points computed by hand from the written
//! disparity), and directory jobs spread over machines (`--shard I/N`, `--skip-existing`,
//! pairs matched by file name).

use std::process::Command;

use guided_stereo::eval::sparsification;
use guided_stereo::{read_rgb, Confidence, Disparity, RgbImage};
use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{DefaultElement, Property};

use crate::common::{cli, data};

#[test]
fn infer_writes_the_point_cloud_of_its_disparity_with_the_calibration_and_overrides() {
    let dir = tempfile::tempdir().unwrap();
    // A 256x256 crop of the bundled pair (the network's smallest input: fast).
    let crop = |name: &str| {
        let img = read_rgb(&data(&format!("motorcycle/{name}"))).unwrap();
        let c: RgbImage = img.crop(300, 150, 256, 256).unwrap();
        let p = dir.path().join(name);
        image::RgbImage::from_raw(256, 256, c.to_rgb8())
            .unwrap()
            .save(&p)
            .unwrap();
        (p, c)
    };
    let ((left, left_img), (right, _)) = (crop("left.png"), crop("right.png"));
    // Middlebury calib.txt of the quarter-size pair (f, doffs in px, baseline in mm).
    let calib = dir.path().join("calib.txt");
    std::fs::write(
        &calib,
        "cam0=[994.978 0 311.193; 0 994.978 254.877; 0 0 1]\ncam1=[994.978 0 342.279; 0 994.978 254.877; 0 0 1]\ndoffs=31.086\nbaseline=193.001\nwidth=741\nheight=500\n",
    )
    .unwrap();
    let (ply, pfm) = (dir.path().join("cloud.ply"), dir.path().join("disp.pfm"));
    let conf = dir.path().join("conf.pfm");
    let color = dir.path().join("grey.png");
    let out = Command::new(env!("CARGO_BIN_EXE_guided-stereo"))
        .args([
            "infer",
            "--left",
            left.to_str().unwrap(),
            "--right",
            right.to_str().unwrap(),
        ])
        .args([
            "--calib",
            calib.to_str().unwrap(),
            "--cx",
            "11.193",
            "--max-depth",
            "2500",
        ])
        .args([
            "--ply",
            ply.to_str().unwrap(),
            "--pfm",
            pfm.to_str().unwrap(),
        ])
        .args(["--color", color.to_str().unwrap(), "--colormap", "gray"])
        .args(["--color-range", "20:60", "--legend"])
        .args(["--confidence", conf.to_str().unwrap()])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let disp = Disparity::read(&pfm).unwrap();
    let conf = Confidence::read(&conf).unwrap();
    assert_eq!(conf.data.len(), disp.data.len());
    // The picture: grey levels of the disparity on the given range, clamped.
    let grey = image::open(&color).unwrap().to_rgb8();
    // --legend: a 30-row colour bar under the picture (ticks in metres: the calibration
    // has a baseline in mm), grey from black to white along it.
    assert_eq!((grey.width(), grey.height()), (256, 256 + 30));
    let bar = |x: u32| grey.get_pixel(x, 256 + 9)[0];
    assert!(
        bar(4) == 0 && bar(60) < bar(120) && bar(120) < bar(200),
        "{}",
        bar(120)
    );
    for (i, &d) in disp.data.iter().enumerate().step_by(97) {
        let want = (((d - 20.0) / 40.0).clamp(0.0, 1.0) * 255.0).round() as u8;
        assert_eq!(grey.as_raw()[3 * i], want, "pixel {i}: d {d}");
    }
    let (f, b, doffs, cx, cy) = (994.978f64, 193.001f64, 31.086f64, 11.193f64, 254.877f64);
    let rgb = left_img.to_rgb8();
    let mut want = Vec::new();
    for (i, &d) in disp.data.iter().enumerate() {
        let z = f * b / (d as f64 + doffs);
        if d.is_finite() && z <= 2500.0 {
            let (x, y) = ((i % 256) as f64, (i / 256) as f64);
            want.push((
                [(x - cx) * z / f, (y - cy) * z / f, z],
                &rgb[3 * i..3 * i + 3],
                conf.data[i],
            ));
        }
    }
    assert!(
        want.len() > 1000 && want.len() < 256 * 256,
        "{} points",
        want.len()
    );
    let mut file = std::io::BufReader::new(std::fs::File::open(&ply).unwrap());
    let cloud = Parser::<DefaultElement>::new().read_ply(&mut file).unwrap();
    let vertices = &cloud.payload["vertex"];
    assert_eq!(vertices.len(), want.len());
    let float = |v: &DefaultElement, k: &str| match v[k] {
        Property::Float(x) => x as f64,
        ref p => panic!("{k}: {p:?}"),
    };
    let uchar = |v: &DefaultElement, k: &str| match v[k] {
        Property::UChar(x) => x,
        ref p => panic!("{k}: {p:?}"),
    };
    for (v, (xyz, c, confidence)) in vertices.iter().zip(&want) {
        assert_eq!(
            float(v, "confidence"),
            *confidence as f64,
            "the PLY carries the confidence"
        );
        for (k, w) in ["x", "y", "z"].into_iter().zip(xyz) {
            assert!(
                (float(v, k) - w).abs() <= 1e-4 * w.abs().max(1.0),
                "{k}: {} vs {w}",
                float(v, k)
            );
        }
        assert_eq!(
            [uchar(v, "red"), uchar(v, "green"), uchar(v, "blue")],
            c[..]
        );
    }
}

#[test]
fn directory_jobs_are_matched_by_name_sharded_and_resumed() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r, o) = (
        dir.path().join("L"),
        dir.path().join("R"),
        dir.path().join("O"),
    );
    for d in [&l, &r] {
        std::fs::create_dir(d).unwrap();
    }
    // Three 256x256 pairs (the network's smallest input), written in another order than
    // their names sort in.
    let img = read_rgb(&data("motorcycle/left.png")).unwrap();
    for (k, name) in ["c.png", "a.png", "b.png"].into_iter().enumerate() {
        let c = img.crop(40 * k, 100, 256, 256).unwrap();
        let png = image::RgbImage::from_raw(256, 256, c.to_rgb8()).unwrap();
        png.save(l.join(name)).unwrap();
        png.save(r.join(name)).unwrap();
    }
    let (ls, rs, os) = (
        l.to_str().unwrap(),
        r.to_str().unwrap(),
        o.to_str().unwrap(),
    );
    let written = || {
        let mut v: Vec<String> = std::fs::read_dir(&o)
            .map(|d| {
                d.map(|e| e.unwrap().file_name().into_string().unwrap())
                    .collect()
            })
            .unwrap_or_default();
        v.sort();
        v
    };
    // Slice 1 of 2 of the sorted pairs a, b, c is b alone.
    let (ok, _, e) = cli(&[
        "infer", "--left", ls, "--right", rs, "--out", os, "--shard", "1/2",
    ]);
    assert!(ok, "{e}");
    assert_eq!(written(), ["b.png"]);
    // Slice 0 resumes with a and c; then every output is there and nothing runs.
    let (ok, _, e) = cli(&[
        "infer", "--left", ls, "--right", rs, "--out", os, "--shard", "0/2",
    ]);
    assert!(ok, "{e}");
    assert_eq!(written(), ["a.png", "b.png", "c.png"]);
    let before = std::fs::metadata(o.join("a.png"))
        .unwrap()
        .modified()
        .unwrap();
    let (ok, stdout, e) = cli(&[
        "infer",
        "--left",
        ls,
        "--right",
        rs,
        "--out",
        os,
        "--skip-existing",
        "--json",
    ]);
    assert!(ok, "{e}");
    assert_eq!(
        stdout
            .lines()
            .filter(|l| l.contains("\"skipped\":true"))
            .count(),
        3,
        "{stdout}"
    );
    assert_eq!(
        std::fs::metadata(o.join("a.png"))
            .unwrap()
            .modified()
            .unwrap(),
        before
    );
    // A name on one side only is named; so is a slice that does not exist.
    std::fs::copy(r.join("a.png"), r.join("d.png")).unwrap();
    let (ok, _, e) = cli(&["infer", "--left", ls, "--right", rs, "--out", os]);
    assert!(
        !ok && e.contains("d.png") && e.contains("no left image"),
        "{e}"
    );
    let (ok, _, e) = cli(&[
        "infer", "--left", ls, "--right", rs, "--out", os, "--shard", "2/2",
    ]);
    assert!(!ok && e.contains("2/2") && e.contains("I/N"), "{e}");
}

/// The crop (x, y, w, h) of the bundled pair the left-right and confidence tests run on.
const CROP: (usize, usize, usize, usize) = (200, 120, 320, 256);

/// `crop` of the bundled left and right images written as PNGs into `dir`: their paths.
fn motorcycle_crop(
    dir: &std::path::Path,
    (x, y, w, h): (usize, usize, usize, usize),
) -> [std::path::PathBuf; 2] {
    ["left.png", "right.png"].map(|name| {
        let img = read_rgb(&data(&format!("motorcycle/{name}"))).unwrap();
        let c = img.crop(x, y, w, h).unwrap();
        let p = dir.join(name);
        image::RgbImage::from_raw(w as u32, h as u32, c.to_rgb8())
            .unwrap()
            .save(&p)
            .unwrap();
        p
    })
}

/// The ground truth of [`CROP`], cropped as [`motorcycle_crop`] crops the images.
fn motorcycle_crop_gt() -> Disparity {
    let (x, y, w, h) = CROP;
    Disparity::read(&data("motorcycle/disp_gt.png"))
        .unwrap()
        .crop(x, y, w, h)
        .unwrap()
}

#[test]
fn the_left_right_check_drops_inconsistent_pixels_and_keeps_the_rest_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let paths = motorcycle_crop(dir.path(), CROP);
    let (l, r) = (paths[0].to_str().unwrap(), paths[1].to_str().unwrap());
    let run = |extra: &[&str], out: &str| {
        let pfm = dir.path().join(out);
        let (ok, stdout, e) = cli(&[
            &[
                "infer",
                "--left",
                l,
                "--right",
                r,
                "--json",
                "--pfm",
                pfm.to_str().unwrap(),
            ],
            extra,
        ]
        .concat());
        assert!(ok, "{e}");
        (Disparity::read(&pfm).unwrap(), stdout)
    };
    let (plain, _) = run(&[], "plain.pfm");
    let (checked, stdout) = run(&["--lr-check", "1"], "checked.pfm");
    assert!(plain.data.iter().all(|d| d.is_finite()));
    let dropped = checked.data.iter().filter(|d| !d.is_finite()).count();
    let share = dropped as f64 / checked.data.len() as f64;
    // The left border (no match in the right view) and occlusions go; most pixels stay.
    assert!(share > 0.01 && share < 0.5, "{share}");
    assert!(stdout.contains("\"lr_invalidated\":"), "{stdout}");
    for (a, b) in checked.data.iter().zip(&plain.data) {
        assert!(!a.is_finite() || a == b, "kept pixels are unchanged");
    }
    let (ok, _, e) = cli(&[
        "infer",
        "--left",
        l,
        "--right",
        r,
        "--out",
        "x.png",
        "--lr-check",
        "0",
    ]);
    assert!(
        !ok && e.contains("--lr-check 0") && e.contains("> 0"),
        "{e}"
    );
}

#[test]
fn the_confidence_ranks_pixels_by_their_error_and_filters_them() {
    let dir = tempfile::tempdir().unwrap();
    let paths = motorcycle_crop(dir.path(), CROP);
    let gt = motorcycle_crop_gt();
    let (l, r) = (paths[0].to_str().unwrap(), paths[1].to_str().unwrap());
    let p = |n: &str| dir.path().join(n).to_string_lossy().into_owned();
    let (plain_p, c_pfm, kept_p, c_png) = (p("plain.pfm"), p("c.pfm"), p("kept.pfm"), p("c.png"));
    let path = |s: &String| std::path::PathBuf::from(s);
    let (ok, _, e) = cli(&[
        "infer",
        "--left",
        l,
        "--right",
        r,
        "--pfm",
        &plain_p,
        "--confidence",
        &c_pfm,
    ]);
    assert!(ok, "{e}");
    let plain = Disparity::read(&path(&plain_p)).unwrap();
    let conf = Confidence::read(&path(&c_pfm)).unwrap();
    // It means something: the most confident half of the pixels has a much smaller error.
    let s = sparsification(&plain, &conf, &gt, 20).unwrap();
    println!(
        "crop: half ratio {:.3}, AUC {:.3}, oracle {:.3}",
        s.half_ratio, s.auc, s.oracle_auc
    );
    assert!(s.half_ratio < 0.8, "{s:?}");
    assert!(s.epe[9] < s.epe[19] && s.oracle_auc < s.auc);
    // The filter drops exactly the pixels below the threshold, and says how many.
    let (ok, stdout, e) = cli(&[
        "infer",
        "--left",
        l,
        "--right",
        r,
        "--pfm",
        &kept_p,
        "--confidence",
        &c_png,
        "--min-confidence",
        "0.5",
        "--json",
    ]);
    assert!(ok, "{e}");
    let kept = Disparity::read(&path(&kept_p)).unwrap();
    let png = Confidence::read(&path(&c_png)).unwrap();
    let mut dropped = 0;
    for i in 0..kept.data.len() {
        assert!((png.data[i] - conf.data[i]).abs() <= 0.5 / 65535.0);
        if conf.data[i] < 0.5 {
            assert!(
                kept.data[i].is_nan(),
                "pixel {i} below the threshold is invalid"
            );
            dropped += 1;
        } else {
            assert_eq!(kept.data[i], plain.data[i]);
        }
    }
    assert!(dropped > 0 && dropped < kept.data.len(), "{dropped}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    let share = v["confidence_invalidated"].as_f64().unwrap();
    assert!(
        (share - dropped as f64 / kept.data.len() as f64).abs() < 1e-12,
        "{v}"
    );
    let (ok, _, e) = cli(&[
        "infer",
        "--left",
        l,
        "--right",
        r,
        "--out",
        "x.png",
        "--min-confidence",
        "2",
    ]);
    assert!(
        !ok && e.contains("--min-confidence 2") && e.contains("[0, 1]"),
        "{e}"
    );
}

/// `infer --weights guided --json` of the pair `paths` with the hints `hints` and `flags`,
/// its disparity written to `out`: the report, after asserting the run succeeded.
fn infer_guided_json(
    paths: &[std::path::PathBuf],
    hints: &std::path::Path,
    out: &std::path::Path,
    flags: &[&str],
) -> serde_json::Value {
    let mut args = vec![
        "infer",
        "--left",
        paths[0].to_str().unwrap(),
        "--right",
        paths[1].to_str().unwrap(),
        "--weights",
        "guided",
        "--hints",
        hints.to_str().unwrap(),
        "--pfm",
        out.to_str().unwrap(),
        "--json",
    ];
    args.extend_from_slice(flags);
    let (ok, stdout, e) = cli(&args);
    assert!(ok, "{e}");
    serde_json::from_str(stdout.trim()).unwrap()
}

/// `infer --json` with hints reports what the consistency check kept and the noise it
/// estimated (which widens the prior): near 0 for hints from the ground truth, near 1 px for
/// N(0, 1 px) noise with 10 % outliers, most of which it drops.
#[test]
fn infer_reports_the_kept_hints_and_their_noise() {
    use guided_stereo::guidance::patterns::{valid_range, HintNoise};
    use guided_stereo::guidance::SparseHints;
    let dir = tempfile::tempdir().unwrap();
    let paths = motorcycle_crop(dir.path(), CROP);
    let gt = motorcycle_crop_gt();
    let clean = SparseHints::sample_from_gt(&gt, 0.05, 3).unwrap();
    let noise = HintNoise {
        sigma: 1.0,
        outliers: 0.1,
    };
    let noisy = noise.apply(&clean, valid_range(&gt), 192, 3).unwrap();
    let mut report = Vec::new();
    for (name, hints) in [("clean", &clean), ("noisy", &noisy)] {
        let hp = dir.path().join(format!("{name}_hints.png"));
        hints.write_png(&hp).unwrap();
        let out = dir.path().join(format!("{name}.pfm"));
        let v = infer_guided_json(&paths, &hp, &out, &[]);
        let (n, kept) = (
            v["hints"].as_u64().unwrap(),
            v["hints_kept"].as_u64().unwrap(),
        );
        let noise = v["hint_noise_px"].as_f64().unwrap();
        // The wide layer's reach is off by default: no limit reported.
        assert!(v["hint_wide_reach_px"].is_null(), "{v}");
        // The slope is on by default with the prior: some kept hints carry one, no more
        // than were kept.
        let tilted = v["hints_tilted"].as_u64().unwrap();
        assert!(
            tilted > kept / 2 && tilted <= kept,
            "{tilted} of {kept}: {v}"
        );
        report.push((n, kept, noise));
    }
    let [(n0, k0, s0), (n1, k1, s1)] = report[..] else {
        unreachable!()
    };
    assert_eq!(n0, n1);
    assert!(s0 < 0.3, "clean hints: noise {s0}");
    assert!((0.7..1.6).contains(&s1), "N(0, 1 px) hints: noise {s1}");
    assert!(k0 as f64 > 0.97 * n0 as f64, "clean: {k0} of {n0} kept");
    assert!(
        k1 < n1 && (n1 - k1) as f64 > 0.06 * n1 as f64,
        "noisy: {k1} of {n1} kept (10 % outliers)"
    );
}

/// A new temporary folder with the crop [`CROP`] of the bundled pair and 5 % of its ground
/// truth as hints (seed `seed`) written into it: the folder, the pair's paths, the ground
/// truth, the hints and their file.
fn crop_with_hints(
    seed: u64,
) -> (
    tempfile::TempDir,
    [std::path::PathBuf; 2],
    Disparity,
    guided_stereo::guidance::SparseHints,
    std::path::PathBuf,
) {
    let dir = tempfile::tempdir().unwrap();
    let paths = motorcycle_crop(dir.path(), CROP);
    let gt = motorcycle_crop_gt();
    let hints = guided_stereo::guidance::SparseHints::sample_from_gt(&gt, 0.05, seed).unwrap();
    let hp = dir.path().join("hints.png");
    hints.write_png(&hp).unwrap();
    (dir, paths, gt, hints, hp)
}

/// `infer --guided-area rows:0.5:1` (a sensor that sees the lower half): above the line the
/// output is the unguided network's, to the bit with every level searched (the guided
/// checkpoint's cost volume takes no hints, and the prior and the pinned pixels stop at the
/// area's border), where without it the hints' expansion reaches above; below it the hints
/// guide; hints given above are dropped.
#[test]
fn outside_the_declared_area_the_output_is_the_unguided_networks() {
    let (dir, paths, gt, hints, hp) = crop_with_hints(7);
    let run = |name: &str, flags: &[&str]| {
        let out = dir.path().join(format!("{name}.pfm"));
        let v = infer_guided_json(&paths, &hp, &out, flags);
        (v, Disparity::read(&out).unwrap())
    };
    // Every level: a disparity band drawn from the hints would change the network's own
    // output everywhere (README "Disparity band").
    let full = ["--disp-range", "full"];
    let (v, area) = run(
        "area",
        &[&full[..], &["--guided-area", "rows:0.5:1"]].concat(),
    );
    let (v_all, everywhere) = run("everywhere", &full);
    assert_eq!(v["guided_area"], "rows:0.5:1", "{v}");
    assert!(v_all["guided_area"].is_null(), "{v_all}");
    let un = dir.path().join("unguided.pfm");
    let (l, r) = (paths[0].to_str().unwrap(), paths[1].to_str().unwrap());
    let args = ["infer", "--left", l, "--right", r, "--weights", "guided"];
    let args = [&args[..], &full, &["--pfm"]].concat();
    let (ok, _, e) = cli(&[&args[..], &[un.to_str().unwrap()]].concat());
    assert!(ok, "{e}");
    let unguided = Disparity::read(&un).unwrap();
    let (w, line) = (area.width, area.height / 2);
    let above = 0..line * w;
    assert_eq!(area.data[above.clone()], unguided.data[above.clone()]);
    assert_ne!(everywhere.data[above.clone()], unguided.data[above]);
    let below_line: Vec<bool> = (0..gt.data.len()).map(|i| i >= line * w).collect();
    let epe_below = |d: &Disparity| {
        guided_stereo::eval::evaluate(d, &gt, Some(&below_line))
            .unwrap()
            .epe
    };
    let (guided, plain) = (epe_below(&area), epe_below(&unguided));
    assert!(
        guided < 0.8 * plain,
        "below the line: {guided} against {plain}"
    );
    let below = hints.data[line * w..].iter().filter(|&&d| d > 0.0).count();
    assert_eq!(v["hints"].as_u64(), Some(hints.count() as u64), "{v}");
    let kept = v["hints_kept"].as_u64().unwrap() as usize;
    assert!(
        kept <= below && kept > below * 9 / 10,
        "{kept} of {below}: {v}"
    );
    // eval alike, paste too: above the line every mode scores the unguided network's EPE.
    let gp = dir.path().join("gt.pfm");
    gt.write_pfm(&gp).unwrap();
    let (ok, out, e) = cli(&[
        "eval",
        "--left",
        l,
        "--right",
        r,
        "--gt",
        gp.to_str().unwrap(),
        "--weights",
        "guided",
        "--modes",
        "none,paste,guided",
        "--hint-density",
        "0.05",
        "--seed",
        "7",
        "--hint-region",
        "rows:0.5:1",
        "--guided-area",
        "rows:0.5:1",
        "--disp-range",
        "full",
        "--plot",
        "/dev/null",
        "--json",
    ]);
    assert!(ok, "{e}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let above = |k: usize| v["records"][k]["uncovered"]["epe"].as_f64().unwrap();
    assert_eq!((above(1), above(2)), (above(0), above(0)), "{v}");
    assert_eq!(v["records"][2]["mode"], "guided", "{v}");
}

/// `infer --prior-temp-auto true` reports the temperature the hints chose, one of the
/// candidates, and the output is the one that temperature gives when set; without it nothing
/// is reported.
#[test]
fn infer_with_the_temperature_chosen_by_the_hints_uses_the_one_it_reports() {
    let (dir, paths, _, _, hp) = crop_with_hints(5);
    let run = |name: &str, flags: &[&str]| {
        let out = dir.path().join(format!("{name}.pfm"));
        let v = infer_guided_json(&paths, &hp, &out, flags);
        (v, std::fs::read(out).unwrap())
    };
    let (plain, _) = run("plain", &[]);
    assert!(plain["hint_prior_temp"].is_null(), "{plain}");
    let (auto, chosen) = run("auto", &["--prior-temp-auto", "true"]);
    let t = auto["hint_prior_temp"].as_f64().expect("a temperature");
    assert!([1.0, 1.5, 2.0, 3.0, 5.0].contains(&t), "{auto}");
    let (_, set) = run("set", &["--prior-temp", &t.to_string()]);
    assert!(chosen == set, "the output of temperature {t} set by hand");
}

/// `--precision bf16` on each bf16 path this CPU has (AMX, AVX512-BF16): on the Motorcycle
/// crop, unguided and guided (5 % hints from the ground truth), the disparities stay within
/// 0.05 px of fp32 on average and the EPE within 0.01 px (issue 14's accuracy bounds).
/// Everywhere: with the kernels capped below AVX512-BF16, bf16 is refused with the reason and
/// `auto` runs fp32; `auto` picks bf16 only with AMX.
#[test]
fn bf16_disparities_match_fp32_and_bf16_is_refused_without_bf16_kernels() {
    use guided_stereo::guidance::SparseHints;
    use guided_stereo::{evaluate, Isa};
    let dir = tempfile::tempdir().unwrap();
    let paths = motorcycle_crop(dir.path(), CROP);
    let gt = motorcycle_crop_gt();
    let hp = dir.path().join("hints.png");
    SparseHints::sample_from_gt(&gt, 0.05, 5)
        .unwrap()
        .write_png(&hp)
        .unwrap();
    let run = |precision: &str, guided: bool, isa: Option<&str>| {
        let out = dir
            .path()
            .join(format!("{precision}_{guided}_{}.pfm", isa.unwrap_or("cpu")));
        let mut args = vec![
            "infer",
            "--left",
            paths[0].to_str().unwrap(),
            "--right",
            paths[1].to_str().unwrap(),
            "--pfm",
            out.to_str().unwrap(),
            "--precision",
            precision,
            "--json",
        ];
        if guided {
            args.extend(["--weights", "guided", "--hints", hp.to_str().unwrap()]);
        }
        let mut c = Command::new(env!("CARGO_BIN_EXE_guided-stereo"));
        // `None` is the CPU's own set, also when the tests run under a cap.
        match isa {
            Some(isa) => c.env(guided_stereo::ISA_VAR, isa),
            None => c.env_remove(guided_stereo::ISA_VAR),
        };
        let o = c.args(&args).output().unwrap();
        let (stdout, stderr) = (
            String::from_utf8_lossy(&o.stdout).into_owned(),
            String::from_utf8_lossy(&o.stderr).into_owned(),
        );
        (o.status.success(), stdout, stderr, out)
    };
    let (ok, _, e, _) = run("bf16", false, Some("avx2"));
    assert!(
        !ok && e.contains("bf16 needs AVX512-BF16 or AMX") && e.contains("avx2"),
        "{e}"
    );
    let (ok, stdout, e, _) = run("auto", false, Some("avx2"));
    assert!(ok, "{e}");
    assert!(e.contains("precision: fp32 (auto"), "{e}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["precision"], "fp32");
    if !Isa::detect().has_avx512_bf16() {
        guided_stereo::test_skipped(
            "this CPU has neither AVX512-BF16 nor AMX: bf16 accuracy is not measured (only the refusal)",
        );
        return;
    }
    // Capped to AVX512-BF16, auto is bf16 on AMD (measured 1.6-1.9x faster there) and fp32
    // on Intel (measured slower), and says why.
    let (ok, stdout, e, _) = run("auto", false, Some("avx512bf16"));
    let (want, why) = if Isa::bf16_dots_pay() {
        ("bf16", "AVX512-BF16 on AMD")
    } else {
        ("fp32", "AVX512-BF16 alone measured slower")
    };
    assert!(ok && e.contains(why), "{e}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["precision"], want);
    let paths: Vec<Option<&str>> = if Isa::detect().has_amx() {
        vec![None, Some("avx512bf16")]
    } else {
        vec![None]
    };
    for (isa, guided) in paths.into_iter().flat_map(|i| [(i, false), (i, true)]) {
        let mut preds = Vec::new();
        for precision in ["fp32", "bf16"] {
            let (ok, stdout, e, out) = run(precision, guided, isa);
            assert!(ok, "{e}");
            let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
            assert_eq!(v["precision"], precision);
            let want = isa.map_or(Isa::detect().name(), |i| i);
            assert_eq!(v["isa"], want, "{v}");
            preds.push(Disparity::read(&out).unwrap());
        }
        let (a, b) = (&preds[0], &preds[1]);
        let mean = a
            .data
            .iter()
            .zip(&b.data)
            .map(|(p, q)| (p - q).abs() as f64)
            .sum::<f64>()
            / a.data.len() as f64;
        let (ea, eb) = (
            evaluate(a, &gt, None).unwrap().epe,
            evaluate(b, &gt, None).unwrap().epe,
        );
        assert!(
            mean > 0.0 && mean <= 0.05,
            "{isa:?} guided {guided}: mean |bf16 - fp32| {mean} px"
        );
        assert!(
            (ea - eb).abs() <= 0.01,
            "{isa:?} guided {guided}: EPE fp32 {ea}, bf16 {eb}"
        );
    }
}

/// An output file named for another format is refused before the network runs, naming the
/// file, the flag and the format it writes (`--out D.pfm` would have been a PNG).
#[test]
fn an_output_named_for_another_format_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    // A crop: the one output written at the end needs a forward, the refusals none.
    let [l, r] = motorcycle_crop(dir.path(), CROP);
    // The calibration --ply needs (checked first).
    let calib = data("motorcycle/calib.json");
    let infer = |flag: &str, target: &std::path::Path| {
        cli(&[
            "infer",
            "--left",
            l.to_str().unwrap(),
            "--right",
            r.to_str().unwrap(),
            "--calib",
            calib.to_str().unwrap(),
            flag,
            target.to_str().unwrap(),
        ])
    };
    for (flag, name, wants) in [
        ("--out", "d.pfm", ".png"),
        ("--pfm", "d.png", ".pfm"),
        ("--color", "c.jpg", ".png"),
        ("--ply", "p.pcd", ".ply"),
    ] {
        let target = dir.path().join(name);
        let (ok, _, e) = infer(flag, &target);
        assert!(
            !ok && e.contains(name) && e.contains(flag) && e.contains(wants),
            "{flag} {name}: {e}"
        );
        assert!(!target.exists(), "{flag} {name}: written anyway");
    }
    // Upper-case extensions are the same format.
    let target = dir.path().join("D.PNG");
    let (ok, _, e) = infer("--out", &target);
    assert!(ok && target.exists(), "{e}");
}

/// `infer --sequence` over a directory of generated frames: the first frame runs alone, each
/// later one with the previous frame's confident disparities as hints (reported per frame),
/// and it cannot be sharded or given a bad prior.
#[test]
fn a_sequence_carries_each_frame_to_the_next() {
    use guided_stereo::data::synthetic::{generate_sequence, SequenceMotion, SyntheticConfig};
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = (dir.path().join("left"), dir.path().join("right"));
    std::fs::create_dir_all(&l).unwrap();
    std::fs::create_dir_all(&r).unwrap();
    let cfg = SyntheticConfig {
        width: 256,
        height: 256,
        max_disp: 60.0,
        layers: 4,
        weak_texture: 0.5,
        ..SyntheticConfig::default()
    };
    let motion = SequenceMotion {
        camera: 0.03,
        movers: 1,
        speed: (3.0, 1.0),
    };
    for (t, f) in generate_sequence(&cfg, 3, 3, motion).iter().enumerate() {
        f.pair
            .left
            .write_png(&l.join(format!("{t:03}.png")))
            .unwrap();
        f.pair
            .right
            .write_png(&r.join(format!("{t:03}.png")))
            .unwrap();
    }
    let s = |p: &std::path::Path| p.to_str().unwrap().to_string();
    // `infer --sequence` over the frames into `out`, `extra` added: (ok, stdout, stderr).
    let sequence = |out: &std::path::Path, extra: &[&str]| {
        let (ls, rs, os) = (s(&l), s(&r), s(out));
        let mut args = vec![
            "infer",
            "--left",
            &ls,
            "--right",
            &rs,
            "--pfm",
            &os,
            "--sequence",
        ];
        args.extend(extra);
        cli(&args)
    };
    // Its `--json` lines, one a frame.
    let frames_of = |out: &std::path::Path, extra: &[&str]| -> Vec<serde_json::Value> {
        let (ok, stdout, err) = sequence(out, &[extra, &["--json"]].concat());
        assert!(ok, "{err}");
        stdout
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    };
    let out = dir.path().join("out");
    let frames = frames_of(&out, &[]);
    assert_eq!(frames.len(), 3);
    // `--disp-range auto` without sensor hints: the first frame's first pass takes the band
    // of sparse patch matches, here too few of them on the generated layers (14 of 19
    // corners: fewer than 20), so every level; the warm start runs the frame again with
    // that pass's disparities as hints and their band (source `first_pass`); later frames
    // take the band of the previous frame's disparities (their quantiles and a 64 px margin).
    for (t, f) in frames.iter().enumerate() {
        // A 4-px grid of a 256 x 256 frame has 4096 pixels; most are confident.
        let n = f["temporal_hints"].as_u64().unwrap();
        assert!(n > 1000 && n <= 4096, "{f}");
        let source = if t == 0 {
            "first_pass"
        } else {
            "previous_frame"
        };
        assert_eq!(f["band"]["source"], source, "{f}");
        let top = f["band"]["max"].as_f64().unwrap();
        let q_hi = f["band"]["hint_quantiles"][1].as_f64().unwrap();
        assert!(top >= q_hi + 64.0 && top < 192.0, "{f}");
    }
    assert!(out.join("002.pfm").is_file());
    // Without the warm start the first frame has no prior and searches every level.
    let cold = dir.path().join("cold");
    let first = frames_of(&cold, &["--temporal-warm-start", "false"]).remove(0);
    assert!(first["temporal_hints"].is_null(), "{first}");
    assert_eq!(first["band"]["source"], "no_hints", "{first}");
    assert_eq!(first["band"]["max"], 192, "{first}");
    let pfm = |p: std::path::PathBuf| Disparity::read(&p).unwrap().data;
    assert_ne!(pfm(cold.join("000.pfm")), pfm(out.join("000.pfm")));
    for (extra, want) in [
        (["--shard", "0/2"], "--shard"),
        (["--temporal-logit", "0"], "log-odds 0"),
    ] {
        let (ok, _, err) = sequence(&out, &extra);
        assert!(!ok && err.contains(want), "{want}: {err}");
    }
}

/// `bench --stream N`: the stream (previous frame's prior and band) against the same frames
/// one by one over every level, each frame's time, band and EPE against the generated truth.
#[test]
fn bench_stream_reports_both_ways_over_the_same_frames() {
    let (ok, stdout, err) = cli(&[
        "bench",
        "--no-forward",
        "--stream",
        "2",
        "--size",
        "256x256",
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["mode"], "stream", "{v}");
    let r = &v["result"];
    assert_eq!(
        (r["height"].as_u64(), r["width"].as_u64()),
        (Some(256), Some(256))
    );
    let runs = r["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 2, "{r}");
    assert_eq!(
        (runs[0]["mode"].as_str(), runs[1]["mode"].as_str()),
        (Some("stream"), Some("frame-by-frame"))
    );
    for run in runs {
        assert_eq!(run["seconds"].as_array().unwrap().len(), 2, "{run}");
        assert!(run["fps"].as_f64().unwrap() > 0.0, "{run}");
        for e in run["epe"].as_array().unwrap() {
            // Generated layers at 4-80 px: the guided weights are within a few px.
            let e = e.as_f64().unwrap();
            assert!(e > 0.0 && e < 10.0, "{run}");
        }
    }
    let band = |run: usize, frame: usize| runs[run]["bands"][frame].clone();
    // The stream's first frame takes the band of its first pass (the warm start), then
    // the previous frame's; frame by frame searches every level.
    assert_eq!(band(0, 0)[1], "first_pass", "{r}");
    assert_eq!(band(0, 1)[1], "previous_frame", "{r}");
    assert!(band(0, 1)[0][1].as_u64().unwrap() < 192, "{r}");
    assert_eq!(band(1, 1), serde_json::json!([[0, 192], "full"]));
    // The warm-started first frame is more accurate than the same frame one by one.
    let first = |run: usize| runs[run]["epe"][0].as_f64().unwrap();
    assert!(first(0) < first(1), "{r}");
}

/// A still real scene (the Motorcycle crop, the same pair three times) through a stream with
/// the official KITTI weights, the command line's default: no frame is worse than the
/// pair one by one. When the previous frame's hints went into the cost volume (the f^s
/// guidance these weights are given), the second frame of the whole pair had EPE 2.97
/// against the first's 1.81 and the error grew every frame.
#[test]
fn a_still_real_scene_gets_no_worse_frame_after_frame() {
    use guided_stereo::eval::metrics::evaluate;
    use guided_stereo::inference::band::BandChoice;
    use guided_stereo::inference::{Stream, TemporalPrior};
    use guided_stereo::{GuidanceConfig, GuidanceMode, PsmNetConfig, StereoModel, WeightsSource};
    let device = guided_stereo::burn::prelude::Device::flex();
    let model = StereoModel::load(&PsmNetConfig::new(), WeightsSource::Kitti2015, &device).unwrap();
    let (x, y, w, h) = CROP;
    let [left, right] = ["left.png", "right.png"].map(|n| {
        read_rgb(&data(&format!("motorcycle/{n}")))
            .unwrap()
            .crop(x, y, w, h)
            .unwrap()
    });
    let gt = motorcycle_crop_gt();
    let alone = model
        .estimate(&left, &right, None, None, BandChoice::Auto)
        .unwrap();
    let one = evaluate(&alone.disparity, &gt, None).unwrap();
    // These weights recorded no guidance: with hints they take the bundled guided
    // checkpoint's (the hint prior, nothing in the cost volume), values set by the caller
    // winning.
    let base = model.default_guidance(GuidanceConfig::new());
    assert_eq!(
        (base.mode, base.prior_logit, base.prior_temp, base.reject),
        (GuidanceMode::None, Some(40.0), Some(3.0), Some(3.0))
    );
    let mine = model.default_guidance(GuidanceConfig::new().with_prior_logit(Some(7.0)));
    assert_eq!(mine.prior_logit, Some(7.0));
    let mut stream = Stream::new(&model, Some((TemporalPrior::default(), &base))).unwrap();
    for t in 0..3 {
        let frame = stream
            .next(&model, &left, &right, None, None, BandChoice::Auto)
            .unwrap();
        assert!(frame.temporal_hints.unwrap() > 1000, "frame {t}");
        let m = evaluate(&frame.estimate.disparity, &gt, None).unwrap();
        assert!(
            m.epe <= one.epe + 0.02 && m.bad3 <= one.bad3 + 0.005,
            "frame {t}: EPE {} bad-3 {} against {} {} one by one",
            m.epe,
            m.bad3,
            one.epe,
            one.bad3
        );
    }
}

/// `infer --refine`: each pair twice, the second pass with the first's confident
/// disparities as weak hints; on the Motorcycle crop with the default weights more accurate
/// than one pass, reported in `--json`; not with `--sequence`.
#[test]
fn infer_refine_runs_a_second_pass_on_the_first_ones_disparities() {
    use guided_stereo::eval::metrics::evaluate;
    let dir = tempfile::tempdir().unwrap();
    let paths = motorcycle_crop(dir.path(), CROP);
    let (l, r) = (paths[0].to_str().unwrap(), paths[1].to_str().unwrap());
    let gt = motorcycle_crop_gt();
    let run = |extra: &[&str], out: &str| {
        let pfm = dir.path().join(out);
        let args = [
            &["infer", "--left", l, "--right", r, "--json", "--pfm"],
            &[pfm.to_str().unwrap()][..],
            extra,
        ]
        .concat();
        let (ok, stdout, e) = cli(&args);
        assert!(ok, "{e}");
        let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
        (
            evaluate(&Disparity::read(&pfm).unwrap(), &gt, None).unwrap(),
            v,
        )
    };
    let (one, v1) = run(&[], "one.pfm");
    let (two, v2) = run(&["--refine"], "two.pfm");
    assert!(v1["temporal_hints"].is_null(), "{v1}");
    assert!(v2["temporal_hints"].as_u64().unwrap() > 1000, "{v2}");
    assert_eq!(v2["band"]["source"], "first_pass", "{v2}");
    assert!(
        two.epe < one.epe && two.bad3 <= one.bad3,
        "refined EPE {} bad-3 {} against {} {}",
        two.epe,
        two.bad3,
        one.epe,
        one.bad3
    );
    let (ok, _, e) = cli(&["infer", "--left", l, "--right", r, "--refine", "--sequence"]);
    assert!(!ok && e.contains("--sequence"), "{e}");
}
