//! Training BatchNorm (the batch's own statistics) in fused passes, with its backward, plugged
//! into burn as a backend extension on Flex.
//!
//! Why: burn's `batch_norm_train` is composed of tensor ops (a mean, a centred square and
//! its mean, then normalise, scale and shift, each a pass over the volume and most a new
//! one), and so is its backward (about a dozen passes). Most of PSMNet's BatchNorms sit
//! on 3-D volumes of 32 x 48 x 64 x 128 values at 256x512; with the convolutions on the AMX tiles they
//! were the largest remaining part of a bf16 training step (`perf` of `bench --train
//! --precision bf16`, 2-core Sapphire Rapids, 2026-12-17, `docs/results/amx_dw/`: BatchNorm forward and backward ~18 % of the samples).
//!
//! How: [`channel_stats`] reads each channel twice (mean, then the centred squares, in f64);
//! [`normalize`] writes `act(x * a + b)` in one pass; the backward reads `x` and the output
//! gradient once for the two per-channel sums and once more to write the input gradient,
//! which is affine in them per channel. ReLU after the BatchNorm (PSMNet's `convbn + ReLU`)
//! is fused both ways: the backward recomputes the mask from `x` instead of keeping the
//! output.
//!
//! Decisions: the variance is the biased one, and the running statistics are updated with
//! it, as burn's `BatchNorm` does (this path must train the same network as burn's); sums
//! are f64 (burn's are f32 means), so results differ from burn's in the last bits only
//! (tested in `tests`). Only f32 Flex tensors under autodiff come here ([`batch_norm_train`]);
//! everything else keeps burn's module.

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::flex::FlexTensor;
use burn::backend::tensor::FloatTensor;
use burn::backend::TensorMetadata;
use burn::backend::{
    backend_extension, Autodiff, AutodiffBackend, Backend, Dispatch, DispatchDevice, Flex,
};
use burn::nn::BatchNorm;
use burn::prelude::*;
use burn::tensor::DType;
use rayon::prelude::*;

use super::conv3d::flex_f32;

/// The arguments of a fused training BatchNorm besides its tensors.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) struct NormArgs {
    /// Added to the variance before the square root.
    pub(crate) epsilon: f64,
    /// Whether a ReLU follows (fused).
    pub(crate) relu: bool,
}

/// `act(bn(x))` for a BatchNorm in training (batch statistics, running statistics updated as
/// burn's `BatchNorm::forward` does), in fused passes where `x` is an f32 Flex tensor under
/// autodiff and the layer trains; `None` elsewhere (the caller runs burn's module).
pub(crate) fn batch_norm_train<const D: usize>(
    bn: &BatchNorm,
    x: &Tensor<D>,
    relu: bool,
) -> Option<Tensor<D>> {
    let device = x.device();
    let flex = matches!(
        device.clone().inner().as_dispatch(),
        DispatchDevice::Flex(_)
    );
    if !(device.is_autodiff() && bn.training.is_enabled() && flex && x.dtype() == DType::F32) {
        return None;
    }
    let channels = x.dims()[1];
    let stats = Tensor::<2>::from_dispatch(<Dispatch as BatchNormOps>::gs_bn_stats(
        x.clone().into_dispatch(),
    ));
    let mean = stats.clone().slice([0..1, 0..channels]).reshape([channels]);
    let variance = stats.clone().slice([1..2, 0..channels]).reshape([channels]);
    let m = bn.momentum;
    let running_mean = bn.running_mean.value_sync().to_device(&device);
    let running_var = bn.running_var.value_sync().to_device(&device);
    let running_mean = running_mean
        .mul_scalar(1.0 - m)
        .add(mean.detach().mul_scalar(m));
    let running_var = running_var
        .mul_scalar(1.0 - m)
        .add(variance.detach().mul_scalar(m));
    bn.running_mean.update(running_mean.detach());
    bn.running_var.update(running_var.detach());
    let args = NormArgs {
        epsilon: bn.epsilon,
        relu,
    };
    Some(Tensor::from_dispatch(
        <Dispatch as BatchNormOps>::gs_bn_train(
            x.clone().into_dispatch(),
            bn.gamma.val().into_dispatch(),
            bn.beta.val().into_dispatch(),
            stats.into_dispatch(),
            args,
        ),
    ))
}

