//! Rectification against OpenCV's values (`tests/fixtures/rectify/`, written by
//! `benches/rectify_opencv.py` with OpenCV 4.10), the calibration formats, the alignment
//! check on rectified and made-unrectified pairs, and `rectify` / `infer --rectify`.

use std::path::{Path, PathBuf};

use guided_stereo::data::synthetic::{generate, SyntheticConfig};
use guided_stereo::io::rig::{Distortion, RectifiedRig, RigFile};
use guided_stereo::rectify::{
    check_alignment, disparity_to_depth, stereo_rectify, Rectifier, RemapTable, MISALIGNED_PX,
};
use guided_stereo::{read_pair, Disparity, RgbImage};
use serde_json::Value;

use crate::common::{cli, data};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/rectify")
        .join(name)
}

fn reference() -> Value {
    serde_json::from_str(&std::fs::read_to_string(fixture("reference.json")).unwrap()).unwrap()
}

fn read(names: &[&str]) -> RigFile {
    let paths: Vec<PathBuf> = names.iter().map(|n| fixture(n)).collect();
    RigFile::read(&paths).unwrap_or_else(|e| panic!("{names:?}: {e}"))
}

fn raw(file: RigFile) -> guided_stereo::io::rig::StereoRig {
    match file {
        RigFile::Raw(r) => r,
        other => panic!("not an unrectified rig: {other:?}"),
    }
}

fn matrix(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .flat_map(|row| match row.as_array() {
            Some(r) => r.iter().map(|x| x.as_f64().unwrap()).collect::<Vec<_>>(),
            None => vec![row.as_f64().unwrap()],
        })
        .collect()
}

/// `|a - b| <= rel * max(|b|, 1)` elementwise, with the worst ratio in the message.
fn assert_close(what: &str, a: &[f64], b: &[f64], rel: f64) {
    assert_eq!(a.len(), b.len(), "{what}");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= rel * y.abs().max(1.0),
            "{what}[{i}]: ours {x}, OpenCV {y} (|d| {:.3e})\nours   {a:?}\nOpenCV {b:?}",
            (x - y).abs()
        );
    }
}

#[test]
fn every_calibration_format_reads_as_the_same_rig() {
    let yml = raw(read(&["stereo.yml"]));
    assert_eq!((yml.format, yml.size), ("OpenCV YAML", Some((741, 500))));
    let xml = raw(read(&["stereo.xml"]));
    assert_eq!((xml.format, xml.size), ("OpenCV XML", Some((741, 500))));
    let split = raw(read(&["intrinsics.yml", "extrinsics.yml"]));
    assert_eq!(split.size, None);
    for other in [&xml, &split] {
        assert_eq!(
            (other.left, other.right, other.rotation, other.translation),
            (yml.left, yml.right, yml.rotation, yml.translation)
        );
    }
    let r = reference();
    let pinhole = &r["rigs"]["pinhole"];
    assert_eq!(yml.left.k.concat(), matrix(&pinhole["K1"]));
    assert_eq!(yml.translation.to_vec(), matrix(&pinhole["T"]));
    let Distortion::Radial(d) = yml.right.distortion else {
        panic!("pinhole")
    };
    assert_eq!(d[..5].to_vec(), matrix(&pinhole["D2"]));
    assert_eq!(d[5..], [0.0; 7]);

    // Kalibr: metres, 4 radtan coefficients, the same rotation.
    let kalibr = raw(read(&["camchain.yaml"]));
    assert_eq!(
        (kalibr.format, kalibr.unit, kalibr.size),
        ("Kalibr camchain", Some("m"), Some((741, 500)))
    );
    assert_eq!(kalibr.left.k, yml.left.k);
    for (a, b) in kalibr.translation.iter().zip(yml.translation) {
        assert!((a * 1000.0 - b).abs() < 1e-9, "{a} {b}");
    }
    for (a, b) in kalibr.rotation.concat().iter().zip(yml.rotation.concat()) {
        assert!((a - b).abs() < 1e-15);
    }
    let fisheye = raw(read(&["camchain_equidistant.yaml"]));
    assert_eq!(
        fisheye.left.distortion,
        Distortion::Equidistant([-0.02, 0.006, -0.001, 0.0002])
    );
    // ROS camera_info of both cameras: the rectification comes solved.
    match read(&["left.yaml", "right.yaml"]) {
        RigFile::Solved(s) => {
            assert_eq!((s.format, s.size), ("ROS camera_info", Some((741, 500))));
            assert_eq!(s.left.projection.concat(), matrix(&r["fisheye"]["P1"]));
            assert_eq!(s.right.rotation.concat(), matrix(&r["fisheye"]["R2"]));
        }
        other => panic!("{other:?}"),
    }
    // A rectified format passes through.
    assert!(matches!(
        RigFile::read(&[data("motorcycle/calib.json")]).unwrap(),
        RigFile::Rectified(c) if c.focal == 994.978
    ));
}

