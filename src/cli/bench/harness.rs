//! Measuring the forward pass: work (FLOP) per forward, wall time, peak memory, load.
//! Used by `guided-stereo bench`; numbers are reported, never asserted.

use std::time::Instant;

use burn::prelude::*;
use serde::Serialize;

use burn::backend::flex::FlexTensor;
use burn::backend::ops::ModuleOps;
use burn::backend::{Flex, TensorMetadata};
use burn::tensor::ops::{ConvOptions, ConvTransposeOptions};
use burn::tensor::TensorData;

use crate::guidance::CheckedGuidance;
use crate::inference::memory::{peak_rss_mib, reset_peak_rss};
use crate::kernels::conv3d::winograd::Tile;
use crate::kernels::conv3d::Conv3dOps;
use crate::net::psmnet::{PsmNet, Variant};

/// Convolution work of one forward pass in FLOP (2 per multiply-add), counted the way
/// PyTorch's `FlopCounterMode` counts it (convolutions only; a transposed convolution counts
/// its input positions). Stacked hourglass: 369.39 GFLOP at 256x512, 1350.59 at 384x1248.
pub(crate) fn forward_flop(
    variant: Variant,
    h: usize,
    w: usize,
    max_disp: usize,
    pools: [usize; 4],
) -> f64 {
    network_flop(variant, h, w, max_disp, pools, &|_, _| false)
}

/// The multiply-adds the kernels execute in one forward, FLOP: [`forward_flop`] with
/// Winograd's products in place of the direct count for the stride-1 3x3x3 convolutions
/// (64 per 2x2x2 output block and channel pair, against 216) and the 2-D 3x3 ones (16 per
/// 2x2 block against 36) that run Winograd now (`kernels::conv3d::winograd::takes`); the
/// transforms' additions are not counted; `dres0`'s first convolution as the two 2-D ones
/// that replace it there (`net::cost_volume::first_conv_of_volume`). Equals
/// [`forward_flop`] with the direct kernel.
pub(crate) fn executed_flop(
    variant: Variant,
    h: usize,
    w: usize,
    max_disp: usize,
    pools: [usize; 4],
) -> f64 {
    let takes = crate::kernels::conv3d::winograd::takes;
    network_flop(variant, h, w, max_disp, pools, &takes)
}

/// The convolution FLOP of one forward, Winograd's count for the stride-1 3x3(x3) layers
/// for which `winograd(three_d, input channels)` holds: [`forward_flop`], [`executed_flop`].
fn network_flop(
    variant: Variant,
    h: usize,
    w: usize,
    max_disp: usize,
    pools: [usize; 4],
    winograd: &dyn Fn(bool, usize) -> bool,
) -> f64 {
    let half = |n: usize| n.div_ceil(2);
    let (h2, w2) = (half(h), half(w));
    let (h4, w4) = (half(h2), half(w2));
    let (a2, a4) = ((h2 * w2) as f64, (h4 * w4) as f64);
    let conv = |cin: usize, cout: usize, k: usize, area: f64| 2.0 * (cin * cout * k) as f64 * area;
    // Stride-1 3x3 2-D convolutions of `items` images (both views: 2) over r x c, and
    // 3x3x3 ones over d x r x c: Winograd's products in the tile the kernel picks.
    let winograd_or = |three_d: bool, cin: usize, cout: usize, items: usize, dims: [usize; 3]| {
        if winograd(three_d, cin) {
            let tile = Tile::for_extent(three_d, items, dims);
            conv(cin, cout, tile.products(three_d, dims), 1.0)
        } else {
            conv(
                cin,
                cout,
                if three_d { 27 } else { 9 },
                dims.iter().product::<usize>() as f64,
            )
        }
    };
    let s2 =
        |cin: usize, cout: usize, r: usize, c: usize| winograd_or(false, cin, cout, 2, [1, r, c]);
    let s3 = |cin: usize, cout: usize, dims: [usize; 3]| winograd_or(true, cin, cout, 1, dims);
    let mut fe = conv(3, 32, 9, a2) + 2.0 * s2(32, 32, h2, w2); // firstconv
    fe += 6.0 * s2(32, 32, h2, w2); // layer1
    fe += conv(32, 64, 9, a4) + s2(64, 64, h4, w4) + conv(32, 64, 1, a4);
    fe += 30.0 * s2(64, 64, h4, w4); // layer2
    fe += s2(64, 128, h4, w4) + s2(128, 128, h4, w4) + conv(64, 128, 1, a4);
    fe += 4.0 * s2(128, 128, h4, w4); // layer3

    // layer4: dilation 2, so Winograd runs its 2 x 2 phases (each r/2 x c/2) where h and w
    // are even (`kernels::conv3d::winograd::shape_fits`), the direct kernel otherwise.
    let dilated = |cin: usize, cout: usize, r: usize, c: usize| {
        if winograd(false, cin) && r.is_multiple_of(2) && c.is_multiple_of(2) {
            4.0 * winograd_or(false, cin, cout, 8, [1, r / 2, c / 2])
        } else {
            conv(cin, cout, 9, (r * c) as f64)
        }
    };
    fe += 6.0 * dilated(128, 128, h4, w4);
    for k in pools {
        fe += conv(128, 32, 1, ((h4 / k) * (w4 / k)) as f64);
    }
    fe += s2(320, 128, h4, w4) + conv(128, 32, 1, a4);
    let d4 = max_disp / 4;
    let v1 = [d4, h4, w4];
    let v8 = v1.map(half);
    let v64 = v8.map(half);
    let vol = |[d, r, c]: [usize; 3]| (d * r * c) as f64;
    let head = s3(32, 32, v1) + conv(32, 1, 27, vol(v1));
    // dres0's first convolution: without the volume where Winograd runs (the forward has no
    // volume hook here): two 3 x 1 convolutions to 9 x 32 maps, one per image
    // (`net::cost_volume::first_conv_of_volume`; its adds are not counted).
    let first = if winograd(true, 64) {
        2.0 * conv(32, 32 * 9, 3, a4)
    } else {
        s3(64, 32, v1)
    };
    let mut agg = first + s3(32, 32, v1) + 2.0 * s3(32, 32, v1);
    match variant {
        Variant::Stacked => {
            let hg = conv(32, 64, 27, vol(v8)) // conv1 (stride 2)
                + s3(64, 64, v8)
                + conv(64, 64, 27, vol(v64)) // conv3 (stride 2)
                + s3(64, 64, v64)
                + conv(64, 64, 27, vol(v64)) // conv5 (transposed): input at 1/16
                + conv(64, 32, 27, vol(v8)); // conv6 (transposed): input at 1/8
            agg += 3.0 * hg + 3.0 * head;
        }
        Variant::Basic => agg += 3.0 * 2.0 * s3(32, 32, v1) + head,
    }
    2.0 * fe + agg
}