/// Backend operations behind [`batch_norm_train`]: Flex runs the kernels of this module,
/// autodiff over it records [`BatchNormBackward`]; other backends are not routed here.
#[backend_extension(Flex, Autodiff)]
pub(crate) trait BatchNormOps: Backend {
    /// Per-channel mean and biased variance of `x` `[n, c, ...]` as `[2, c]` (means, then
    /// variances); not differentiated (the backward of [`BatchNormOps::gs_bn_train`]
    /// accounts for them).
    fn gs_bn_stats(x: FloatTensor<Self>) -> FloatTensor<Self>;

    /// `act((x - mean) / sqrt(var + eps) * gamma + beta)` per channel, `stats` from
    /// [`BatchNormOps::gs_bn_stats`] of the same `x`.
    fn gs_bn_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        stats: FloatTensor<Self>,
        args: NormArgs,
    ) -> FloatTensor<Self>;

    /// Gradients of [`BatchNormOps::gs_bn_train`] (the statistics as functions of `x`) with
    /// respect to `x`, `gamma` and `beta`, given the gradient of its output.
    fn gs_bn_train_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        stats: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        args: NormArgs,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>);
}

/// `(items, channels, values per channel and item)` of a tensor `[n, c, ...]`.
fn layout(t: &FlexTensor) -> (usize, usize, usize) {
    let dims = t.shape().to_vec();
    assert!(dims.len() >= 2, "BatchNorm input of rank {}", dims.len());
    (dims[0], dims[1], dims[2..].iter().product())
}

/// The values of a Flex tensor [`batch_norm_train`] routed here (f32 only).
fn values(t: &FlexTensor) -> std::borrow::Cow<'_, [f32]> {
    flex_f32(t).expect("batch_norm_train routes only f32 tensors to BatchNormOps")
}

fn flex(values: Vec<f32>, shape: Vec<usize>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(values, shape))
}

impl BatchNormOps for Flex {
    fn gs_bn_stats(x: FlexTensor) -> FlexTensor {
        let (n, c, len) = layout(&x);
        flex(channel_stats(&values(&x), n, c, len), vec![2, c])
    }

    fn gs_bn_train(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        stats: FlexTensor,
        args: NormArgs,
    ) -> FlexTensor {
        let ((n, c, len), shape) = (layout(&x), x.shape().to_vec());
        let maps = affine_maps(
            &values(&gamma),
            &values(&beta),
            &values(&stats),
            args.epsilon,
        );
        flex(normalize(&values(&x), n, c, len, &maps, args.relu), shape)
    }

    fn gs_bn_train_backward(
        x: FlexTensor,
        gamma: FlexTensor,
        beta: FlexTensor,
        stats: FlexTensor,
        output_grad: FlexTensor,
        args: NormArgs,
    ) -> (FlexTensor, FlexTensor, FlexTensor) {
        let ((n, c, len), shape) = (layout(&x), x.shape().to_vec());
        let (gamma, stats) = (values(&gamma), values(&stats));
        let maps = affine_maps(&gamma, &values(&beta), &stats, args.epsilon);
        let (dx, dgamma, dbeta) = normalize_backward(
            &values(&x),
            &values(&output_grad),
            (n, c, len),
            &maps,
            &stats[..c],
            args.relu,
        );
        (flex(dx, shape), flex(dgamma, vec![c]), flex(dbeta, vec![c]))
    }
}

/// Backward step of [`BatchNormOps::gs_bn_train`] under autodiff: keeps the input (as
/// burn's BatchNorm does), the parameters and the `[2, c]` statistics.
#[derive(Debug)]
struct BatchNormBackward;

impl<B: BatchNormOps> Backward<B, 3> for BatchNormBackward {
    type State = (NodeId, NodeId, NodeId, FloatTensor<B>, NormArgs);

    fn backward(
        self,
        ops: Ops<Self::State, 3>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_gamma, node_beta] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x_state, gamma_state, beta_state, stats, args) = ops.state;
        let x = checkpointer.retrieve_node_output::<FloatTensor<B>>(x_state);
        let gamma = checkpointer.retrieve_node_output::<FloatTensor<B>>(gamma_state);
        let beta = checkpointer.retrieve_node_output::<FloatTensor<B>>(beta_state);
        let (dx, dgamma, dbeta) = B::gs_bn_train_backward(x, gamma, beta, stats, grad, args);
        for (node, g) in [(node_x, dx), (node_gamma, dgamma), (node_beta, dbeta)] {
            if let Some(node) = node {
                grads.register::<B>(node.id, g);
            }
        }
    }
}

