//! From a quarter-resolution cost to disparity (SPEC §1, "Output"): trilinear upsampling to
//! `[max_disp, H, W]`, softmax over disparity of `+cost`, and soft-argmin `Σ d · p(d)`.
//!
//! burn 0.22 has no 3-D interpolation, so the trilinear upsampling is done separably and
//! exactly: one linear pass per axis, each a small interpolation matrix (two non-zeros per
//! row) applied with a matmul. Trilinear interpolation is the product of three 1-D linear
//! interpolations, so the order does not change the result beyond rounding. Bilinear resizing
//! ([`resize_bilinear`], also used by the SPP branches) is built the same way rather than with
//! burn's `interpolate`, whose backward pass burn-ndarray does not implement: with matmuls the
//! network trains on every backend.

use burn::prelude::*;
use burn::tensor::activation::softmax;

/// Source coordinate of output index `dst` for 1-D linear resizing `n_in -> n_out`,
/// with PyTorch's conventions for `align_corners`.
fn source_coord(dst: usize, n_in: usize, n_out: usize, align_corners: bool) -> f64 {
    if align_corners {
        if n_out <= 1 {
            0.0
        } else {
            dst as f64 * (n_in as f64 - 1.0) / (n_out as f64 - 1.0)
        }
    } else {
        let scale = n_in as f64 / n_out as f64;
        ((dst as f64 + 0.5) * scale - 0.5).max(0.0)
    }
}

/// The two source indices and the weight of the second, `(i0, i1, lambda)`, of each output
/// index of 1-D linear resizing `n_in -> n_out`.
fn linear_taps(n_in: usize, n_out: usize, align_corners: bool) -> Vec<(usize, usize, f32)> {
    (0..n_out)
        .map(|d| {
            let src = source_coord(d, n_in, n_out, align_corners);
            let i0 = (src.floor() as usize).min(n_in - 1);
            let i1 = (i0 + 1).min(n_in - 1);
            (i0, i1, (src - i0 as f64) as f32)
        })
        .collect()
}

/// The `[n_out, n_in]` matrix of 1-D linear interpolation (two non-zeros per row).
pub fn linear_resize_matrix(n_in: usize, n_out: usize, align_corners: bool) -> Vec<f32> {
    let mut m = vec![0f32; n_out * n_in];
    for (d, (i0, i1, lambda)) in linear_taps(n_in, n_out, align_corners)
        .into_iter()
        .enumerate()
    {
        m[d * n_in + i0] += 1.0 - lambda;
        m[d * n_in + i1] += lambda;
    }
    m
}

fn resize_matrix(n_in: usize, n_out: usize, align_corners: bool, device: &Device) -> Tensor<2> {
    Tensor::from_data(
        TensorData::new(
            linear_resize_matrix(n_in, n_out, align_corners),
            [n_out, n_in],
        ),
        device,
    )
}

/// Bilinear resizing `[N, C, H, W]` -> `[N, C, h, w]` with PyTorch's `align_corners`
/// conventions (as `F.interpolate(mode='bilinear')`), as two matmuls; differentiable on
/// every backend.
pub fn resize_bilinear(x: Tensor<4>, size: [usize; 2], align_corners: bool) -> Tensor<4> {
    let [n, c, hi, wi] = x.dims();
    let [ho, wo] = size;
    let device = x.device();
    // Along W: [N*C*H, W] x [W, w].
    let mw = resize_matrix(wi, wo, align_corners, &device).transpose();
    let y = x
        .reshape([n * c * hi, wi])
        .matmul(mw)
        .reshape([n * c, hi, wo]);
    // Along H: [h, H] x [N*C, H, w].
    let mh = resize_matrix(hi, ho, align_corners, &device)
        .unsqueeze::<3>()
        .expand([n * c, ho, hi]);
    mh.matmul(y).reshape([n, c, ho, wo])
}

