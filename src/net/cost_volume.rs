//! The concatenation cost volume (SPEC §1, "Cost volume").
//!
//! `[B, 2C, D/4, H/4, W/4]`, zero-initialised: at level `i`, channels `0..C` at columns
//! `>= i` hold `left[..., i:]` and channels `C..2C` hold `right[..., :W/4 - i]`; columns `< i`
//! stay zero. This is the volume that the guidance layer multiplies right before `dres0`.

use burn::prelude::*;
use burn::tensor::TensorData;

/// Builds the concatenation volume from left/right features `[B, C, H, W]` with `levels`
/// disparity levels (`max_disp / 4`). Differentiable in both feature maps.
pub fn concat_volume(left: Tensor<4>, right: Tensor<4>, levels: usize) -> Tensor<5> {
    concat_volume_from(left, right, 0, levels)
}

/// The concatenation volume of quarter levels `first..first + levels` only (a disparity band,
/// [`crate::band`]): slice `j` is level `first + j` of [`concat_volume`]'s.
///
/// Decision: at inference on the CPU backend (burn-flex, no autodiff) the volume is written in
/// one parallel pass (`concat_values`) instead of burn's per-level slices and concatenations:
/// those copied the volume three times on one thread, and the first touch of its pages (the
/// largest tensor of the forward) ran there too (about 0.5 s of a 4.5 s guided Motorcycle
/// frame on a 2-core Zen 3 EPYC with the other core idle). Same values either way.
pub fn concat_volume_from(
    left: Tensor<4>,
    right: Tensor<4>,
    first: usize,
    levels: usize,
) -> Tensor<5> {
    let [b, c, h, w] = left.dims();
    let device = left.device();
    if crate::kernels::conv3d::fuses_inference(&device) {
        if let (Ok(l), Ok(r)) = (
            left.clone().into_data().try_into_vec::<f32>(),
            right.clone().into_data().try_into_vec::<f32>(),
        ) {
            let values = concat_values(&l, &r, [b, c, h, w], first, levels);
            return Tensor::from_data(TensorData::new(values, [b, 2 * c, levels, h, w]), &device);
        }
    }
    let pair = Tensor::cat(vec![left.clone(), right.clone()], 1); // [B, 2C, H, W]
    let mut slices = Vec::with_capacity(levels);
    for i in first..first + levels {
        let level = if i == 0 {
            pair.clone()
        } else if i >= w {
            Tensor::zeros([b, 2 * c, h, w], &device)
        } else {
            let l = left.clone().slice(s![.., .., .., i..]);
            let r = right.clone().slice(s![.., .., .., ..w - i]);
            let shifted = Tensor::cat(vec![l, r], 1);
            let zeros = Tensor::zeros([b, 2 * c, h, i], &device);
            Tensor::cat(vec![zeros, shifted], 3)
        };
        slices.push(level.unsqueeze_dim::<5>(2));
    }
    Tensor::cat(slices, 2)
}

/// The values of [`concat_volume_from`]'s volume, `[B, 2C, levels, H, W]` row-major, from
/// row-major features `[B, C, H, W]`: one task per (item, channel)
/// ([`crate::kernels::par_zeroed`]: the pages are first touched by the workers), each
/// writing its levels' planes (left channels `x >= i` from `left[x]`, right channels from
/// `right[x - i]`, zeros elsewhere, as the zero-initialised volume of the official code).
fn concat_values(
    left: &[f32],
    right: &[f32],
    [b, c, h, w]: [usize; 4],
    first: usize,
    levels: usize,
) -> Vec<f32> {
    let plane = h * w;
    crate::kernels::par_zeroed(b * 2 * c * levels * plane, levels * plane, |task, dst| {
        let (item, ch) = (task / (2 * c), task % (2 * c));
        let (src, from_right) = if ch < c {
            (&left[(item * c + ch) * plane..][..plane], false)
        } else {
            (&right[(item * c + ch - c) * plane..][..plane], true)
        };
        for (j, level) in dst.chunks_exact_mut(plane).enumerate() {
            let i = first + j;
            if i >= w {
                continue;
            }
            for (row, out_row) in src.chunks_exact(w).zip(level.chunks_exact_mut(w)) {
                if from_right {
                    out_row[i..].copy_from_slice(&row[..w - i]);
                } else {
                    out_row[i..].copy_from_slice(&row[i..]);
                }
            }
        }
    })
}