/// Our maps of both cameras at OpenCV's sampled pixels (`[x, y, map_x, map_y]` per side),
/// within 2e-3 px (float maps).
fn assert_maps(what: &str, rig: &RectifiedRig, want: &Value) {
    for (side, cam) in [("left", &rig.left), ("right", &rig.right)] {
        let map = RemapTable::new(cam, 741, 500).unwrap();
        for s in want[side].as_array().unwrap() {
            let s = matrix(s);
            let i = s[1] as usize * 741 + s[0] as usize;
            let (x, y) = (map.x[i] as f64, map.y[i] as f64);
            assert!(
                (x - s[2]).abs() < 2e-3 && (y - s[3]).abs() < 2e-3,
                "{what} {side} map at ({}, {}): ours ({x}, {y}), OpenCV ({}, {})",
                s[0],
                s[1],
                s[2],
                s[3]
            );
        }
    }
}

#[test]
fn stereo_rectify_gives_opencvs_matrices_and_maps() {
    let r = reference();
    for (name, file, scale) in [
        ("pinhole", vec!["stereo.yml"], 1.0),
        ("pinhole", vec!["stereo.xml"], 1.0),
        ("pinhole", vec!["intrinsics.yml", "extrinsics.yml"], 1.0),
        ("rational", vec!["rational.yml"], 1.0),
        // Kalibr's file is in metres: P2's T_x and Q's last row scale by 1000.
        ("pinhole", vec!["camchain.yaml"], 1000.0),
    ] {
        let rig = raw(read(&file));
        for (alpha, want) in r["rigs"][name]["alphas"].as_object().unwrap() {
            let what = format!("{name} {file:?} alpha {alpha}");
            let got = stereo_rectify(&rig, 741, 500, alpha.parse().unwrap()).unwrap();
            assert_close(
                &format!("{what} R1"),
                &got.left.rotation.concat(),
                &matrix(&want["R1"]),
                1e-9,
            );
            assert_close(
                &format!("{what} R2"),
                &got.right.rotation.concat(),
                &matrix(&want["R2"]),
                1e-9,
            );
            assert_close(
                &format!("{what} P1"),
                &got.left.projection.concat(),
                &matrix(&want["P1"]),
                1e-6,
            );
            let mut p2 = got.right.projection.concat();
            p2[3] *= scale;
            assert_close(&format!("{what} P2"), &p2, &matrix(&want["P2"]), 1e-6);
            let mut q = disparity_to_depth(&got).concat();
            q[14] /= scale;
            q[15] /= scale;
            assert_close(&format!("{what} Q"), &q, &matrix(&want["Q"]), 1e-6);
            // initUndistortRectifyMap at the sampled pixels (float maps).
            assert_maps(&what, &got, &want["maps"]);
        }
    }
    // The equidistant model: ROS files with OpenCV's fisheye rectification, our maps
    // against cv::fisheye::initUndistortRectifyMap.
    let rc = Rectifier::new(&read(&["left.yaml", "right.yaml"]), 741, 500, 0.0).unwrap();
    assert_eq!(rc.source, "file");
    assert_maps("fisheye", &rc.rig.unwrap(), &r["fisheye"]["maps"]);
    // A Kalibr equidistant rig rectifies (Bouguet's steps with the fisheye model).
    let fe = raw(read(&["camchain_equidistant.yaml"]));
    let solved = stereo_rectify(&fe, 741, 500, 0.0).unwrap();
    let c = solved.calibration().unwrap();
    assert!(
        c.focal > 500.0 && c.focal < 800.0 && (c.baseline - 0.1932).abs() < 1e-3,
        "{c:?}"
    );
}