/// Trilinear upsampling of a cost `[B, 1, D4, H4, W4]` to `[B, D, H, W]`.
pub fn upsample_cost(cost: Tensor<5>, size: [usize; 3], align_corners: bool) -> Tensor<4> {
    let [b, _, d4, h4, w4] = cost.dims();
    let [d, h, w] = size;
    let device = cost.device();
    // Linear along D first (on the small grid): [D, D4] x [B, D4, H4*W4] -> [B, D, H4*W4].
    let m = resize_matrix(d4, d, align_corners, &device)
        .unsqueeze::<3>()
        .expand([b, d, d4]);
    let x = cost.reshape([b, d4, h4 * w4]);
    let x = m.matmul(x).reshape([b, d, h4, w4]);
    // Then bilinear over H x W, with the D levels as channels.
    resize_bilinear(x, [h, w], align_corners)
}

/// Soft-argmin over the level axis: `softmax(cost, dim 1)` then `Σ_d d · p(d)`.
/// `[B, D, H, W]` -> disparity `[B, H, W]`.
pub fn disparity_regression(cost: Tensor<4>) -> Tensor<3> {
    let [_, d, _, _] = cost.dims();
    let device = cost.device();
    let prob = softmax(cost, 1);
    let levels = Tensor::<1, Int>::arange(0..d as i64, &device)
        .float()
        .reshape([1, d, 1, 1]);
    (prob * levels).sum_dim(1).squeeze_dim::<3>(1)
}

/// Cost before upsampling -> full-resolution disparity `[B, H, W]`.
///
/// Inference on burn-flex (no autodiff) takes [`regress_fused`], which never builds the
/// `[B, D, H, W]` volume (25 M values at 256x512: 0.67 s of a 3.8 s forward went to the matmuls,
/// softmax and sum over it); training and the other backends take the differentiable
/// composition of [`upsample_cost`] and [`disparity_regression`]. Both compute the same
/// function (test `fused_regression_equals_the_differentiable_one`).
pub fn regress(cost: Tensor<5>, size: [usize; 3], align_corners: bool) -> Tensor<3> {
    let device = cost.device();
    if matches!(device.as_dispatch(), burn::backend::DispatchDevice::Flex(_)) {
        let dims = cost.dims();
        if let Ok(values) = cost.clone().into_data().try_into_vec::<f32>() {
            let [b, _, _, _, _] = dims;
            let [_, h, w] = size;
            let out = regress_fused(&values, dims, size, align_corners);
            return Tensor::from_data(TensorData::new(out, [b, h, w]), &device);
        }
    }
    disparity_regression(upsample_cost(cost, size, align_corners))
}