/// The first convolution of the aggregation over the concatenation volume of `band`
/// (`dres0`'s 64 -> 32, 3x3x3, padding 1), with its BatchNorm folded to `scale`, `shift` and
/// the ReLU, **without building the volume**: `[B, co, levels, H, W]` row-major from the
/// row-major features `[B, C, H, W]` and the kernel `[co, 2C, 3, 3, 3]`.
///
/// Decision (inference on the CPU backend, when the volume is not weighted by guidance and
/// the 3-D convolutions run Winograd; `--conv3d direct` keeps the direct kernel on the built
/// volume and its bits): level `i` of the volume holds the left features at column `x`
/// and the right ones at `x - i`, zero left of column `i`. So each tap (`dj`, `dy`, `dx`)
/// of the convolution reads the same left row at every level, and the same right row
/// shifted by the level: the sums over channels and height taps are 2-D convolutions of
/// each image done once, `P[o, dj, dx]` and `Q[o, dj, dx]` (a 3 x 1 kernel, 9 maps per
/// output channel), and each output is the sum of at most 18 of their values, read where
/// the level puts them: `sum over dj, dx of P[o, dj, dx][y][x'] + Q[o, dj, dx][y][x' - i']`
/// (`x' = x + dx - 1`, `i'` the level of `j + dj - 1`, terms outside the volume or left of
/// its level's first column left out). The 64-channel volume (192 MB over the band 0:128 of
/// the Motorcycle pair) and its convolution over every level (27 taps x 64 channels per
/// output) become two 2-D convolutions and adds; the sums run in another order than the
/// direct kernel's (differences of float rounding, as Winograd's).
#[allow(clippy::too_many_arguments)]
pub(crate) fn first_conv_of_volume(
    left: &[f32],
    right: &[f32],
    [b, c, h, w]: [usize; 4],
    first: usize,
    levels: usize,
    weight: &[f32],
    scale: &[f32],
    shift: &[f32],
) -> Vec<f32> {
    use crate::kernels::conv3d::{forward_best, Epilogue, Geometry};
    use burn::tensor::ops::ConvOptions;
    let co = scale.len();
    assert_eq!(
        weight.len(),
        co * 2 * c * 27,
        "first_conv_of_volume: kernel [co, 2C, 3, 3, 3]"
    );
    assert_eq!(
        left.len(),
        b * c * h * w,
        "first_conv_of_volume: left features"
    );
    assert_eq!(
        right.len(),
        left.len(),
        "first_conv_of_volume: right features"
    );
    // The 3 x 1 kernels: output map (o, dj, dx), input channel ci, height tap dy.
    let part = |offset: usize| -> Vec<f32> {
        let mut k = vec![0.0f32; co * 9 * c * 3];
        for o in 0..co {
            for ci in 0..c {
                for dj in 0..3 {
                    for dy in 0..3 {
                        for dx in 0..3 {
                            let src = (((o * 2 * c + offset + ci) * 3 + dj) * 3 + dy) * 3 + dx;
                            k[((o * 9 + dj * 3 + dx) * c + ci) * 3 + dy] = weight[src];
                        }
                    }
                }
            }
        }
        k
    };
    let options = ConvOptions::new([1; 3], [0, 1, 0], [1; 3], 1);
    let g = Geometry::of_conv([b, c, 1, h, w], [co * 9, c, 1, 3, 1], &options)
        .expect("a 3 x 1 convolution");
    let p = forward_best(&g, left, &part(0));
    let q = forward_best(&g, right, &part(c));
    let plane = h * w;
    // The folded BatchNorm and ReLU of the fused kernels (a NaN stays a NaN).
    let epilogue = Epilogue {
        scale,
        shift,
        residual: None,
        relu: true,
    };
    crate::kernels::par_zeroed(b * co * levels * plane, plane, |task, out| {
        let (item, o, j) = (task / (co * levels), (task / levels) % co, task % levels);
        let map = |dj: usize, dx: usize| ((item * co + o) * 9 + dj * 3 + dx) * plane;
        for dj in 0..3 {
            // The level this tap reads, inside the band.
            let Some(jj) = (j + dj).checked_sub(1).filter(|&jj| jj < levels) else {
                continue;
            };
            let level = first + jj;
            if level >= w {
                continue;
            }
            for dx in 0..3 {
                let at = map(dj, dx);
                // Columns x whose tap column x' = x + dx - 1 is inside the image and at or
                // right of the level (the volume is zero left of it).
                let x_lo = (level + 1).saturating_sub(dx);
                let x_hi = (w + 1 - dx).min(w);
                if x_lo >= x_hi {
                    continue;
                }
                for y in 0..h {
                    let row = &mut out[y * w..][..w];
                    let xp = x_lo + dx - 1;
                    let n = x_hi - x_lo;
                    let pr = &p[at + y * w + xp..][..n];
                    let qr = &q[at + y * w + xp - level..][..n];
                    for ((o, &a), &b) in row[x_lo..x_hi].iter_mut().zip(pr).zip(qr) {
                        *o += a + b;
                    }
                }
            }
        }
        epilogue.apply_row(o, 0, out);
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::tensor::Distribution;

    /// The one-pass volume of inference equals burn's per-level ops (the path of training,
    /// taken on an autodiff device) bit for bit, over the full range and a band that starts
    /// inside the image and runs past its width, and each value is where the layout says.
    #[test]
    fn parallel_volume_equals_burn_ops() {
        let plain = Device::flex();
        let [b, c, h, w] = [2, 3, 4, 9];
        let left = Tensor::<4>::random([b, c, h, w], Distribution::Normal(0.0, 1.0), &plain);
        let right = Tensor::<4>::random([b, c, h, w], Distribution::Normal(0.0, 1.0), &plain);
        let grad_dev = Device::flex().autodiff();
        let on = |t: &Tensor<4>| Tensor::<4>::from_data(t.to_data(), &grad_dev);
        let l: Vec<f32> = left.to_data().try_into_vec().unwrap();
        let r: Vec<f32> = right.to_data().try_into_vec().unwrap();
        for (first, levels) in [(0, 6), (3, 9), (0, 1)] {
            let fast = concat_volume_from(left.clone(), right.clone(), first, levels);
            let slow = concat_volume_from(on(&left), on(&right), first, levels);
            assert_eq!(fast.dims(), [b, 2 * c, levels, h, w]);
            let fast: Vec<f32> = fast.into_data().try_into_vec().unwrap();
            let slow: Vec<f32> = slow.into_data().try_into_vec().unwrap();
            assert_eq!(fast, slow, "band {first}+{levels}");
            let at = |n: usize, ch: usize, j: usize, y: usize, x: usize| {
                fast[(((n * 2 * c + ch) * levels + j) * h + y) * w + x]
            };
            for j in 0..levels {
                let i = first + j;
                for x in 0..w {
                    let (lv, rv) = (at(1, 2, j, 3, x), at(1, c + 1, j, 3, x));
                    if x < i {
                        assert_eq!((lv, rv), (0.0, 0.0), "level {i} column {x}");
                    } else {
                        assert_eq!(lv, l[((c + 2) * h + 3) * w + x]);
                        assert_eq!(rv, r[((c + 1) * h + 3) * w + x - i]);
                    }
                }
            }
        }
    }
}