/// `n` pseudo-random values in [-0.5, 0.5) from the xorshift64 state `state` (advanced):
/// the benchmarks' inputs, the same on every run.
fn xorshift_values(n: usize, state: &mut u64) -> Vec<f32> {
    (0..n)
        .map(|_| {
            *state ^= *state << 13;
            *state ^= *state >> 7;
            *state ^= *state << 17;
            (*state >> 40) as f32 / (1u64 << 24) as f32 - 0.5
        })
        .collect()
}

/// The 1-minute load average, where Linux tells it.
pub(crate) fn load_average() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// Result of timing one configuration.
#[derive(Debug, Clone, Serialize)]
pub struct BenchResult {
    /// What was timed (`eval-forward`).
    pub mode: String,
    /// Network variant.
    pub variant: Variant,
    /// Input height.
    pub height: usize,
    /// Input width.
    pub width: usize,
    /// Disparity levels.
    pub max_disp: usize,
    /// Backend name.
    pub backend: String,
    /// rayon worker threads.
    pub threads: usize,
    /// Seconds of every timed run (after one warm-up).
    pub runs_s: Vec<f64>,
    /// Fastest run.
    pub min_s: f64,
    /// Median run.
    pub median_s: f64,
    /// Convolution work per forward, GFLOP.
    pub gflop: f64,
    /// The multiply-adds the kernels executed, GFLOP ([`executed_flop`]: fewer than
    /// `gflop` where Winograd ran).
    pub executed_gflop: f64,
    /// `gflop / min_s`.
    pub gflops_at_min: f64,
    /// `gflop / median_s`.
    pub gflops_at_median: f64,
    /// Peak RSS during this configuration, MiB (None where unknown).
    pub peak_rss_mib: Option<f64>,
    /// Seconds of each stage in one extra run after the timed ones: feature extraction (both
    /// images), cost volume, 3-D aggregation, regression (upsampling, soft-argmin). This run
    /// builds the volume to time it; the timed runs do not where
    /// `net::cost_volume::first_conv_of_volume` applies, so their sum is more than a run's.
    pub stages_s: StageTimes,
    /// 1-minute load average before and after.
    pub load_before: Option<f64>,
    /// 1-minute load average after the runs.
    pub load_after: Option<f64>,
}

/// Where one forward spends its time (seconds per stage).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct StageTimes {
    /// Feature extraction of both images (2-D CNN, SPP).
    pub features: f64,
    /// Concatenation cost volume.
    pub cost_volume: f64,
    /// 3-D aggregation (dres0/dres1, hourglasses, classifiers).
    pub aggregation: f64,
    /// Upsampling to full resolution and disparity regression.
    pub regression: f64,
}

