//! Tiled inference (`StereoModel::tiling`): strips of rows against the whole image on a crop
//! of the real Motorcycle pair, unguided and guided.

use guided_stereo::burn::prelude::*;
use guided_stereo::guidance::{GuidanceConfig, GuidanceMode, SparseHints};
use guided_stereo::{
    evaluate, read_pair, Disparity, PsmNetConfig, StereoModel, Tiling, WeightsSource,
};

use crate::common::{data, diff};

/// (mean |a - b|, fraction of pixels differing by more than 3 px).
fn spread(a: &Disparity, b: &Disparity) -> (f32, f32) {
    let (_, mean, _) = diff(&a.data, &b.data);
    let far = a
        .data
        .iter()
        .zip(&b.data)
        .filter(|(x, y)| (*x - *y).abs() > 3.0);
    (mean, far.count() as f32 / a.data.len() as f32)
}

#[test]
fn strips_of_rows_give_nearly_the_whole_image_result() {
    let device = Device::flex();
    let mut model = StereoModel::kitti2015(&device).unwrap();
    let (l, r) = read_pair(&data("motorcycle/left.png"), &data("motorcycle/right.png")).unwrap();
    let gt = Disparity::read(&data("motorcycle/disp_gt.png")).unwrap();
    // 256 x 320 in strips of 128 rows, each widened to the network's 256-row minimum.
    let (x, y, w, h) = (250, 90, 256, 320);
    let (l, r, gt) = (
        l.crop(x, y, w, h).unwrap(),
        r.crop(x, y, w, h).unwrap(),
        gt.crop(x, y, w, h).unwrap(),
    );
    let whole = model.predict(&l, &r).unwrap();
    model.tiling = Some(Tiling {
        rows: 128,
        overlap: 32,
    });
    let tiled = model.predict(&l, &r).unwrap();
    assert_eq!((tiled.width, tiled.height), (w, h));
    // With the confidence, strip by strip: the same disparity, a confidence per pixel.
    let confident = model.predict_confident(&l, &r, None).unwrap();
    assert_eq!(confident.disparity, tiled);
    assert_eq!(confident.confidence.data.len(), w * h);
    let (mean, far) = spread(&tiled, &whole);
    let (mw, mt) = (
        evaluate(&whole, &gt, None).unwrap(),
        evaluate(&tiled, &gt, None).unwrap(),
    );
    println!(
        "tiled vs whole: mean |d| {mean:.3} px, {:.2} % > 3 px; bad-3 {:.2} % vs {:.2} %",
        100.0 * far,
        100.0 * mt.bad3,
        100.0 * mw.bad3
    );
    assert!(mean < 0.6 && far < 0.05, "mean {mean}, far {far}");
    assert!(
        (mt.bad3 - mw.bad3).abs() < 0.02,
        "{} vs {}",
        mt.bad3,
        mw.bad3
    );

    // One strip covers the image: the whole-image result, exactly, the confidence too.
    model.tiling = Some(Tiling {
        rows: 320,
        overlap: 0,
    });
    assert_eq!(model.predict(&l, &r).unwrap(), whole);
    let one_strip = model.predict_confident(&l, &r, None).unwrap();
    model.tiling = None;
    let unstripped = model.predict_confident(&l, &r, None).unwrap();
    assert_eq!(unstripped.disparity, whole, "same disparity as predict");
    assert_eq!(one_strip, unstripped);
    // The strips' confidence is the whole image's away from the strip borders' influence.
    let (_, mean_c, _) = diff(&confident.confidence.data, &unstripped.confidence.data);
    assert!(mean_c < 0.1, "mean |confidence difference| {mean_c}");

    // Guided (the bundled f^s checkpoint, trained with guidance): the hints of each strip
    // are cropped with it.
    let mut guided =
        StereoModel::load(&PsmNetConfig::new(), WeightsSource::GuidedFs, &device).unwrap();
    let hints = SparseHints::sample_from_gt(&gt, 0.05, 3).unwrap();
    let guidance = guided
        .guidance(GuidanceConfig::new().with_mode(GuidanceMode::Fs))
        .unwrap();
    let whole_g = guided.predict_guided(&l, &r, &hints, &guidance).unwrap();
    guided.tiling = Some(Tiling {
        rows: 128,
        overlap: 32,
    });
    let tiled_g = guided.predict_guided(&l, &r, &hints, &guidance).unwrap();
    let (mean, far) = spread(&tiled_g, &whole_g);
    let (ew, et) = (
        evaluate(&whole_g, &gt, None).unwrap(),
        evaluate(&tiled_g, &gt, None).unwrap(),
    );
    println!(
        "guided tiled vs whole: mean |d| {mean:.3} px, {:.2} % > 3 px; EPE {:.3} vs {:.3}",
        100.0 * far,
        et.epe,
        ew.epe
    );
    assert!(mean < 0.6 && far < 0.05, "guided: mean {mean}, far {far}");
    assert!(
        et.epe < mt.epe,
        "guidance helps in strips too: {} vs {}",
        et.epe,
        mt.epe
    );

    // Bad tiling parameters are errors, not panics.
    model.tiling = Some(Tiling {
        rows: 0,
        overlap: 8,
    });
    let e = model.predict(&l, &r).unwrap_err().to_string();
    assert!(e.contains("--tile-rows"), "{e}");
}
