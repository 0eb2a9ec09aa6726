//! Chooses the confidence measure (`inference::confidence::DEFAULT_MEASURE`) on generated scenes
//! only (the data policy keeps real scenes out of tuning): for each scene the official KITTI
//! model runs once, its final cost is kept, and the confidence is computed by each measure
//! (softmax mass within r px of the estimate for several r, the peak probability, the
//! entropy) from that cost, through the same kernel as inference. Reported per measure, averaged over the scenes: the EPE of the most confident
//! half over the EPE of all pixels, and the area under the sparsification curve above the
//! oracle's (lower is better for both).
//!
//!     cargo run --release --example confidence_measure -- [SCENES] [--weak-texture P] [--json]

use guided_stereo::burn::prelude::*;
use guided_stereo::data::synthetic::{generate, SyntheticConfig};
use guided_stereo::eval::sparsification;
use guided_stereo::inference::{crop_values, image_tensor};
use guided_stereo::io::confidence::Confidence;
use guided_stereo::io::image::Padding;
use guided_stereo::net::regression::{regress_confidence, ConfidenceMeasure};
use guided_stereo::{Disparity, StereoModel};

const MEASURES: [(&str, ConfidenceMeasure); 9] = [
    ("mass r=0.5", ConfidenceMeasure::Mass { radius: 0.5 }),
    ("mass r=1", ConfidenceMeasure::Mass { radius: 1.0 }),
    ("mass r=2", ConfidenceMeasure::Mass { radius: 2.0 }),
    ("mass r=3", ConfidenceMeasure::Mass { radius: 3.0 }),
    ("mass r=4", ConfidenceMeasure::Mass { radius: 4.0 }),
    ("mass r=6", ConfidenceMeasure::Mass { radius: 6.0 }),
    ("mass r=8", ConfidenceMeasure::Mass { radius: 8.0 }),
    ("peak", ConfidenceMeasure::Peak),
    ("entropy", ConfidenceMeasure::Entropy),
];

fn main() -> guided_stereo::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let json = args.iter().any(|a| a == "--json");
    let scenes: u64 = args.iter().find_map(|a| a.parse().ok()).unwrap_or(8);
    let weak = args
        .iter()
        .position(|a| a == "--weak-texture")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.5);
    guided_stereo::device::configure_cpu_threads();
    let device = Device::flex();
    let model = StereoModel::kitti2015(&device)?;
    let cfg = SyntheticConfig {
        weak_texture: weak,
        slant: 0.0,
        ..SyntheticConfig::default()
    };
    // [radius][scene] -> (half ratio, auc - oracle auc)
    let mut scores = vec![Vec::new(); MEASURES.len()];
    let mut epe = Vec::new();
    for seed in 0..scenes {
        // Seeds far from the training scenes' (0.. in configs/*.toml).
        let pair = generate(&cfg, 1_000_000 + seed);
        let (h, w) = (pair.left.height, pair.left.width);
        let pad = Padding::to_multiple(h, w, 16);
        let l = image_tensor(&pair.left, pad, &device);
        let r = image_tensor(&pair.right, pad, &device);
        let (fl, fr) = model.net.features(l, r);
        let cost = model
            .net
            .aggregate(model.net.cost_volume(fl, fr), false)
            .pop()
            .expect("one head");
        let dims = cost.dims();
        let values: Vec<f32> = cost.into_data().convert::<f32>().try_to_vec().expect("f32");
        let (hp, wp) = (h + pad.top, w + pad.right);
        for (k, &(_, measure)) in MEASURES.iter().enumerate() {
            let (d, c) = regress_confidence(
                &values,
                dims,
                [hp, wp],
                model.net.full_band(),
                model.net.align_corners,
                None,
                measure,
            );
            let disp = Disparity::new(w, h, crop_values(&d, wp, pad, h, w))?;
            let conf = Confidence::new(w, h, crop_values(&c, wp, pad, h, w))?;
            let s = sparsification(&disp, &conf, &pair.disparity, 20)?;
            if k == 0 {
                epe.push(s.epe[19]);
            }
            scores[k].push((s.half_ratio, s.auc - s.oracle_auc));
        }
        eprintln!("scene {seed}: EPE {:.3}", epe.last().unwrap());
    }
    let mean =
        |v: &[(f64, f64)], f: fn(&(f64, f64)) -> f64| v.iter().map(f).sum::<f64>() / v.len() as f64;
    let rows: Vec<_> = MEASURES
        .iter()
        .zip(&scores)
        .map(|((name, _), s)| (*name, mean(s, |p| p.0), mean(s, |p| p.1)))
        .collect();
    if json {
        let rows: Vec<_> = rows
            .iter()
            .map(|(r, h, a)| serde_json::json!({"measure": r, "half_ratio": h, "auc_above_oracle": a}))
            .collect();
        println!(
            "{}",
            serde_json::json!({"scenes": scenes, "weak_texture": weak, "seeds_from": 1_000_000,
                               "epe": epe, "measures": rows})
        );
    } else {
        println!("measure | half EPE / all EPE | AUC above oracle");
        for (r, h, a) in rows {
            println!("{r} | {h:.3} | {a:.3}");
        }
    }
    Ok(())
}
