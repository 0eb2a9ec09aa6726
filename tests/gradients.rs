//! Gradient flow through the guided cost volume, on the CPU backends with autodiff
//! (burn-flex, and burn-ndarray when the `ndarray` feature is on), with small configs.

use guided_stereo::burn::prelude::*;
use guided_stereo::guidance::{GuidanceConfig, GuidanceLayer, GuidanceMode, QuarterFields};
use guided_stereo::PsmNetConfig;

use crate::common::values;

fn devices() -> Vec<(&'static str, Device)> {
    #[allow(unused_mut)]
    let mut d = vec![("flex", Device::flex().autodiff())];
    #[cfg(feature = "ndarray")]
    #[allow(deprecated)]
    d.push(("ndarray", Device::ndarray().autodiff()));
    d
}

/// Deterministic pseudo-random values in [-1, 1).
fn noise(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E3779B97F4A7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

/// 1/4 fields `w x h` with a few guided cells at several distances.
fn fields(w: usize, h: usize) -> QuarterFields {
    let mut q = QuarterFields::empty(w, h);
    // (cell, hint disparity in full-resolution px, distance to the hint in px)
    for (cell, d, dist) in [
        (3, 12.0, 0.0),
        (10, 20.0, 0.0),
        (17, 33.0, 0.0),
        (22, 45.0, 5.0),
        (29, 60.0, 12.0),
        (31, 70.0, 2.0),
    ] {
        q.region[cell] = true;
        q.disp[cell] = d;
        q.dist[cell] = dist;
    }
    q
}

#[test]
fn gradients_reach_the_feature_extractor_through_the_guided_volume() {
    for (name, device) in devices() {
        let net = PsmNetConfig::new()
            .with_max_disp(16)
            .with_spp_pools([8, 4, 2, 1])
            .init(&device)
            .unwrap();
        let (h, w) = (32, 48);
        let left =
            Tensor::<4>::from_data(TensorData::new(noise(3 * h * w, 1), [1, 3, h, w]), &device);
        let right =
            Tensor::<4>::from_data(TensorData::new(noise(3 * h * w, 2), [1, 3, h, w]), &device);
        let cfg = GuidanceConfig::new()
            .with_mode(GuidanceMode::Fs)
            .with_learnable(true)
            .with_v(Some(4.0));
        let layer = cfg.init(&device).unwrap();
        // Hints inside the 16-level range, at several distances (full-resolution px).
        let mut q = QuarterFields::empty(w / 4, h / 4);
        for (cell, d, dist) in [
            (5, 4.0, 0.0),
            (14, 8.0, 1.5),
            (27, 12.0, 3.0),
            (40, 6.0, 2.0),
        ] {
            q.region[cell] = true;
            q.disp[cell] = d;
            q.dist[cell] = dist;
        }
        let preds = net.forward_with(left, right, true, |v| {
            layer.forward(v, &[q.clone()]).unwrap()
        });
        let loss = preds
            .into_iter()
            .map(|p| p.sum())
            .reduce(|a, b| a + b)
            .unwrap();
        let grads = loss.backward();
        let g = values(
            net.feature_extraction.firstconv[0]
                .conv
                .weight
                .grad(&grads)
                .unwrap(),
        );
        assert!(
            g.iter().all(|v| v.is_finite()),
            "{name}: non-finite feature gradient"
        );
        assert!(
            g.iter().any(|v| v.abs() > 0.0),
            "{name}: no gradient reached firstconv"
        );
        for (p, n) in [
            (&layer.h, "h"),
            (&layer.w, "w"),
            (&layer.v, "v"),
            (&layer.b, "b"),
        ] {
            let g = values(p.grad(&grads).unwrap())[0];
            assert!(g.is_finite() && g != 0.0, "{name}: d loss / d {n} = {g}");
        }
    }
}

/// The paper's argument for f^s: far from the hint's disparity the factor of `f` and of
/// plain expansion is ~0, so no gradient passes to the volume there; `f^s` keeps `b`.
#[test]
fn far_from_the_hint_f_and_expand_block_gradients_and_fs_keeps_b() {
    for (name, device) in devices() {
        let (levels, h4, w4, c) = (12, 2, 4, 3);
        let mut q = QuarterFields::empty(w4, h4);
        q.region[0] = true;
        q.disp[0] = 4.0; // quarter level 1
        q.dist[0] = 0.0;
        let n = c * levels * h4 * w4;
        let upstream = Tensor::<5>::from_data(
            TensorData::new(noise(n, 3), [1, c, levels, h4, w4]),
            &device,
        );
        for (mode, expect_far) in [
            (GuidanceMode::Expand, 0.0),
            (GuidanceMode::F, 0.0),
            (GuidanceMode::Fs, 0.1),
        ] {
            let layer = GuidanceConfig::new().with_mode(mode).init(&device).unwrap();
            let volume = Tensor::<5>::ones([1, c, levels, h4, w4], &device).require_grad();
            let loss =
                (layer.forward(volume.clone(), &[q.clone()]).unwrap() * upstream.clone()).sum();
            let grads = loss.backward();
            let g = values(volume.grad(&grads).unwrap());
            let up = values(upstream.clone().inner());
            // Cell 0 at level 10 (hint at level 1, w = 1/4 level): factor = grad / upstream.
            let idx = |ch: usize, l: usize| ((ch * levels + l) * h4) * w4;
            for ch in 0..c {
                let factor = g[idx(ch, 10)] / up[idx(ch, 10)];
                assert!(
                    (factor - expect_far).abs() < 1e-6,
                    "{name} {mode:?}: factor far = {factor}"
                );
                // At the hint's level the factor is h (20) or h + b.
                let near = g[idx(ch, 1)] / up[idx(ch, 1)];
                assert!(near > 19.0, "{name} {mode:?}: factor at hint level {near}");
                // Unguided cells pass the gradient unchanged.
                let other = idx(ch, 10) + 1;
                assert!((g[other] - up[other]).abs() < 1e-6, "{name}: unguided cell");
            }
        }
    }
}

/// Loss of the weight volume against fixed random weights, as an f64 number.
fn weight_loss(
    layer: &GuidanceLayer,
    q: &QuarterFields,
    levels: usize,
    r: &Tensor<5>,
) -> (Tensor<1>, f64) {
    let w = layer
        .weights(
            std::slice::from_ref(q),
            guided_stereo::DisparityBand::full(4 * levels),
            &r.device(),
        )
        .unwrap();
    let loss = (w * r.clone()).sum();
    let v = values(loss.clone())[0] as f64;
    (loss, v)
}

#[test]
fn learnable_parameter_gradients_match_central_finite_differences() {
    for (name, device) in devices() {
        let levels = 24;
        let q = fields(8, 4);
        let r = Tensor::<5>::from_data(
            TensorData::new(noise(levels * 32, 5), [1, 1, levels, 4, 8]),
            &device,
        );
        let cases: [(GuidanceMode, &[&str]); 4] = [
            (GuidanceMode::Gsm, &["k", "c"]),
            (GuidanceMode::Expand, &["h", "w"]),
            (GuidanceMode::F, &["h", "w", "v"]),
            (GuidanceMode::Fs, &["h", "w", "v", "b"]),
        ];
        for (mode, params) in cases {
            // Wider Gaussians than the defaults so that many levels contribute.
            let base = GuidanceConfig::new()
                .with_mode(mode)
                .with_learnable(true)
                .with_w(Some(6.0))
                .with_c(Some(5.0))
                .with_v(Some(if mode == GuidanceMode::F { 20.0 } else { 9.0 }));
            let layer = base.init(&device).unwrap();
            let (loss, _) = weight_loss(&layer, &q, levels, &r);
            let grads = loss.backward();
            for &p in params {
                let param = match p {
                    "k" => &layer.k,
                    "c" => &layer.c,
                    "h" => &layer.h,
                    "w" => &layer.w,
                    "v" => &layer.v,
                    _ => &layer.b,
                };
                let analytic = values(param.grad(&grads).unwrap())[0] as f64;
                let x0 = values(param.val().inner())[0] as f64;
                let eps = 1e-2 * x0.abs().max(1.0);
                let at = |x: f64| {
                    let cfg = match p {
                        "k" => base.clone().with_k(Some(x)),
                        "c" => base.clone().with_c(Some(x)),
                        "h" => base.clone().with_h(Some(x)),
                        "w" => base.clone().with_w(Some(x)),
                        "v" => base.clone().with_v(Some(x)),
                        _ => base.clone().with_b(Some(x)),
                    };
                    weight_loss(&cfg.init(&device).unwrap(), &q, levels, &r).1
                };
                let numeric = (at(x0 + eps) - at(x0 - eps)) / (2.0 * eps);
                let rel = (analytic - numeric).abs() / numeric.abs().max(1e-6);
                println!("{name} {mode:?} d/d{p}: analytic {analytic:.6}, numeric {numeric:.6}, rel {rel:.2e}");
                assert!(analytic != 0.0, "{name} {mode:?}: zero gradient for {p}");
                assert!(
                    rel <= 1e-2,
                    "{name} {mode:?} {p}: analytic {analytic} vs numeric {numeric}"
                );
            }
        }
    }
}