impl<B: Backend + BatchNormOps, C: CheckpointStrategy> BatchNormOps for Autodiff<B, C> {
    fn gs_bn_stats(x: FloatTensor<Self>) -> FloatTensor<Self> {
        <Self as AutodiffBackend>::from_inner(B::gs_bn_stats(x.into_primitive()))
    }

    fn gs_bn_train(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        stats: FloatTensor<Self>,
        args: NormArgs,
    ) -> FloatTensor<Self> {
        let stats = stats.into_primitive();
        match BatchNormBackward
            .prepare::<C>([x.node(), gamma.node(), beta.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let gamma_state = prep.checkpoint(&gamma);
                let beta_state = prep.checkpoint(&beta);
                let out = B::gs_bn_train(
                    x.into_primitive(),
                    gamma.into_primitive(),
                    beta.into_primitive(),
                    stats.clone(),
                    args,
                );
                prep.finish((x_state, gamma_state, beta_state, stats, args), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::gs_bn_train(
                x.into_primitive(),
                gamma.into_primitive(),
                beta.into_primitive(),
                stats,
                args,
            )),
        }
    }

    fn gs_bn_train_backward(
        x: FloatTensor<Self>,
        gamma: FloatTensor<Self>,
        beta: FloatTensor<Self>,
        stats: FloatTensor<Self>,
        output_grad: FloatTensor<Self>,
        args: NormArgs,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        // Not differentiated again (no second-order training here): untracked results.
        let (dx, dgamma, dbeta) = B::gs_bn_train_backward(
            x.into_primitive(),
            gamma.into_primitive(),
            beta.into_primitive(),
            stats.into_primitive(),
            output_grad.into_primitive(),
            args,
        );
        (
            <Self as AutodiffBackend>::from_inner(dx),
            <Self as AutodiffBackend>::from_inner(dgamma),
            <Self as AutodiffBackend>::from_inner(dbeta),
        )
    }
}

/// The `K` sums over `k` of `f(x[k], y[k])` in f64, 8 lanes each (vectorised): one read of
/// both slices for all `K` sums.
fn sums_f64<const K: usize>(x: &[f32], y: &[f32], f: impl Fn(f32, f32) -> [f64; K]) -> [f64; K] {
    assert_eq!(x.len(), y.len(), "BatchNorm sums: lengths");
    let mut acc = [[0f64; 8]; K];
    let (xs, ys) = (x.chunks_exact(8), y.chunks_exact(8));
    let (xr, yr) = (xs.remainder(), ys.remainder());
    for (cx, cy) in xs.zip(ys) {
        for i in 0..8 {
            for (a, v) in acc.iter_mut().zip(f(cx[i], cy[i])) {
                a[i] += v;
            }
        }
    }
    let mut out = acc.map(|a| a.iter().sum::<f64>());
    for (&u, &v) in xr.iter().zip(yr) {
        for (o, t) in out.iter_mut().zip(f(u, v)) {
            *o += t;
        }
    }
    out
}

/// Per-channel mean and biased variance of `x` (`[n][c][len]`), as `[means.., variances..]`:
/// two reads of each channel (the mean, then the centred squares), sums in f64.
pub(crate) fn channel_stats(x: &[f32], n: usize, c: usize, len: usize) -> Vec<f32> {
    assert_eq!(x.len(), n * c * len, "BatchNorm statistics: input size");
    let count = (n * len).max(1) as f64;
    let rows = |ch: usize| (0..n).map(move |i| &x[(i * c + ch) * len..][..len]);
    let per: Vec<(f32, f32)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let mean = rows(ch)
                .map(|r| sums_f64(r, r, |v, _| [v as f64])[0])
                .sum::<f64>()
                / count;
            let var = rows(ch)
                .map(|r| sums_f64(r, r, |v, _| [(v as f64 - mean).powi(2)])[0])
                .sum::<f64>()
                / count;
            (mean as f32, var as f32)
        })
        .collect();
    per.iter()
        .map(|p| p.0)
        .chain(per.iter().map(|p| p.1))
        .collect()
}

/// Per channel, the affine map of the BatchNorm, `bn(x) = a x + b` with
/// `a = gamma / sqrt(var + eps)`, `b = beta - mean a`, and `1 / sqrt(var + eps)`.
fn affine_maps(gamma: &[f32], beta: &[f32], stats: &[f32], epsilon: f64) -> Vec<[f32; 3]> {
    let c = gamma.len();
    assert!(
        beta.len() == c && stats.len() == 2 * c,
        "BatchNorm: parameter sizes"
    );
    (0..c)
        .map(|ch| {
            let inv_std = 1.0 / (stats[c + ch] as f64 + epsilon).sqrt();
            let a = gamma[ch] as f64 * inv_std;
            let b = beta[ch] as f64 - stats[ch] as f64 * a;
            [a as f32, b as f32, inv_std as f32]
        })
        .collect()
}