/// Motorcycle (rectified, 741 x 500) as the raw cameras of the fixture's pinhole rig would
/// have seen it: each view through the inverse of its rectification map.
fn raw_motorcycle() -> (RgbImage, RgbImage, RectifiedRig) {
    let rig = stereo_rectify(&raw(read(&["stereo.yml"])), 741, 500, 0.0).unwrap();
    let (l, r) = read_pair(&data("motorcycle/left.png"), &data("motorcycle/right.png")).unwrap();
    (
        RemapTable::inverse(&rig.left, 741, 500).apply(&l),
        RemapTable::inverse(&rig.right, 741, 500).apply(&r),
        rig,
    )
}

#[test]
fn a_pair_made_unrectified_is_caught_and_rectified_back() {
    let (rl, rr, _) = raw_motorcycle();
    let before = check_alignment(&rl, &rr, 192);
    let v = before.vertical_px.expect("enough matches on Motorcycle");
    assert!(before.misaligned() && v >= 1.5, "{before:?}");
    let warning = before.warning().unwrap();
    assert!(
        warning.contains("--rectify") && warning.contains("not look rectified"),
        "{warning}"
    );

    let rc = Rectifier::new(&read(&["stereo.yml"]), 741, 500, 0.0).unwrap();
    let (l, r) = rc.rectify(&rl, &rr).unwrap();
    let after = check_alignment(&l, &r, 192);
    assert!(
        !after.misaligned() && after.vertical_px.unwrap() < 0.5,
        "{after:?}"
    );
    assert!(after.matches >= 40, "{after:?}");
    // Back to the original within the blur of two bilinear resamplings, away from the
    // borders the raw view does not cover.
    let (ol, _) = read_pair(&data("motorcycle/left.png"), &data("motorcycle/right.png")).unwrap();
    let (mut sum, mut n) = (0.0, 0);
    for y in 40..460 {
        for x in 40..700 {
            for c in 0..3 {
                let i = (y * 741 + x) * 3 + c;
                sum += (l.data[i] - ol.data[i]).abs() as f64;
                n += 1;
            }
        }
    }
    let mean = 255.0 * sum / n as f64;
    assert!(
        mean < 4.0,
        "mean |rectified - original| = {mean:.2} grey levels"
    );
    // A calibration of another size is refused, naming both sizes.
    let e = Rectifier::new(&read(&["stereo.yml"]), 640, 480, 0.0).unwrap_err();
    assert!(e.contains("741x500") && e.contains("640x480"), "{e}");
    let small = rl.crop(0, 0, 640, 480).unwrap();
    let e = rc.rectify(&small, &small).unwrap_err().to_string();
    assert!(e.contains("640x480") && e.contains("741x500"), "{e}");
}

#[test]
fn rectified_pairs_raise_no_warning() {
    let mut seen = Vec::new();
    for pair in ["motorcycle", "oakd_desk"] {
        let (l, r) = read_pair(
            &data(&format!("{pair}/left.png")),
            &data(&format!("{pair}/right.png")),
        )
        .unwrap();
        let al = check_alignment(&l, &r, 192);
        assert!(!al.misaligned() && al.matches >= 20, "{pair}: {al:?}");
        seen.push((pair.to_string(), al.vertical_px.unwrap()));
    }
    for (i, (weak, slant)) in [(0.0, 0.0), (0.7, 0.0), (0.3, 0.3)].into_iter().enumerate() {
        let cfg = SyntheticConfig {
            weak_texture: weak,
            slant,
            ..SyntheticConfig::default()
        };
        for seed in 0..3 {
            let p = generate(&cfg, 100 + seed);
            let al = check_alignment(&p.left, &p.right, 192);
            assert!(!al.misaligned(), "scene {i} seed {seed}: {al:?}");
            seen.push((
                format!("scene {i}/{seed}"),
                al.vertical_px.unwrap_or(f64::NAN),
            ));
        }
    }
    eprintln!("vertical misalignment of rectified pairs (px): {seen:?}");
    // No texture at all: no verdict, no warning.
    let flat = RgbImage {
        width: 320,
        height: 200,
        data: vec![0.5; 320 * 200 * 3],
    };
    let al = check_alignment(&flat, &flat, 192);
    assert_eq!((al.vertical_px, al.misaligned()), (None, false), "{al:?}");
}