/// Times each stage of one evaluation forward (burn's CPU backends run eagerly, so reading
/// the clock after each stage's result is materialised attributes the work).
pub(crate) fn time_stages(net: &PsmNet, left: Tensor<4>, right: Tensor<4>) -> StageTimes {
    let [_, _, h, w] = left.dims();
    let sync = |t: &Tensor<5>| {
        let _ = t
            .clone()
            .slice(s![0..1, 0..1, 0..1, 0..1, 0..1])
            .into_data();
    };
    let t0 = Instant::now();
    let (fl, fr) = net.features(left, right);
    let _ = fr.clone().slice(s![0..1, 0..1, 0..1, 0..1]).into_data();
    let t1 = Instant::now();
    let volume = net.cost_volume(fl, fr);
    sync(&volume);
    let t2 = Instant::now();
    let costs = net.aggregate(volume, false);
    let t3 = Instant::now();
    let d = net.regress(costs, h, w);
    for t in d {
        let _ = t.into_data();
    }
    let t4 = Instant::now();
    StageTimes {
        features: (t1 - t0).as_secs_f64(),
        cost_volume: (t2 - t1).as_secs_f64(),
        aggregation: (t3 - t2).as_secs_f64(),
        regression: (t4 - t3).as_secs_f64(),
    }
}

/// Smallest value of a slice (infinity when empty).
pub(crate) fn min(xs: &[f64]) -> f64 {
    xs.iter().copied().fold(f64::INFINITY, f64::min)
}