/// `act(a x + b)` per channel of `x` (`[n][c][len]`), `maps` from [`affine_maps`].
fn normalize(x: &[f32], n: usize, c: usize, len: usize, maps: &[[f32; 3]], relu: bool) -> Vec<f32> {
    assert_eq!(x.len(), n * c * len, "BatchNorm: input size");
    let mut out = vec![0f32; x.len()];
    out.par_chunks_mut(len.max(1))
        .zip(x.par_chunks(len.max(1)))
        .enumerate()
        .for_each(|(row, (dst, src))| {
            let [a, b, _] = maps[row % c];
            // Not `max`: it would turn a NaN (a diverged run) into 0, hiding the divergence.
            for (o, &v) in dst.iter_mut().zip(src) {
                let y = v * a + b;
                *o = if relu && y < 0.0 { 0.0 } else { y };
            }
        });
    out
}

/// The gradients `(dx, dgamma, dbeta)` of [`normalize`] with batch statistics, `means` the
/// per-channel means, given the output gradient `dy`: with `g` the output gradient through
/// the ReLU's mask and `xhat = (x - mean) / std`, `dbeta = sum g`, `dgamma = sum g xhat` and
/// `dx = gamma / std (g - mean(g) - xhat mean(g xhat))`, affine in `g` and `x` per channel.
fn normalize_backward(
    x: &[f32],
    dy: &[f32],
    (n, c, len): (usize, usize, usize),
    maps: &[[f32; 3]],
    means: &[f32],
    relu: bool,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    assert!(
        x.len() == n * c * len && dy.len() == x.len(),
        "BatchNorm backward: sizes"
    );
    let count = (n * len).max(1) as f64;
    // The output gradient through the ReLU: zero where `a x + b <= 0` (as the forward).
    let masked =
        move |[a, b, _]: [f32; 3], x: f32, g: f32| if relu && x * a + b <= 0.0 { 0.0 } else { g };
    let sums: Vec<(f64, f64)> = (0..c)
        .into_par_iter()
        .map(|ch| {
            let (map, mean) = (maps[ch], means[ch]);
            let (mut sg, mut sgx) = (0f64, 0f64);
            for i in 0..n {
                let at = (i * c + ch) * len;
                // Both sums in one read of the row.
                let [g, gx] = sums_f64(&x[at..at + len], &dy[at..at + len], |xv, g| {
                    let g = masked(map, xv, g);
                    [g as f64, (g * (xv - mean)) as f64]
                });
                sg += g;
                sgx += gx;
            }
            (sg, sgx)
        })
        .collect();
    let dbeta: Vec<f32> = sums.iter().map(|s| s.0 as f32).collect();
    let dgamma: Vec<f32> = sums
        .iter()
        .zip(maps)
        .map(|(s, m)| (s.1 * m[2] as f64) as f32)
        .collect();
    // dx = a g + k0 + k1 x per channel.
    let consts: Vec<[f32; 2]> = (0..c)
        .map(|ch| {
            let (a, inv_std) = (maps[ch][0] as f64, maps[ch][2] as f64);
            let (sg, sgx) = sums[ch];
            let k1 = -a * inv_std * inv_std * sgx / count;
            let k0 = -a * sg / count - k1 * means[ch] as f64;
            [k0 as f32, k1 as f32]
        })
        .collect();
    let mut dx = vec![0f32; x.len()];
    dx.par_chunks_mut(len.max(1))
        .enumerate()
        .for_each(|(row, dst)| {
            let ch = row % c;
            let (map, [k0, k1]) = (maps[ch], consts[ch]);
            let at = row * len;
            for ((o, &xv), &g) in dst.iter_mut().zip(&x[at..at + len]).zip(&dy[at..at + len]) {
                *o = map[0] * masked(map, xv, g) + k0 + k1 * xv;
            }
        });
    (dx, dgamma, dbeta)
}

#[cfg(test)]
mod tests {
    use super::*;
    use burn::nn::BatchNormConfig;
    use burn::tensor::Distribution;