#[test]
fn rigs_this_tool_cannot_use_are_refused_with_the_reason() {
    let text = std::fs::read_to_string(fixture("stereo.yml")).unwrap();
    let rig = raw(RigFile::parse(&text).unwrap());
    let mut above = rig;
    above.translation = [1.0, -190.0, 0.0];
    let e = stereo_rectify(&above, 741, 500, 0.0).unwrap_err();
    assert!(e.contains("above each other"), "{e}");
    let mut swapped = rig;
    swapped.translation = [193.0, 0.0, 0.0];
    let e = stereo_rectify(&swapped, 741, 500, 0.0).unwrap_err();
    assert!(e.contains("swap"), "{e}");
    for (edit, want) in [
        (text.replace("K2:", "Kx:"), "no K2"),
        (
            text.replace("rows: 3\n   cols: 1", "rows: 2\n   cols: 1")
                .replace(", -2.3999999999999999 ]", " ]"),
            "T has 2 numbers",
        ),
        (
            text.replacen("0.99979750926420552", "0.5", 1),
            "R is not a rotation",
        ),
        (
            text.replacen("data: [ 720.", "data: [ -720.", 1),
            "not a camera matrix",
        ),
    ] {
        let e = RigFile::parse(&edit).unwrap_err();
        assert!(e.contains(want), "{want}: {e}");
    }
    let kalibr = std::fs::read_to_string(fixture("camchain.yaml")).unwrap();
    for (edit, want) in [
        (
            kalibr.replacen("camera_model: pinhole", "camera_model: omni", 1),
            "omni is not supported",
        ),
        (
            kalibr.replacen("distortion_model: radtan", "distortion_model: fov", 1),
            "fov is not supported",
        ),
        (
            kalibr[..kalibr.find("cam1:").unwrap()].to_string(),
            "no cam1",
        ),
    ] {
        let e = RigFile::parse(&edit).unwrap_err();
        assert!(e.contains(want), "{want}: {e}");
    }
    let left = std::fs::read_to_string(fixture("left.yaml")).unwrap();
    let e = RigFile::parse(&left).unwrap_err();
    assert!(e.contains("1 camera_matrix entries, expected 2"), "{e}");
    // Through the files, the error names them.
    let e = RigFile::read(&[fixture("left.yaml")])
        .unwrap_err()
        .to_string();
    assert!(e.contains("left.yaml"), "{e}");
    // Without --rectify an unrectified rig's file says what to do.
    let e = guided_stereo::io::rig::read_rectified(&[fixture("stereo.yml")])
        .unwrap_err()
        .to_string();
    assert!(e.contains("stereo.yml") && e.contains("--rectify"), "{e}");
}

/// The raw Motorcycle pair cropped to 384 x 256 at (180, 120), with an OpenCV YAML for the
/// crop (the principal points moved by the crop), written to `dir`.
fn raw_crop(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let (rl, rr, _) = raw_motorcycle();
    let rig = raw(read(&["stereo.yml"]));
    let (x0, y0, w, h) = (180, 120, 384, 256);
    let (l, r) = (dir.join("raw_left.png"), dir.join("raw_right.png"));
    rl.crop(x0, y0, w, h).unwrap().write_png(&l).unwrap();
    rr.crop(x0, y0, w, h).unwrap().write_png(&r).unwrap();
    let m = |k: [[f64; 3]; 3]| {
        format!(
            "!!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ {}, 0., {}, 0., {}, {}, 0., 0., 1. ]",
            k[0][0],
            k[0][2] - x0 as f64,
            k[1][1],
            k[1][2] - y0 as f64
        )
    };
    let d = |d: Distortion| match d {
        Distortion::Radial(c) => format!(
            "[ {} ]",
            c[..5]
                .iter()
                .map(f64::to_string)
                .collect::<Vec<_>>()
                .join(", ")
        ),
        _ => unreachable!(),
    };
    let list = |v: &[f64]| v.iter().map(f64::to_string).collect::<Vec<_>>().join(", ");
    let yml = format!(
        "%YAML:1.0\n---\nimage_width: {w}\nimage_height: {h}\nK1: {}\nD1: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: {}\nK2: {}\nD2: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n   data: {}\nR: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [ {} ]\nT: !!opencv-matrix\n   rows: 3\n   cols: 1\n   dt: d\n   data: [ {} ]\n",
        m(rig.left.k),
        d(rig.left.distortion),
        m(rig.right.k),
        d(rig.right.distortion),
        list(&rig.rotation.concat()),
        list(&rig.translation)
    );
    let c = dir.join("crop.yml");
    std::fs::write(&c, yml).unwrap();
    (l, r, c)
}

