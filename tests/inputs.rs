//! Bad input: clear errors that name the file and the problem, never a panic; through the
//! library and through the CLI (exit code != 0, message on stderr).

use std::path::Path;
use std::process::Command;

use guided_stereo::burn::prelude::*;
use guided_stereo::{read_pair, read_rgb, Disparity, PsmNetConfig, RgbImage, StereoModel};

use crate::common::data;

fn cli(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_guided-stereo"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Writes an RGB8 PNG of `w x h` with a simple pattern.
fn write_png(path: &Path, w: u32, h: u32) {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x % 251) as u8, (y % 241) as u8, 7])
    });
    img.save(path).unwrap();
}

#[test]
fn mismatched_pair_sizes() {
    let (l, r) = (data("motorcycle/left.png"), data("oakd_desk/right.png"));
    let e = read_pair(&l, &r).unwrap_err().to_string();
    assert!(
        e.contains("oakd_desk/right.png") && e.contains("640x480") && e.contains("741x500"),
        "{e}"
    );
    let (code, _, err) = cli(&[
        "infer",
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--out",
        "/tmp/never.png",
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("differs from the left image"), "{err}");
    assert!(!err.contains("panicked"), "{err}");
}

#[test]
fn unreadable_and_unsupported_files() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope.png");
    let e = read_rgb(&missing).unwrap_err().to_string();
    assert!(e.contains("nope.png"), "{e}");
    let text = dir.path().join("notes.png");
    std::fs::write(&text, "not an image").unwrap();
    let e = read_rgb(&text).unwrap_err().to_string();
    assert!(e.contains("notes.png") && e.contains("not an image"), "{e}");
    let broken = dir.path().join("broken.png");
    let png = std::fs::read(data("motorcycle/left.png")).unwrap();
    std::fs::write(&broken, &png[..png.len() / 3]).unwrap();
    let e = read_rgb(&broken).unwrap_err().to_string();
    assert!(
        e.contains("broken.png") && e.contains("cannot decode"),
        "{e}"
    );
    let (code, _, err) = cli(&[
        "eval",
        "--left",
        s(&text),
        "--right",
        s(&text),
        "--gt",
        s(&text),
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("notes.png"), "{err}");
}

#[test]
fn grey_and_16_bit_images_are_read_as_rgb() {
    // The OAK-D pair is 8-bit grey: three equal channels.
    let g = read_rgb(&data("oakd_desk/left.png")).unwrap();
    assert_eq!((g.width, g.height), (640, 480));
    assert!(g.data.chunks(3).all(|p| p[0] == p[1] && p[1] == p[2]));
    assert!(g.data.iter().any(|&v| v > 0.1));
    // A 16-bit copy (v * 257) of an 8-bit image reads as the same values.
    let rgb8 = image::open(data("motorcycle/left.png"))
        .unwrap()
        .into_rgb8();
    let crop8 = image::imageops::crop_imm(&rgb8, 0, 0, 64, 32).to_image();
    let crop16 = image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(64, 32, |x, y| {
        let p = crop8.get_pixel(x, y);
        image::Rgb([p[0] as u16 * 257, p[1] as u16 * 257, p[2] as u16 * 257])
    });
    let dir = tempfile::tempdir().unwrap();
    let (p8, p16) = (dir.path().join("a8.png"), dir.path().join("a16.png"));
    crop8.save(&p8).unwrap();
    crop16.save(&p16).unwrap();
    let (a, b) = (read_rgb(&p8).unwrap(), read_rgb(&p16).unwrap());
    let max = a
        .data
        .iter()
        .zip(&b.data)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(max < 1e-6, "8-bit vs 16-bit: {max}");
}

#[test]
fn images_too_small_for_the_network() {
    let device = Device::flex();
    let model = StereoModel::kitti2015(&device).unwrap();
    let img = RgbImage::from_rgb8(200, 120, &vec![100u8; 200 * 120 * 3]).unwrap();
    let e = model.predict(&img, &img).unwrap_err().to_string();
    assert!(
        e.contains("200x120 is too small") && e.contains("256x256"),
        "{e}"
    );
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("small.png");
    write_png(&p, 200, 120);
    let (code, _, err) = cli(&[
        "infer",
        "--left",
        s(&p),
        "--right",
        s(&p),
        "--out",
        s(&dir.path().join("o.png")),
    ]);
    assert_ne!(code, 0);
    assert!(err.contains("too small"), "{err}");
    assert!(!dir.path().join("o.png").exists());
}

#[test]
fn ground_truth_of_another_size_or_format() {
    let dir = tempfile::tempdir().unwrap();
    let gt = dir.path().join("gt.pfm");
    Disparity::new(4, 3, vec![1.0; 12])
        .unwrap()
        .write_pfm(&gt)
        .unwrap();
    let (l, r) = (data("motorcycle/left.png"), data("motorcycle/right.png"));
    let (code, _, err) = cli(&[
        "eval",
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--gt",
        s(&gt),
        "--json",
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("gt.pfm") && err.contains("4x3") && err.contains("741x500"),
        "{err}"
    );
    // An 8-bit PNG is not a disparity map.
    let e = Disparity::read(&l).unwrap_err().to_string();
    assert!(e.contains("left.png") && e.contains("16-bit"), "{e}");
}

#[test]
fn max_disp_must_be_a_multiple_of_four() {
    let e = PsmNetConfig::new()
        .with_max_disp(190)
        .init(&Device::flex())
        .unwrap_err()
        .to_string();
    assert!(e.contains("max_disp") && e.contains("190"), "{e}");
    let (l, r) = (data("motorcycle/left.png"), data("motorcycle/right.png"));
    let (code, _, err) = cli(&[
        "infer",
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--out",
        "/tmp/x.png",
        "--max-disp",
        "190",
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("max_disp") && err.contains("multiple of 4"),
        "{err}"
    );
}

#[test]
fn unknown_device_and_missing_backend() {
    let (code, _, err) = cli(&["bench", "--device", "tpu"]);
    assert_ne!(code, 0);
    assert!(err.contains("tpu"), "{err}");
    if !cfg!(feature = "wgpu") {
        let (code, _, err) = cli(&["bench", "--device", "wgpu", "--size", "256x256"]);
        assert_ne!(code, 0);
        assert!(err.contains("--features wgpu"), "{err}");
    }
}

#[test]
fn infer_over_a_directory_writes_one_output_per_pair() {
    let dir = tempfile::tempdir().unwrap();
    let (ld, rd, od) = (
        dir.path().join("l"),
        dir.path().join("r"),
        dir.path().join("out"),
    );
    std::fs::create_dir_all(&ld).unwrap();
    std::fs::create_dir_all(&rd).unwrap();
    let left = image::open(data("motorcycle/left.png"))
        .unwrap()
        .into_rgb8();
    let right = image::open(data("motorcycle/right.png"))
        .unwrap()
        .into_rgb8();
    for (i, x) in [(0u32, 0u32), (1, 160)] {
        image::imageops::crop_imm(&left, x, 0, 256, 256)
            .to_image()
            .save(ld.join(format!("p{i}.png")))
            .unwrap();
        image::imageops::crop_imm(&right, x, 0, 256, 256)
            .to_image()
            .save(rd.join(format!("p{i}.png")))
            .unwrap();
    }
    let (code, out, err) = cli(&[
        "infer",
        "--left",
        s(&ld),
        "--right",
        s(&rd),
        "--out",
        s(&od),
        "--max-disp",
        "64",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(out.lines().count(), 2, "{out}");
    for i in 0..2 {
        let d = Disparity::read(&od.join(format!("p{i}.png"))).unwrap();
        assert_eq!((d.width, d.height), (256, 256));
    }
}

#[test]
fn expand_command_and_bad_hints() {
    let dir = tempfile::tempdir().unwrap();
    let left = data("motorcycle/left.png");
    let hints = crate::common::fixture("hints_p05.png");
    let out = dir.path().join("e.png");
    let color = dir.path().join("c.png");
    let (code, stdout, err) = cli(&[
        "expand",
        "--left",
        s(&left),
        "--hints",
        s(&hints),
        "--out",
        s(&out),
        "--color",
        s(&color),
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["hints"], 17164);
    assert_eq!(v["region_px"], 291345);
    let e = Disparity::read(&out).unwrap();
    assert_eq!((e.width, e.height), (741, 500));
    assert!(color.is_file());

    // A reader that closed the pipe (`... --json | head -c 0`) ends the command quietly
    // (SIGPIPE), not with a panic on the failed write.
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_guided-stereo"))
        .args(["expand", "--left", s(&left), "--hints", s(&hints)])
        .args(["--out", s(&out), "--json"])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    drop(child.stdout.take());
    let closed = child.wait_with_output().unwrap();
    let err = String::from_utf8_lossy(&closed.stderr);
    assert!(!err.contains("panicked"), "{err}");
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        // SIGPIPE, or (if the line reached the pipe before it closed) a normal exit.
        let quiet = closed.status.signal() == Some(SIGPIPE) || closed.status.success();
        assert!(quiet, "{:?}", closed.status);
    }

    // Hints of another size, and hints beyond max_disp, are errors naming the file.
    let small = dir.path().join("small_hints.png");
    let mut h = guided_stereo::guidance::SparseHints::empty(20, 10);
    h.data[3] = 5.0;
    h.write_png(&small).unwrap();
    let (code, _, err) = cli(&[
        "expand",
        "--left",
        s(&left),
        "--hints",
        s(&small),
        "--out",
        s(&out),
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("small_hints.png") && err.contains("20x10"),
        "{err}"
    );
    let far = dir.path().join("far_hints.png");
    let mut h = guided_stereo::guidance::SparseHints::empty(741, 500);
    h.data[741 * 2 + 5] = 230.0;
    h.write_png(&far).unwrap();
    let r = data("motorcycle/right.png");
    let (code, _, err) = cli(&[
        "infer",
        "--left",
        s(&left),
        "--right",
        s(&r),
        "--hints",
        s(&far),
        "--out",
        s(&out),
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("far_hints.png") && err.contains("(5, 2)") && err.contains("230"),
        "{err}"
    );
}

/// The README's first command: the bundled pair through the bundled weights, scored.
#[test]
fn demo_runs_on_the_embedded_pair_and_reports_the_official_score() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demo");
    let (code, stdout, err) = cli(&["demo", "--out-dir", s(&out), "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    for key in ["epe", "bad1", "bad2", "bad3", "d1", "valid_px", "seconds"] {
        assert!(v.get(key).is_some(), "no {key} in {v}");
    }
    // The official code's EPE and D1 on this pair, and its disparity pixel by pixel (the
    // float map the demo writes; this is the parity test of the whole pair: padding top 12 /
    // right 11, crop back).
    assert!(
        (v["epe"].as_f64().unwrap() - 1.7992630509968426).abs() < 1e-3,
        "{v}"
    );
    assert!(
        (v["d1"].as_f64().unwrap() - 0.08440196461136003).abs() < 1e-3,
        "{v}"
    );
    assert_eq!(v["valid_px"], 343274);
    let full = Disparity::read(&out.join("motorcycle_disparity.pfm")).unwrap();
    assert_eq!((full.width, full.height), (741, 500));
    let (max, mean, _) = crate::common::diff(
        &full.data,
        &crate::common::read_tensor("full.safetensors", "disp_ac_true").1,
    );
    println!("full disparity against the official code: max |d| {max:.3e} px, mean {mean:.3e} px");
    assert!(max <= 5e-3 && mean <= 1e-4, "max {max}, mean {mean}");
    assert!(out.join("motorcycle_disparity_color.png").is_file());
    let d = Disparity::read(&out.join("motorcycle_disparity.png")).unwrap();
    assert_eq!((d.width, d.height), (741, 500));
    // Second half: the guided model (`--weights guided`) with 5 % hints, beside the same
    // network unguided and beside pasting the expanded hints (measured 1.3295, 0.5364, 0.3598;
    // bad-3 6.91, 2.10, 1.69 %, the README's figures).
    let g = &v["guided"];
    assert_eq!(g["hints"], 17164, "{g}");
    assert_eq!(
        g["guidance"]["prior_logit"], 40.0,
        "recommended guidance used: {g}"
    );
    let epe = |k: &str| g[k]["epe"].as_f64().unwrap();
    assert!((epe("unguided") - 1.3295).abs() < 2e-3, "{g}");
    assert!((epe("paste") - 0.5364).abs() < 2e-3, "{g}");
    assert!((epe("guided") - 0.3598).abs() < 2e-3, "{g}");
    let bad3 = |k: &str| g[k]["bad3"].as_f64().unwrap();
    for (k, want) in [("unguided", 0.0691), ("paste", 0.0210), ("guided", 0.0169)] {
        assert!((bad3(k) - want).abs() < 5e-4, "{k} bad-3: {g}");
    }
    for name in ["unguided", "paste", "guided"] {
        assert!(out.join(format!("motorcycle_{name}_color.png")).is_file());
        assert!(out.join(format!("motorcycle_{name}.png")).is_file());
    }
}

#[test]
fn eval_modes_patterns_and_noise_are_checked() {
    let (l, r, gt) = (
        data("motorcycle/left.png"),
        data("motorcycle/right.png"),
        data("motorcycle/disp_gt.png"),
    );
    let base = ["eval", "--left", s(&l), "--right", s(&r), "--gt", s(&gt)];
    let run = |extra: &[&str]| {
        let args: Vec<&str> = base.iter().chain(extra).copied().collect();
        cli(&args)
    };
    let (code, _, err) = run(&["--hint-density", "0.05", "--modes", "pasta"]);
    assert_ne!(code, 0);
    assert!(err.contains("pasta") && err.contains("paste"), "{err}");
    let (code, _, err) = run(&["--hint-density", "0.05", "--hint-pattern", "lidar:0"]);
    assert_ne!(code, 0);
    assert!(err.contains("lidar:0"), "{err}");
    let (code, _, err) = run(&["--hint-density", "0.05", "--hint-outliers", "1.5"]);
    assert_eq!(code, 1);
    assert!(err.contains("outliers") && err.contains("1.5"), "{err}");
    let (code, _, err) = run(&[
        "--hint-density",
        "0.05",
        "--weights",
        "guided",
        "--prior-temp",
        "0",
    ]);
    assert_eq!(code, 1);
    assert!(err.contains("prior_temp"), "{err}");
    // Hint regions: a bad one is named, one without hints refused, one kept in the JSON
    // with every row scored inside and outside it (`complete` alone: no network pass).
    let (code, _, err) = run(&["--hint-density", "0.05", "--hint-region", "rows:0.6:0.4"]);
    assert_ne!(code, 0);
    assert!(
        err.contains("rows:0.6:0.4") && err.contains("FROM < TO"),
        "{err}"
    );
    let (code, _, err) = run(&["--hint-region", "rows:0.4:1"]);
    assert_eq!(code, 1);
    assert!(err.contains("--hint-region"), "{err}");
    let (code, out, err) = run(&[
        "--hint-density",
        "0.05",
        "--hint-region",
        "rows:0.4:1",
        "--modes",
        "complete",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["region"], "rows:0.4:1", "{v}");
    let rec = &v["records"][0];
    assert_eq!(rec["mode"], "complete");
    let px = |k: &str| rec[k]["valid_px"].as_u64().unwrap();
    assert_eq!(px("covered") + px("uncovered"), px("all"), "{rec}");
    // 5 % of the valid pixels, kept only in the lower 60 % of the rows.
    let hints = v["hints"].as_u64().unwrap() as f64;
    let valid = px("all") as f64;
    assert!(
        hints > 0.02 * valid && hints < 0.045 * valid,
        "{hints} of {valid}"
    );
    assert_eq!(rec["epe_vs_best_simple"], 1.0);
    // Dropouts of whole areas: the discs' pixels are the uncovered ones, and hold no hint.
    let (code, out, err) = run(&[
        "--hint-density",
        "0.05",
        "--hint-region",
        "holes:6:0.15:2",
        "--modes",
        "complete",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["region"], "holes:6:0.15:2", "{v}");
    let rec = &v["records"][0];
    let px = |k: &str| rec[k]["valid_px"].as_u64().unwrap();
    assert_eq!(px("covered") + px("uncovered"), px("all"), "{rec}");
    let dropped = px("uncovered") as f64 / px("all") as f64;
    assert!(dropped > 0.02 && dropped < 0.5, "{dropped}");
    let hints = v["hints"].as_u64().unwrap() as f64;
    let (lo, hi) = (0.05 * px("covered") as f64, 0.05 * px("all") as f64);
    assert!(
        hints > 0.7 * lo && hints < hi,
        "{hints} hints, {lo}..{hi} expected"
    );
    let (code, _, err) = run(&["--hint-density", "0.05", "--hint-region", "holes:0:0.1"]);
    assert_ne!(code, 0);
    assert!(
        err.contains("holes:0:0.1") && err.contains("COUNT"),
        "{err}"
    );
    // A declared sensor area is parsed alike, and a bad one named.
    let (code, _, err) = run(&["--hint-density", "0.05", "--guided-area", "rows:1:0"]);
    assert_ne!(code, 0);
    assert!(
        err.contains("--guided-area") && err.contains("FROM < TO"),
        "{err}"
    );
}

/// The fault cases of issue 17 that are about one file or one flag: each an error that names
/// it (or, for depth beyond the 16-bit range, a documented and reported choice).
#[test]
fn hint_files_outputs_and_depth_range_are_named() {
    use guided_stereo::data::{DatasetConfig, PairPaths};
    use guided_stereo::guidance::SparseHints;
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = (dir.path().join("l.png"), dir.path().join("r.png"));
    write_png(&l, 96, 64);
    write_png(&r, 96, 64);
    let mut small = SparseHints::empty(40, 30);
    small.data[5] = 7.0;
    let small_path = dir.path().join("hints_small.png");
    small.write_png(&small_path).unwrap();

    // infer --hints of another size: the message names the hint file.
    let (code, _, err) = cli(&[
        "infer",
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--hints",
        s(&small_path),
        "--out",
        s(&dir.path().join("d.png")),
    ]);
    assert_eq!(code, 1);
    assert!(
        err.contains("hints_small.png") && err.contains("40x30"),
        "{err}"
    );

    // Two outputs on one file: an error before the network runs, nothing written.
    let same = dir.path().join("same.png");
    let (code, _, err) = cli(&[
        "infer",
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--out",
        s(&same),
        "--color",
        s(&same),
    ]);
    assert_eq!(code, 1);
    assert!(
        err.contains("--out") && err.contains("--color") && err.contains("same.png"),
        "{err}"
    );
    assert!(!same.exists());

    // A dataset whose hint file differs in size from its images: named at load, no panic.
    let pairs = DatasetConfig::Pairs {
        pairs: vec![PairPaths {
            left: l.clone(),
            right: r.clone(),
            gt: None,
            hints: Some(small_path.clone()),
        }],
    };
    let e = pairs.open().unwrap().get(0).unwrap_err().to_string();
    assert!(
        e.contains("hints_small.png") && e.contains("40x30") && e.contains("96x64"),
        "{e}"
    );

    // A dataset hint beyond max_disp stops training with the sample and the pixel named.
    let mut far = SparseHints::empty(96, 64);
    far.data[2 * 96 + 3] = 30.0;
    let far_path = dir.path().join("hints_far.png");
    far.write_png(&far_path).unwrap();
    let toml = format!(
        r#"
name = "faults"
steps = 1
[model]
max_disp = 16
spp_pools = [8, 4, 2, 1]
init = "random"
[guidance]
mode = "fs"
[data]
train = {{ kind = "pairs", pairs = [ {{ left = "{}", right = "{}", hints = "{}" }} ] }}
val_fraction = 0.0
crop = [64, 96]
[loss]
kind = "self_supervised"
[checkpoint]
validate_every = 0
"#,
        s(&l),
        s(&r),
        s(&far_path)
    );
    let cfg =
        guided_stereo::train::TrainConfig::from_toml(&toml, Path::new("faults.toml")).unwrap();
    // The crop is the whole image: the far hint is always in it.
    let t = guided_stereo::train::Trainer::new(cfg, &dir.path().join("run"), false).unwrap();
    let e = t.gradients().unwrap_err().to_string();
    assert!(e.contains("hints_far.png") && e.contains("30"), "{e}");

    // Supervised training on a sample without ground truth: that sample is named.
    let toml = toml
        .replace("hints = \"", "unused = \"")
        .replace("kind = \"self_supervised\"", "kind = \"supervised\"");
    let toml = toml.replace(&format!(", unused = \"{}\"", s(&far_path)), "");
    let cfg =
        guided_stereo::train::TrainConfig::from_toml(&toml, Path::new("faults.toml")).unwrap();
    let t = guided_stereo::train::Trainer::new(cfg, &dir.path().join("sup"), false).unwrap();
    let e = t.gradients().unwrap_err().to_string();
    assert!(e.contains("every sample") && e.contains("l.png"), "{e}");
}

#[test]
fn depth_beyond_the_16_bit_range_is_written_as_no_value_and_reported() {
    let dir = tempfile::tempdir().unwrap();
    let (l, r) = (
        crate::common::fixture("left.png"),
        crate::common::fixture("right.png"),
    );
    let depth = dir.path().join("z.png");
    // f B = 1e5 m px: every depth is beyond 65.535 m (mm at --depth-scale 1000).
    let (code, _, err) = cli(&[
        "infer",
        "--left",
        s(&l),
        "--right",
        s(&r),
        "--depth",
        s(&depth),
        "--focal",
        "1e5",
        "--baseline",
        "1",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("written as 0 = no value") && err.contains("z.png"),
        "{err}"
    );
    let z = Disparity::read(&depth).unwrap();
    assert!(
        z.data.iter().all(|v| !Disparity::is_valid(*v)),
        "no saturated 65535 values"
    );
}

/// Memory is planned before the forward (issue 17): an image that would not fit runs in
/// strips that do, and one that fits in no strip stops with what it needs and what fits.
#[test]
fn inputs_too_large_for_the_memory_run_in_strips_or_stop_with_a_plan() {
    let run = |mib: &str, extra: &[&str]| {
        let out = Command::new(env!("CARGO_BIN_EXE_guided-stereo"))
            .env("GUIDED_STEREO_MEMORY_MIB", mib)
            .args([
                "infer",
                "--left",
                s(&data("motorcycle/left.png")),
                "--right",
                s(&data("motorcycle/right.png")),
                "--json",
            ])
            .args(extra)
            .output()
            .unwrap();
        (
            out.status.code().unwrap_or(-1),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let dir = tempfile::tempdir().unwrap();
    let pfm = dir.path().join("d.pfm");
    let (code, _, err) = run("600", &["--pfm", s(&pfm)]);
    assert_eq!(code, 1);
    assert!(!pfm.exists());
    assert!(
        err.contains("741x500") && err.contains("600 MiB") && err.contains("--max-disp 80"),
        "{err}"
    );
    let (code, stdout, err) = run("1200", &["--pfm", s(&pfm)]);
    assert_eq!(code, 0, "{err}");
    assert!(err.contains("strips of 144 rows"), "{err}");
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["tile_rows"], 144);
    // The plan kept the peak within the 80 % of 1200 MiB it planned for.
    assert!(v["peak_rss_mib"].as_f64().unwrap() < 960.0, "{v}");
    let d = Disparity::read(&pfm).unwrap();
    assert_eq!((d.width, d.height), (741, 500));
}

#[test]
fn the_instruction_set_cap_is_checked_and_reported() {
    let run = |isa: &str| {
        let out = Command::new(env!("CARGO_BIN_EXE_guided-stereo"))
            .env(guided_stereo::ISA_VAR, isa)
            .args([
                "bench",
                "--no-forward",
                "--gemm",
                "64",
                "--runs",
                "1",
                "--json",
            ])
            .output()
            .unwrap();
        (
            out.status.success(),
            String::from_utf8_lossy(&out.stdout).into_owned(),
            String::from_utf8_lossy(&out.stderr).into_owned(),
        )
    };
    let (ok, _, e) = run("sse9");
    assert!(
        !ok && e.contains("GUIDED_STEREO_ISA")
            && e.contains("amx, avx512bf16, avx512, avx2 or portable"),
        "{e}"
    );
    // Every set this CPU has can be forced, and the results say which ran.
    for isa in [
        guided_stereo::Isa::Portable,
        guided_stereo::Isa::Avx2,
        guided_stereo::Isa::Avx512,
        guided_stereo::Isa::Avx512Bf16,
        guided_stereo::Isa::Amx,
    ] {
        let (ok, stdout, e) = run(isa.name());
        if isa.within(guided_stereo::Isa::detect()) {
            assert!(ok, "{e}");
            let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
            assert_eq!(v["isa"], isa.name(), "{v}");
        } else {
            assert!(!ok && e.contains("this CPU has only"), "{e}");
        }
    }
}

/// SIGPIPE's number (13 on every Unix the tests run on).
#[cfg(unix)]
const SIGPIPE: i32 = 13;
