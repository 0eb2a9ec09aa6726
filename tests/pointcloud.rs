//! Point clouds through the CLI: `infer --calib FILE --ply`, read back with a PLY crate and
//! compared with the points computed by hand from the written disparity.

use std::process::Command;

use guided_stereo::{read_rgb, Disparity, RgbImage};
use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{DefaultElement, Property};

use crate::common::data;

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
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let disp = Disparity::read(&pfm).unwrap();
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
    for (v, (xyz, c)) in vertices.iter().zip(&want) {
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
