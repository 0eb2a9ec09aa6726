//! Parity with the official PyTorch PSMNet and the official KITTI 2015 weights (issue 2's
//! acceptance test). Fixtures: `tests/fixtures/psmnet_kitti2015/` (see its README).

use guided_stereo::burn::prelude::*;
use guided_stereo::inference::image_tensor;
use guided_stereo::io::image::Padding;
use guided_stereo::train::loss::supervised_loss;
use guided_stereo::{read_pair, PsmNet, PsmNetConfig, StereoModel, WeightsSource};

use crate::common::{diff, fixture, fixture_tensor, read_tensor, values};

fn model(align_corners: bool, device: &Device) -> PsmNet {
    StereoModel::load(
        &PsmNetConfig::new().with_align_corners(align_corners),
        WeightsSource::Kitti2015,
        device,
    )
    .unwrap()
    .net
}

/// Our preprocessing of the crop PNGs equals the fixture's normalised input.
#[test]
fn preprocessing_matches_official() {
    let device = Device::flex();
    let (l, _) = read_pair(&fixture("left.png"), &fixture("right.png")).unwrap();
    let ours = values(image_tensor(&l, Padding { top: 0, right: 0 }, &device));
    let (_, official) = read_tensor("crop.safetensors", "left");
    let (max, _, _) = diff(&ours, &official);
    assert!(max < 1e-6, "normalised input differs by {max}");
}

/// Crop 256x512: features and cost before upsampling to 1e-4 relative; the final disparity
/// to max |d| <= 5e-3 px and mean <= 1e-4 px, for both align_corners settings.
#[test]
fn crop_features_cost_and_disparity() {
    let device = Device::flex();
    let left: Tensor<4> = fixture_tensor("crop.safetensors", "left", &device);
    let right: Tensor<4> = fixture_tensor("crop.safetensors", "right", &device);
    let net = model(true, &device);

    let (fl, fr) = net.features(left.clone(), right.clone());
    let (max, _, range) = diff(
        &values(fl.clone()),
        &read_tensor("crop.safetensors", "feat_left").1,
    );
    println!(
        "feat_left: max |d| {max:.3e}, range {range:.2}, rel {:.3e}",
        max / range
    );
    assert!(max / range <= 1e-4, "features: max {max} of range {range}");
    // At inference `features` takes both images as one batch: the same bits as one image
    // at a time (the official code's two calls, which training keeps).
    let alone = values(net.feature_extraction.forward(right.clone()));
    let batched = values(fr.clone());
    assert_eq!(alone.len(), batched.len());
    let differ = alone
        .iter()
        .zip(&batched)
        .filter(|(a, b)| a.to_bits() != b.to_bits())
        .count();
    assert_eq!(
        differ, 0,
        "{differ} right features differ from the image alone"
    );

    let cost3 = net.aggregate(net.cost_volume(fl, fr), false).pop().unwrap();
    let (max, _, range) = diff(
        &values(cost3.clone()),
        &read_tensor("crop.safetensors", "cost3").1,
    );
    println!(
        "cost3: max |d| {max:.3e}, range {range:.2}, rel {:.3e}",
        max / range
    );
    assert!(max / range <= 1e-4, "cost3: max {max} of range {range}");

    let disp = net.regress(vec![cost3], 256, 512).pop().unwrap();
    let (max, mean, _) = diff(
        &values(disp),
        &read_tensor("crop.safetensors", "disp_ac_true").1,
    );
    println!("disp align_corners=true: max |d| {max:.3e} px, mean {mean:.3e} px");
    assert!(
        max <= 5e-3 && mean <= 1e-4,
        "disparity: max {max}, mean {mean}"
    );

    let net = model(false, &device);
    let disp = net.forward(left, right);
    let (max, mean, _) = diff(
        &values(disp),
        &read_tensor("crop.safetensors", "disp_ac_false").1,
    );
    println!("disp align_corners=false: max |d| {max:.3e} px, mean {mean:.3e} px");
    assert!(
        max <= 5e-3 && mean <= 1e-4,
        "disparity (ac false): max {max}, mean {mean}"
    );
}

// The full Motorcycle pair against the official code (disparity pixel by pixel, EPE 1.7993,
// D1) is checked through the demo, which runs it anyway: `inputs::demo_runs_on_the_embedded_
// pair_and_reports_the_official_score`.

/// Training-mode forward on the crop (BatchNorm on batch statistics): the three-head loss to
/// 1e-4 relative and the gradients of four parameters to 1e-3 of their largest value.
#[test]
fn train_step_loss_and_gradients() {
    let device = Device::flex().autodiff();
    let net = model(true, &device);
    let left: Tensor<4> = fixture_tensor("crop.safetensors", "left", &device);
    let right: Tensor<4> = fixture_tensor("crop.safetensors", "right", &device);
    let gt: Tensor<2> = fixture_tensor("crop.safetensors", "gt", &device);
    let preds = net.forward_train(left, right);
    assert_eq!(preds.len(), 3);
    let loss = supervised_loss(&preds, gt.unsqueeze::<3>(), 192);
    let value = values(loss.clone())[0];
    let official = read_tensor("train.safetensors", "loss").1[0];
    println!("loss {value} (official {official})");
    assert!(
        ((value - official) / official).abs() <= 1e-4,
        "loss {value} vs {official}"
    );
    let grads = loss.backward();
    let guidance_free = match &net.aggregation {
        guided_stereo::net::hourglass::Aggregation::Stacked(s) => s,
        _ => unreachable!(),
    };
    let checks: Vec<(&str, Vec<f32>)> = vec![
        (
            "feature_extraction.firstconv.0.0.weight",
            values(
                net.feature_extraction.firstconv[0]
                    .conv
                    .weight
                    .grad(&grads)
                    .unwrap(),
            ),
        ),
        (
            "feature_extraction.lastconv.2.weight",
            values(
                net.feature_extraction
                    .lastconv
                    .conv
                    .weight
                    .grad(&grads)
                    .unwrap(),
            ),
        ),
        (
            "dres0.0.0.weight",
            values(guidance_free.dres0[0].conv.weight.grad(&grads).unwrap()),
        ),
        (
            "classif3.2.weight",
            values(guidance_free.classif3.conv.weight.grad(&grads).unwrap()),
        ),
    ];
    for (name, ours) in checks {
        let (_, official) = read_tensor("train.safetensors", &format!("grad.{name}"));
        let (max, _, range) = diff(&ours, &official);
        println!(
            "grad {name}: max |d| {max:.3e}, max |g| {range:.3e}, rel {:.3e}",
            max / range
        );
        assert!(max / range <= 1e-3, "gradient {name}: max {max} of {range}");
    }
}