    /// Output, input gradient, gamma and beta gradients and the updated running statistics
    /// of one training step of `bn` (`relu` after it), fused or through burn's module.
    fn step<const D: usize>(
        bn: &BatchNorm,
        x: &Tensor<D>,
        weight: &Tensor<D>,
        relu: bool,
        fused: bool,
    ) -> [Vec<f32>; 6] {
        let x = x.clone().require_grad();
        let y = if fused {
            batch_norm_train(bn, &x, relu).expect("Flex autodiff f32 takes the fused path")
        } else {
            let y = bn.forward(x.clone());
            if relu {
                burn::tensor::activation::relu(y)
            } else {
                y
            }
        };
        let grads = (y.clone() * weight.clone()).sum().backward();
        let v = |t: Tensor<1>| t.to_data().try_into_vec::<f32>().unwrap();
        let flat = |t: Tensor<D>| t.to_data().try_into_vec::<f32>().unwrap();
        [
            flat(y),
            flat(x.grad(&grads).expect("dx")),
            v(bn.gamma.val().grad(&grads).expect("dgamma")),
            v(bn.beta.val().grad(&grads).expect("dbeta")),
            v(bn.running_mean.value_sync()),
            v(bn.running_var.value_sync()),
        ]
    }

    fn check<const D: usize>(shape: [usize; D]) {
        let device = Device::flex().autodiff();
        let c = shape[1];
        for relu in [false, true] {
            // Offset and scaled per channel, so that the statistics matter.
            let x = Tensor::<D>::random(shape, Distribution::Normal(3.0, 2.0), &device);
            let weight = Tensor::<D>::random(shape, Distribution::Uniform(-1.0, 1.0), &device);
            let init = || {
                let mut bn = BatchNormConfig::new(c).init(&device);
                let gamma: Vec<f32> = (0..c).map(|i| 0.5 + i as f32 * 0.25).collect();
                let beta: Vec<f32> = (0..c).map(|i| i as f32 * 0.5 - 1.0).collect();
                bn.gamma = burn::module::Param::from_tensor(Tensor::from_floats(
                    gamma.as_slice(),
                    &device,
                ));
                bn.beta =
                    burn::module::Param::from_tensor(Tensor::from_floats(beta.as_slice(), &device));
                bn
            };
            let (ours, theirs) = (init(), init());
            let got = step(&ours, &x, &weight, relu, true);
            let want = step(&theirs, &x, &weight, relu, false);
            let names = [
                "output",
                "dx",
                "dgamma",
                "dbeta",
                "running mean",
                "running var",
            ];
            for ((name, g), w) in names.iter().zip(&got).zip(&want) {
                assert_eq!(g.len(), w.len(), "{name}");
                let scale = w.iter().fold(0f32, |m, v| m.max(v.abs()));
                let diff = g.iter().zip(w).fold(0f32, |m, (a, b)| m.max((a - b).abs()));
                assert!(scale > 1e-3, "{shape:?} relu {relu}: {name} is trivial");
                assert!(
                    diff <= 1e-4 * scale.max(1.0),
                    "{shape:?} relu {relu}: {name} max diff {diff} of {scale}"
                );
            }
            if relu {
                assert!(got[0].contains(&0.0), "the ReLU clips");
            }
        }
    }

    #[test]
    fn fused_training_batch_norm_equals_burns_module() {
        // 3-D (PSMNet's cost volume layers, batch 2) and 2-D (the feature extractor), rows
        // not a multiple of the 8 lanes.
        check([2, 3, 4, 5, 7]);
        check([1, 5, 9, 13]);
        // A NaN (a diverged run) stays NaN through the fused ReLU: `max` would hide it.
        let device = Device::flex().autodiff();
        let mut v = vec![0.5f32; 2 * 3 * 4];
        v[5] = f32::NAN;
        let x = Tensor::<4>::from_data(TensorData::new(v, [1, 2, 3, 4]), &device);
        let bn = BatchNormConfig::new(2).init(&device);
        let y = batch_norm_train(&bn, &x, true).unwrap();
        let y = y.to_data().try_into_vec::<f32>().unwrap();
        assert!(y[..12].iter().all(|v| v.is_nan()), "{y:?}");
        assert!(y[12..].iter().all(|v| v.is_finite()), "{y:?}");
        // Not Flex autodiff: not routed here.
        let plain = Tensor::<4>::zeros([1, 2, 3, 3], &Device::flex());
        let bn = BatchNormConfig::new(2).init(&Device::flex());
        assert!(batch_norm_train(&bn, &plain, false).is_none());
    }
}