#[test]
fn rectify_and_infer_rectify_agree_and_the_raw_pair_is_warned_about() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r, calib) = raw_crop(dir.path());
    let p = |n: &str| dir.path().join(n).to_str().unwrap().to_string();
    let s = |p: &Path| p.to_str().unwrap().to_string();
    let (ok, out, err) = cli(&[
        "rectify",
        "--left",
        &s(&l),
        "--right",
        &s(&r),
        "--calib",
        &s(&calib),
        "--out-left",
        &p("rl.png"),
        "--out-right",
        &p("rr.png"),
        "--out-calib",
        &p("rect.json"),
        "--json",
    ]);
    assert!(ok, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["rectification"]["source"], "stereoRectify");
    assert_eq!(v["rectification"]["size"], serde_json::json!([384, 256]));
    assert!(
        v["check_before"]["vertical_px"].as_f64().unwrap() >= 1.5,
        "{v}"
    );
    assert!(
        v["check_after"]["vertical_px"].as_f64().unwrap() < MISALIGNED_PX,
        "{v}"
    );
    let lib = stereo_rectify(
        &raw(RigFile::read(std::slice::from_ref(&calib)).unwrap()),
        384,
        256,
        0.0,
    )
    .unwrap();
    assert_close(
        "P2 of rectify --json",
        &matrix(&v["rectification"]["P2"]),
        &lib.right.projection.concat(),
        1e-12,
    );
    let written: Value =
        serde_json::from_str(&std::fs::read_to_string(p("rect.json")).unwrap()).unwrap();
    assert_close(
        "focal_px",
        &[written["focal_px"].as_f64().unwrap()],
        &[lib.left.projection[0][0]],
        1e-12,
    );

    // infer --rectify: the same as infer on rectify's output with its calibration.
    let (ok, out, err) = cli(&[
        "infer",
        "--left",
        &s(&l),
        "--right",
        &s(&r),
        "--calib",
        &s(&calib),
        "--rectify",
        "--pfm",
        &p("a.pfm"),
        "--depth",
        &p("za.pfm"),
        "--json",
    ]);
    assert!(ok, "{err}");
    assert!(!err.contains("does not look rectified"), "{err}");
    let j: Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(j["rectification"]["checked"], true);
    assert_eq!(j["rectification"]["misaligned"], false, "{j}");
    assert_eq!(
        j["rectification"]["applied"]["P1"],
        v["rectification"]["P1"]
    );
    let (ok, _, err) = cli(&[
        "infer",
        "--left",
        &p("rl.png"),
        "--right",
        &p("rr.png"),
        "--calib",
        &p("rect.json"),
        "--pfm",
        &p("b.pfm"),
        "--depth",
        &p("zb.pfm"),
    ]);
    assert!(ok, "{err}");
    // rectify's PNGs hold the rectified images rounded to 8 bits; infer --rectify runs on
    // them unrounded: the same disparity up to that rounding.
    let read = |n: &str| Disparity::read(Path::new(&p(n))).unwrap().data;
    let mean_diff = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs() as f64)
            .sum::<f64>()
            / a.len() as f64
    };
    let d = mean_diff(&read("a.pfm"), &read("b.pfm"));
    assert!(
        d < 0.05,
        "infer --rectify vs rectify + infer: mean |d| {d:.4} px"
    );
    // Depth with the rectified calibration: Z = f B / d on both sides.
    let (za, zb) = (read("za.pfm"), read("zb.pfm"));
    let rel = za
        .iter()
        .zip(&zb)
        .map(|(x, y)| ((x - y) / y).abs() as f64)
        .sum::<f64>()
        / za.len() as f64;
    assert!(rel < 0.01, "depth: mean relative difference {rel:.4}");
    // The raw pair without --rectify: the warning, naming the fix, and the JSON verdict.
    let (ok, out, err) = cli(&[
        "infer",
        "--left",
        &s(&l),
        "--right",
        &s(&r),
        "--pfm",
        &p("c.pfm"),
        "--json",
    ]);
    assert!(ok, "{err}");
    assert!(
        err.contains("does not look rectified") && err.contains("--rectify"),
        "{err}"
    );
    let j: Value = serde_json::from_str(out.lines().last().unwrap()).unwrap();
    assert_eq!(j["rectification"]["misaligned"], true, "{j}");
    // An unrectified rig's file without --rectify is refused with the fix.
    let (ok, _, err) = cli(&[
        "infer",
        "--left",
        &s(&l),
        "--right",
        &s(&r),
        "--calib",
        &s(&calib),
        "--pfm",
        &p("d.pfm"),
    ]);
    assert!(
        !ok && err.contains("crop.yml") && err.contains("--rectify"),
        "{err}"
    );
}