/// Median of a non-empty slice.
pub(crate) fn median(xs: &[f64]) -> f64 {
    let mut v = xs.to_vec();
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Times the evaluation forward of `net` on a deterministic pseudo-random pair of `h x w`
/// (the right image is the left shifted by 8 px), one warm-up then `runs` timed runs.
pub(crate) fn bench_forward(
    net: &PsmNet,
    h: usize,
    w: usize,
    runs: usize,
    backend: &str,
) -> BenchResult {
    let device = net.feature_extraction.firstconv[0].conv.weight.device();
    // Uniform in [-2, 2).
    let data: Vec<f32> = xorshift_values(3 * h * w, &mut 0x2545F4914F6CDD1Du64)
        .into_iter()
        .map(|v| 4.0 * v)
        .collect();
    let left = Tensor::<4>::from_data(TensorData::new(data, [1, 3, h, w]), &device);
    let right = Tensor::cat(
        vec![
            left.clone().slice(s![.., .., .., 8..]),
            left.clone().slice(s![.., .., .., ..8]),
        ],
        3,
    );
    let load_before = load_average();
    reset_peak_rss();
    let run = || {
        let t = Instant::now();
        let d = net.forward(left.clone(), right.clone());
        let _ = d.into_data();
        t.elapsed().as_secs_f64()
    };
    run();
    let runs_s: Vec<f64> = (0..runs.max(1)).map(|_| run()).collect();
    let min_s = min(&runs_s);
    let median_s = median(&runs_s);
    let stages_s = time_stages(net, left.clone(), right.clone());
    let variant = net.variant();
    let gflop = forward_flop(variant, h, w, net.max_disp, net.spp_pools) / 1e9;
    let executed_gflop = executed_flop(variant, h, w, net.max_disp, net.spp_pools) / 1e9;
    BenchResult {
        mode: "eval-forward".into(),
        variant,
        height: h,
        width: w,
        max_disp: net.max_disp,
        backend: backend.into(),
        threads: rayon::current_num_threads(),
        runs_s,
        min_s,
        median_s,
        gflop,
        executed_gflop,
        gflops_at_min: gflop / min_s,
        gflops_at_median: gflop / median_s,
        peak_rss_mib: peak_rss_mib(),
        stages_s,
        load_before,
        load_after: load_average(),
    }
}

/// Timing of a square fp32 matrix product on one backend: the practical compute peak of
/// this CPU, which the network's GFLOP/s are compared with (issue: forward >= 40 % of peak).
#[derive(Debug, Clone, Serialize)]
pub struct GemmBench {
    /// Matrix size (n x n times n x n).
    pub n: usize,
    /// Worker threads.
    pub threads: usize,
    /// Seconds of each timed run.
    pub runs_s: Vec<f64>,
    /// Fastest run.
    pub min_s: f64,
    /// Median run.
    pub median_s: f64,
    /// 2 n^3 / min.
    pub gflops_at_min: f64,
    /// 2 n^3 / median.
    pub gflops_at_median: f64,
}

/// Times `a.matmul(b)` for random `n x n` matrices: one warm-up, then `runs` timed runs.
pub(crate) fn bench_gemm(n: usize, runs: usize, device: &Device) -> GemmBench {
    let dist = burn::tensor::Distribution::Uniform(-1.0, 1.0);
    let a = Tensor::<2>::random([n, n], dist, device);
    let b = Tensor::<2>::random([n, n], dist, device);
    let run = || {
        let t = Instant::now();
        let _ = a.clone().matmul(b.clone()).into_data();
        t.elapsed().as_secs_f64()
    };
    run();
    let runs_s: Vec<f64> = (0..runs.max(1)).map(|_| run()).collect();
    let (min_s, median_s) = (min(&runs_s), median(&runs_s));
    let gflop = 2.0 * (n as f64).powi(3) / 1e9;
    GemmBench {
        n,
        threads: rayon::current_num_threads(),
        runs_s,
        min_s,
        median_s,
        gflops_at_min: gflop / min_s,
        gflops_at_median: gflop / median_s,
    }
}

/// One PSMNet 3-D convolution timed with burn-flex's own op and with [`crate::kernels::conv3d`].
#[derive(Debug, Clone, serde::Serialize)]
pub struct ConvOpBench {
    /// Which layer of the 256x512 network this shape is.
    pub layer: String,
    /// Input shape `[n, c, d, h, w]`.
    pub input: [usize; 5],
    /// Kernel shape (conv: `[co, ci, k, k, k]`; transposed: `[ci, co, k, k, k]`).
    pub kernel: [usize; 5],
    /// Stride.
    pub stride: usize,
    /// Whether this is the transposed convolution.
    pub transposed: bool,
    /// GFLOP of the forward (2 per multiply-accumulate); dX and dW cost the same each.
    pub gflop: f64,
    /// burn-flex forward, dX and dW: min / median seconds.
    pub burn_s: [[f64; 2]; 3],
    /// This crate's forward, dX and dW: min / median seconds.
    pub ours_s: [[f64; 2]; 3],
}

/// Times forward, input gradient and weight gradient of PSMNet's 3-D convolutions at the
/// 256x512 cost volume (48 x 64 x 128 at 1/4 resolution), burn-flex against [`crate::kernels::conv3d`],
/// alternating, `runs` timed runs each after one warm-up.
pub(crate) fn bench_conv_ops(runs: usize) -> Vec<ConvOpBench> {
    let mut out = Vec::new();
    for (layer, input, kernel, stride, transposed) in CONV_OP_CASES {
        let x = flex_random(input, 1);
        let w = flex_random(kernel, 2);
        let conv = ConvOptions::new([stride; 3], [1; 3], [1; 3], 1);
        let tconv = ConvTransposeOptions::new([stride; 3], [1; 3], [1; 3], [1; 3], 1);
        let y = if transposed {
            Flex::conv_transpose3d(x.clone(), w.clone(), None, tconv.clone())
        } else {
            Flex::conv3d(x.clone(), w.clone(), None, conv.clone())
        };
        let dy = flex_random(y.shape().dims::<5>(), 3);
        let ops = conv_op_pairs(&x, &w, &dy, &conv, &tconv, transposed);
        let (burn_s, ours_s) = time_op_pairs(&ops, runs);
        // Both kernel layouts hold the two channel counts in their first two dims.
        let (co, ci) = (kernel[0], kernel[1]);
        let positions: usize = if transposed {
            input[2..].iter().product()
        } else {
            y.shape().dims::<5>()[2..].iter().product()
        };
        let gflop = 2.0 * (co * ci * 27 * positions) as f64 / 1e9;
        out.push(ConvOpBench {
            layer: layer.to_string(),
            input,
            kernel,
            stride,
            transposed,
            gflop,
            burn_s,
            ours_s,
        });
    }
    out
}

/// A layer of [`bench_conv_ops`]: name, input, kernel, stride, transposed.
type ConvOpCase = (&'static str, [usize; 5], [usize; 5], usize, bool);

/// PSMNet's 3-D convolution shapes at the 256x512 cost volume.
const CONV_OP_CASES: [ConvOpCase; 6] = [
    (
        "dres0.0 64->32",
        [1, 64, 48, 64, 128],
        [32, 64, 3, 3, 3],
        1,
        false,
    ),
    (
        "dres1 32->32",
        [1, 32, 48, 64, 128],
        [32, 32, 3, 3, 3],
        1,
        false,
    ),
    (
        "hourglass conv1 32->64 s2",
        [1, 32, 48, 64, 128],
        [64, 32, 3, 3, 3],
        2,
        false,
    ),
    (
        "hourglass conv2 64->64",
        [1, 64, 24, 32, 64],
        [64, 64, 3, 3, 3],
        1,
        false,
    ),
    (
        "hourglass conv6 deconv 64->32",
        [1, 64, 24, 32, 64],
        [64, 32, 3, 3, 3],
        2,
        true,
    ),
    (
        "classif 32->1",
        [1, 32, 48, 64, 128],
        [1, 32, 3, 3, 3],
        1,
        false,
    ),
];

/// A deterministic burn-flex tensor of `shape`.
fn flex_random(shape: [usize; 5], seed: u64) -> FlexTensor {
    let n: usize = shape.iter().product();
    let values = xorshift_values(n, &mut (seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1));
    FlexTensor::from_data(TensorData::new(values, shape))
}

/// One convolution op as a timed closure.
type ConvOp<'a> = Box<dyn Fn() -> FlexTensor + 'a>;

/// The (burn, ours) pairs of forward, dX and dW. For the transposed convolution, dX is a
/// strided convolution of dY and dW a convolution weight gradient with x and dY swapped.
fn conv_op_pairs<'a>(
    x: &'a FlexTensor,
    w: &'a FlexTensor,
    dy: &'a FlexTensor,
    conv: &'a ConvOptions<3>,
    tconv: &'a ConvTransposeOptions<3>,
    transposed: bool,
) -> [(ConvOp<'a>, ConvOp<'a>); 3] {
    type M = Flex;
    let c = |t: &FlexTensor| t.clone();
    if transposed {
        return [
            (
                Box::new(move || M::conv_transpose3d(c(x), c(w), None, tconv.clone())),
                Box::new(move || M::gs_conv_transpose3d(c(x), c(w), tconv.clone())),
            ),
            (
                Box::new(move || M::conv_transpose3d_x_backward(c(w), c(dy), tconv.clone())),
                Box::new(move || M::gs_conv3d(c(dy), c(w), conv.clone())),
            ),
            (
                Box::new(move || {
                    M::conv_transpose3d_weight_backward(c(x), c(w), c(dy), tconv.clone())
                }),
                Box::new(move || M::gs_conv3d_weight_grad(c(dy), c(w), c(x), conv.clone())),
            ),
        ];
    }
    [
        (
            Box::new(move || M::conv3d(c(x), c(w), None, conv.clone())),
            Box::new(move || M::gs_conv3d(c(x), c(w), conv.clone())),
        ),
        (
            Box::new(move || M::conv3d_x_backward(c(x), c(w), c(dy), conv.clone())),
            Box::new(move || M::gs_conv3d_x_grad(c(x), c(w), c(dy), conv.clone())),
        ),
        (
            Box::new(move || M::conv3d_weight_backward(c(x), c(w), c(dy), conv.clone())),
            Box::new(move || M::gs_conv3d_weight_grad(c(x), c(w), c(dy), conv.clone())),
        ),
    ]
}

/// Min and median seconds of each pair, burn's and ours alternating `runs` times after one
/// warm-up each.
fn time_op_pairs(
    ops: &[(ConvOp<'_>, ConvOp<'_>); 3],
    runs: usize,
) -> ([[f64; 2]; 3], [[f64; 2]; 3]) {
    let time = |f: &dyn Fn() -> FlexTensor| {
        let t = Instant::now();
        let out = f();
        std::hint::black_box(out.as_slice::<f32>().map(|s| s[0]));
        t.elapsed().as_secs_f64()
    };
    let mut burn_s = [[0.0; 2]; 3];
    let mut ours_s = [[0.0; 2]; 3];
    for (i, (theirs, mine)) in ops.iter().enumerate() {
        time(theirs.as_ref());
        time(mine.as_ref());
        let (mut a, mut b) = (Vec::new(), Vec::new());
        for _ in 0..runs.max(1) {
            a.push(time(theirs.as_ref()));
            b.push(time(mine.as_ref()));
        }
        burn_s[i] = [min(&a), median(&a)];
        ours_s[i] = [min(&b), median(&b)];
    }
    (burn_s, ours_s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flop_count_matches_torch_flop_counter() {
        // Figures of the PyTorch peer (FlopCounterMode), shared/peer/bench_torch.py.
        let p = [64, 32, 16, 8];
        let g = |v, h, w| forward_flop(v, h, w, 192, p) / 1e9;
        assert!((g(Variant::Stacked, 256, 512) - 369.39).abs() < 0.01);
        assert!((g(Variant::Stacked, 384, 1248) - 1350.59).abs() < 0.01);
        assert!((g(Variant::Basic, 256, 512) - 377.54).abs() < 0.01);
        assert!((g(Variant::Basic, 384, 1248) - 1380.40).abs() < 0.01);
        // Winograd's count: every 3x3x3 stride-1 layer at 216/(64 x 27) of its products
        // where F(4, 3) tiles the volume exactly (256x512, D 192: 48 x 64 x 128 levels and
        // positions), the 2-D ones at 36/(16 x 9).
        let both = |v, h, w| {
            (
                network_flop(v, h, w, 192, p, &|_, _| false),
                network_flop(v, h, w, 192, p, &crate::kernels::conv3d::winograd::pays),
            )
        };
        let (direct, wino) = both(Variant::Basic, 256, 512);
        // Basic: dres0 (64->32, 32->32), dres1 (2x), 6 more 32->32 and the head's first
        // conv, all at 48 x 64 x 128: 11 convs, 10 of them 32->32 under Winograd, the first
        // (64->32) as two 3x1 2-D convolutions to 9 x 32 maps over 64 x 128
        // (`first_conv_of_volume`); 2-D from 64 channels, layer4's six dilated 128->128
        // (phase by phase) among the 128-channel ones.
        let v = (48 * 64 * 128) as f64;
        let a4 = (64 * 128) as f64;
        let first = 2.0 * 27.0 * v * 64.0 * 32.0 - 2.0 * (2.0 * 32.0 * 288.0 * 3.0 * a4);
        let three_d = first + 2.0 * 27.0 * v * (10.0 * 32.0 * 32.0) * (1.0 - 216.0 / (64.0 * 27.0));
        let c2 = |ci: f64, co: f64| 2.0 * 2.0 * 9.0 * a4 * ci * co * (1.0 - 36.0 / (16.0 * 9.0));
        let two_d =
            31.0 * c2(64.0, 64.0) + c2(64.0, 128.0) + 11.0 * c2(128.0, 128.0) + c2(320.0, 128.0);
        let want = three_d + two_d;
        assert!(
            ((direct - wino) - want).abs() < 1e-6 * want,
            "{direct} {wino} {want}"
        );
    }
}

/// Timing of sparsity expansion + padding + downsampling to the 1/4 grid.
#[derive(Debug, Clone, Serialize)]
pub struct ExpansionBench {
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Number of hints.
    pub hints: usize,
    /// rayon worker threads.
    pub threads: usize,
    /// Milliseconds of every run (after one warm-up).
    pub runs_ms: Vec<f64>,
    /// Fastest run, ms.
    pub min_ms: f64,
    /// Median run, ms.
    pub median_ms: f64,
    /// Fraction of the image inside a region.
    pub coverage: f64,
}

/// Times [`crate::guidance::quarter_fields`] (expansion, padding to a multiple of 16 and
/// downsampling) on `left` with `hints`.
pub(crate) fn bench_expansion(
    left: &crate::RgbImage,
    hints: &crate::guidance::SparseHints,
    config: &crate::guidance::GuidanceConfig,
    runs: usize,
) -> crate::Result<ExpansionBench> {
    let pad = crate::io::image::Padding::to_multiple(left.height, left.width, 16);
    let coverage = crate::guidance::full_fields(left, hints, config)?.region_px() as f64
        / (left.width * left.height) as f64;
    let mut runs_ms = Vec::new();
    for i in 0..=runs.max(1) {
        let t = Instant::now();
        let q = crate::guidance::quarter_fields(left, hints, config, pad)?;
        std::hint::black_box(&q);
        if i > 0 {
            runs_ms.push(t.elapsed().as_secs_f64() * 1e3);
        }
    }
    Ok(ExpansionBench {
        width: left.width,
        height: left.height,
        hints: hints.count(),
        threads: rayon::current_num_threads(),
        min_ms: min(&runs_ms),
        median_ms: median(&runs_ms),
        runs_ms,
        coverage,
    })
}

/// Guided against unguided forward on the same pair, alternating, in one run.
#[derive(Debug, Clone, Serialize)]
pub struct GuidedBench {
    /// Guidance mode.
    pub mode: crate::guidance::GuidanceMode,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// rayon worker threads.
    pub threads: usize,
    /// Seconds of every unguided run.
    pub unguided_s: Vec<f64>,
    /// Seconds of every guided run (fields, weights and forward included).
    pub guided_s: Vec<f64>,
    /// min(guided) / min(unguided).
    pub ratio_min: f64,
    /// median(guided) / median(unguided).
    pub ratio_median: f64,
    /// Seconds of the guidance work alone in each round (the guided pipeline's steps: the
    /// hints' checks, the 1/4 fields and the prior, the weight volume and its product with a
    /// volume of the network's shape), timed between
    /// the two forwards: the overhead without the noise of two 5-8 s runs on a shared machine.
    pub guidance_s: Vec<f64>,
    /// min(guidance work) / min(unguided forward).
    pub work_ratio_min: f64,
}

/// Times `predict` and `predict_guided` alternately (`runs` each, after one warm-up each), and
/// the guidance work on its own between them.
pub(crate) fn bench_guided(
    model: &crate::StereoModel,
    left: &crate::RgbImage,
    right: &crate::RgbImage,
    hints: &crate::guidance::SparseHints,
    guidance: &crate::guidance::Guidance,
    runs: usize,
) -> crate::Result<GuidedBench> {
    let (config, layer) = (&guidance.config, &guidance.layer);
    let pad = crate::io::image::Padding::to_multiple(left.height, left.width, 16);
    let levels = model.net.levels();
    let (h4, w4) = ((left.height + pad.top) / 4, (left.width + pad.right) / 4);
    let volume = Tensor::<5>::ones([1, 64, levels, h4, w4], &model.device);
    let (mut unguided_s, mut guided_s, mut guidance_s) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..=runs.max(1) {
        let t = Instant::now();
        std::hint::black_box(model.predict(left, right)?);
        let a = t.elapsed().as_secs_f64();
        let t = Instant::now();
        let checked = CheckedGuidance::check(left, hints, config, model.net.max_disp)?;
        let inputs = checked.inputs(left, pad)?;
        let hook = layer.volume_hook(&[inputs.fields], model.net.full_band(), &model.device);
        let _ = hook
            .apply(volume.clone())
            .slice(s![0..1, 0..1, 0..1, 0..1, 0..1])
            .into_data();
        std::hint::black_box(&inputs.prior);
        let c = t.elapsed().as_secs_f64();
        let t = Instant::now();
        std::hint::black_box(model.predict_guided(left, right, hints, guidance)?);
        let b = t.elapsed().as_secs_f64();
        if i > 0 {
            unguided_s.push(a);
            guided_s.push(b);
            guidance_s.push(c);
        }
    }
    Ok(GuidedBench {
        mode: config.mode,
        width: left.width,
        height: left.height,
        threads: rayon::current_num_threads(),
        ratio_min: min(&guided_s) / min(&unguided_s),
        ratio_median: median(&guided_s) / median(&unguided_s),
        work_ratio_min: min(&guidance_s) / min(&unguided_s),
        unguided_s,
        guided_s,
        guidance_s,
    })
}

/// Timing of one supervised training step (forward of the three heads, backward, Adam).
#[derive(Debug, Clone, Serialize)]
pub struct TrainStepBench {
    /// Input height.
    pub height: usize,
    /// Input width.
    pub width: usize,
    /// Disparity levels.
    pub max_disp: usize,
    /// rayon worker threads.
    pub threads: usize,
    /// Seconds of every timed step (after one warm-up step).
    pub runs_s: Vec<f64>,
    /// Fastest step.
    pub min_s: f64,
    /// Median step.
    pub median_s: f64,
    /// Peak RSS of the process during the steps, MiB.
    pub peak_rss_mib: Option<f64>,
}

/// Times `runs` training steps of the stacked hourglass at `h x w` (random weights, a
/// pseudo-random pair, constant ground truth), after one warm-up step.
pub(crate) fn bench_train_step(
    h: usize,
    w: usize,
    max_disp: usize,
    runs: usize,
) -> crate::Result<TrainStepBench> {
    use burn::optim::{AdamConfig, GradientsParams};
    let device = Device::flex().autodiff();
    let mut net = crate::PsmNetConfig::new()
        .with_max_disp(max_disp)
        .init(&device)?;
    let mut optim = AdamConfig::new().init();
    let data: Vec<f32> = (0..3 * h * w)
        .map(|i| ((i * 7919 % 1000) as f32 / 500.0) - 1.0)
        .collect();
    let left = Tensor::<4>::from_data(TensorData::new(data, [1, 3, h, w]), &device);
    let right = Tensor::cat(
        vec![
            left.clone().slice(s![.., .., .., 8..]),
            left.clone().slice(s![.., .., .., ..8]),
        ],
        3,
    );
    let gt = Tensor::<3>::full([1, h, w], 8.0, &device);
    reset_peak_rss();
    let mut runs_s = Vec::new();
    for i in 0..=runs.max(1) {
        let t = Instant::now();
        let preds = net.forward_train(left.clone(), right.clone());
        let loss = crate::train::loss::supervised_loss(&preds, gt.clone(), max_disp);
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = optim.step(1e-4, net, grads);
        let _ = net.feature_extraction.firstconv[0]
            .conv
            .weight
            .val()
            .into_data();
        if i > 0 {
            runs_s.push(t.elapsed().as_secs_f64());
        }
    }
    Ok(TrainStepBench {
        height: h,
        width: w,
        max_disp,
        threads: rayon::current_num_threads(),
        min_s: min(&runs_s),
        median_s: median(&runs_s),
        runs_s,
        peak_rss_mib: peak_rss_mib(),
    })
}

/// One PSMNet convolution timed with the direct kernel and with Winograd (fp32).
#[derive(Debug, Clone, serde::Serialize)]
pub struct WinogradBench {
    /// Which layer of the 256x512 network this shape is.
    pub layer: String,
    /// Input shape `[n, c, d, h, w]` (depth 1: a 2-D convolution).
    pub input: [usize; 5],
    /// Kernel shape `[co, ci, kd, 3, 3]`.
    pub kernel: [usize; 5],
    /// GFLOP of the direct convolution (2 per multiply-accumulate).
    pub gflop: f64,
    /// Direct kernel: min / median seconds.
    pub direct_s: [f64; 2],
    /// Winograd in each tile, F(2, 3) then F(4, 3).
    pub tiles: Vec<WinogradTileBench>,
}

/// One Winograd tile on one layer of [`WinogradBench`].
#[derive(Debug, Clone, Serialize)]
pub struct WinogradTileBench {
    /// `"F2"` (F(2x2x2, 3x3x3) / F(2x2, 3x3)) or `"F4"` (F(4x4x4, 3x3x3) / F(4x4, 3x3)).
    pub tile: String,
    /// Min / median seconds.
    pub seconds: [f64; 2],
    /// Winograd / direct, min and median.
    pub ratio: [f64; 2],
    /// Largest |Winograd - direct| over the output, relative to the largest |direct|.
    pub max_rel_diff: f64,
}

/// Times the fp32 stride-1 3x3 convolutions of PSMNet at 256x512 (the aggregation's 3x3x3
/// ones at 1/4, 1/8 and 1/16 resolution, the feature extractor's 3x3 ones at 1/2 and 1/4)
/// with the direct kernel and with Winograd, alternating, `runs` timed runs each after one
/// warm-up. Empty where the direct kernel does not run (no AVX2).
pub(crate) fn bench_winograd(runs: usize) -> Vec<WinogradBench> {
    if !crate::kernels::conv3d::direct::available() {
        return Vec::new();
    }
    WINOGRAD_CASES
        .into_iter()
        .map(|(layer, input, co, dil)| bench_winograd_layer(layer, input, co, dil, runs))
        .collect()
}

/// The layers of [`bench_winograd`]: name, input, output channels, dilation in h and w.
const WINOGRAD_CASES: [(&str, [usize; 5], usize, usize); 10] = [
    ("dres0.0 64->32", [1, 64, 48, 64, 128], 32, 1),
    ("dres1 32->32", [1, 32, 48, 64, 128], 32, 1),
    ("hourglass conv2 64->64", [1, 64, 24, 32, 64], 64, 1),
    ("hourglass conv4 64->64", [1, 64, 12, 16, 32], 64, 1),
    ("hourglass conv4 at 384x1248", [1, 64, 12, 24, 78], 64, 1),
    ("features layer1 32->32 (2-D)", [2, 32, 1, 128, 256], 32, 1),
    ("features layer2 64->64 (2-D)", [2, 64, 1, 64, 128], 64, 1),
    (
        "features layer3 128->128 (2-D)",
        [2, 128, 1, 64, 128],
        128,
        1,
    ),
    (
        "features layer4 128->128 dil2 (2-D)",
        [2, 128, 1, 64, 128],
        128,
        2,
    ),
    (
        "features lastconv 320->128 (2-D)",
        [2, 320, 1, 64, 128],
        128,
        1,
    ),
];

/// One layer of [`bench_winograd`]: the direct kernel and each tile alternating `runs`
/// times, and each tile's largest difference from the direct output relative to its
/// largest magnitude.
fn bench_winograd_layer(
    layer: &str,
    input: [usize; 5],
    co: usize,
    dil: usize,
    runs: usize,
) -> WinogradBench {
    use crate::kernels::conv3d::{direct, winograd, Geometry};
    use crate::kernels::cpu::Isa;
    let kd = if input[2] == 1 { 1 } else { 3 };
    let kernel = [co, input[1], kd, 3, 3];
    let options = ConvOptions::new([1; 3], [kd / 2, dil, dil], [1, dil, dil], 1);
    let g = Geometry::of_conv(input, kernel, &options).expect("a PSMNet layer");
    let mut state = 0x2545_F491_4F6C_DD1Du64;
    let x = xorshift_values(input.iter().product(), &mut state);
    let w = xorshift_values(kernel.iter().product(), &mut state);
    let timed = |f: &dyn Fn() -> Vec<f32>| {
        let t = Instant::now();
        let y = f();
        (t.elapsed().as_secs_f64(), y)
    };
    let tiles = [winograd::Tile::F2, winograd::Tile::F4];
    let run_direct = || direct::conv3d_forward_direct(&g, &x, &w, None);
    let run = |t| winograd::conv3d_forward_winograd_tile(Isa::Avx2, t, &g, &x, &w, None);
    let (_, a) = timed(&run_direct);
    let scale = a.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-30);
    let max_rel = tiles.map(|t| {
        let diff = a
            .iter()
            .zip(&run(t))
            .fold(0f32, |m, (p, q)| m.max((p - q).abs()));
        (diff / scale) as f64
    });
    let mut d = Vec::new();
    let mut wi = vec![Vec::new(); tiles.len()];
    for _ in 0..runs.max(1) {
        d.push(timed(&run_direct).0);
        for (times, &t) in wi.iter_mut().zip(&tiles) {
            times.push(timed(&|| run(t)).0);
        }
    }
    let direct_s = [min(&d), median(&d)];
    let tile_bench = |((t, times), max_rel_diff): ((&winograd::Tile, &Vec<f64>), f64)| {
        let seconds = [min(times), median(times)];
        WinogradTileBench {
            tile: format!("{t:?}"),
            seconds,
            ratio: [seconds[0] / direct_s[0], seconds[1] / direct_s[1]],
            max_rel_diff,
        }
    };
    WinogradBench {
        layer: layer.into(),
        input,
        kernel,
        gflop: 2.0 * (g.co * g.rows() * g.out_len() * g.n) as f64 / 1e9,
        direct_s,
        tiles: tiles.iter().zip(&wi).zip(max_rel).map(tile_bench).collect(),
    }
}
