//! Guidance against the official-code fixtures (`guidance.safetensors`): expansion fields,
//! 1/4 fields, and the guided Motorcycle disparities for `fs` and `gsm`.

use guided_stereo::burn::prelude::*;
use guided_stereo::guidance::{
    cross_expand, hint_only, Downsample, GuidanceConfig, GuidanceMode, SparseHints,
};
use guided_stereo::{evaluate, read_pair, Disparity, StereoModel};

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
        let cfg = GuidanceConfig::new().with_mode(mode);
        let layer = cfg.init(&device).unwrap();
        let disp = model.predict_guided(&l, &r, &hints, &layer, &cfg).unwrap();
        let (max, mean, _) = diff(&disp.data, &read_tensor("guidance.safetensors", name).1);
        let m = evaluate(&disp, &gt, None).unwrap();
        println!(
            "{name}: max |d| {max:.3e} px, mean {mean:.3e} px, EPE {:.6} (official {epe:.6})",
            m.epe
        );
        assert!(
            max <= 5e-3 || (m.epe - epe).abs() <= 1e-3,
            "{name}: max {max}, EPE {}",
            m.epe
        );
        assert!(
            (m.epe - epe).abs() <= 1e-3,
            "{name}: EPE {} vs {epe}",
            m.epe
        );
    }
}