/// Trilinear upsampling of `cost` (`[B, 1, D4, H4, W4]`, values row-major) to `size` = `[D, H,
/// W]`, softmax over D and soft-argmin, pixel by pixel: for each output pixel the D4 coarse
/// levels are interpolated bilinearly, then linearly to D levels, then reduced. Returns `[B, H,
/// W]` row-major. Rows run in parallel.
pub fn regress_fused(
    cost: &[f32],
    dims: [usize; 5],
    size: [usize; 3],
    align_corners: bool,
) -> Vec<f32> {
    use rayon::prelude::*;
    let [b, _, d4, h4, w4] = dims;
    let [d, h, w] = size;
    let dt = linear_taps(d4, d, align_corners);
    let ht = linear_taps(h4, h, align_corners);
    let wt = linear_taps(w4, w, align_corners);
    let plane = h4 * w4;
    let mut out = vec![0f32; b * h * w];
    out.par_chunks_mut(w).enumerate().for_each_init(
        || (vec![0f32; d4], vec![0f32; d]),
        |(coarse, fine), (row, dst)| {
            let (bi, y) = (row / h, row % h);
            let (y0, y1, ly) = ht[y];
            let vol = &cost[bi * d4 * plane..(bi + 1) * d4 * plane];
            for (x, o) in dst.iter_mut().enumerate() {
                let (x0, x1, lx) = wt[x];
                for (k, c) in coarse.iter_mut().enumerate() {
                    let p = &vol[k * plane..];
                    let top = (1.0 - lx) * p[y0 * w4 + x0] + lx * p[y0 * w4 + x1];
                    let bottom = (1.0 - lx) * p[y1 * w4 + x0] + lx * p[y1 * w4 + x1];
                    *c = (1.0 - ly) * top + ly * bottom;
                }
                let mut max = f32::NEG_INFINITY;
                for (f, &(k0, k1, l)) in fine.iter_mut().zip(&dt) {
                    *f = (1.0 - l) * coarse[k0] + l * coarse[k1];
                    max = max.max(*f);
                }
                let (mut num, mut den) = (0f32, 0f32);
                for (level, f) in fine.iter().enumerate() {
                    let e = (f - max).exp();
                    num += level as f32 * e;
                    den += e;
                }
                *o = num / den;
            }
        },
    );
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::module::interpolate;
    use burn::tensor::ops::{InterpolateMode, InterpolateOptions};

    #[test]
    fn matmul_bilinear_equals_burn_interpolate() {
        let device = Device::flex();
        let data: Vec<f32> = (0..2 * 3 * 5 * 7)
            .map(|i| ((i * 37) % 23) as f32 - 11.0)
            .collect();
        let x = Tensor::<4>::from_data(TensorData::new(data, [2, 3, 5, 7]), &device);
        for ac in [true, false] {
            for size in [[20, 28], [9, 13], [5, 7]] {
                let ours = resize_bilinear(x.clone(), size, ac);
                let burn = interpolate(
                    x.clone(),
                    InterpolateOptions::new(InterpolateMode::Bilinear)
                        .with_output_size(size)
                        .with_align_corners(ac),
                );
                let d: f32 = (ours - burn).abs().max().into_scalar::<f32>();
                assert!(d < 1e-5, "align_corners {ac}, size {size:?}: max diff {d}");
            }
        }
    }

    #[test]
    fn fused_regression_equals_the_differentiable_one() {
        let device = Device::flex();
        let dims = [2, 1, 6, 5, 7];
        let data: Vec<f32> = (0..dims.iter().product::<usize>())
            .map(|i| (((i * 37) % 23) as f32 - 11.0) * 0.7)
            .collect();
        let cost = Tensor::<5>::from_data(TensorData::new(data.clone(), dims), &device);
        for ac in [true, false] {
            let size = [24, 20, 28];
            let reference = disparity_regression(upsample_cost(cost.clone(), size, ac));
            let fused = regress_fused(&data, dims, size, ac);
            let fused = Tensor::<3>::from_data(TensorData::new(fused, [2, 20, 28]), &device);
            let d: f32 = (fused.clone() - reference.clone())
                .abs()
                .max()
                .into_scalar::<f32>();
            assert!(d < 1e-4, "align_corners {ac}: max diff {d}");
            // `regress` on burn-flex takes the fused path and agrees too.
            let via = regress(cost.clone(), size, ac);
            let d: f32 = (via - reference).abs().max().into_scalar::<f32>();
            assert!(d < 1e-4, "regress, align_corners {ac}: max diff {d}");
        }
    }

    #[test]
    fn resize_matrix_rows_sum_to_one_and_hit_the_corners() {
        for &ac in &[true, false] {
            let m = linear_resize_matrix(48, 192, ac);
            for r in 0..192 {
                let s: f32 = m[r * 48..(r + 1) * 48].iter().sum();
                assert!((s - 1.0).abs() < 1e-6, "row {r} sums to {s}");
            }
        }
        let m = linear_resize_matrix(48, 192, true);
        assert_eq!(m[0], 1.0);
        assert_eq!(m[191 * 48 + 47], 1.0);
        // align_corners=false: output 0 maps to source -0.375 -> clamped to 0.
        let m = linear_resize_matrix(48, 192, false);
        assert_eq!(m[0], 1.0);
        // output 2 -> (2.5 * 0.25) - 0.5 = 0.125: 0.875 * x0 + 0.125 * x1.
        assert!((m[2 * 48] - 0.875).abs() < 1e-7 && (m[2 * 48 + 1] - 0.125).abs() < 1e-7);
    }
}
