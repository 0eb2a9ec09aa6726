//! PSMNet feature extraction (SPEC §1, official `submodule.feature_extraction`): a residual
//! CNN to 1/4 resolution followed by spatial pyramid pooling (SPP). Weights are shared by the
//! left and the right image.

use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::pool::{AvgPool2d, AvgPool2dConfig};
use burn::prelude::*;

use crate::net::layers::{psm_init, ConvBn2d};
use crate::net::regression::resize_bilinear;

/// Residual block `conv2(relu(conv1(x))) + downsample(x)`.
///
/// SPEC gotcha: there is **no ReLU after the residual add** (official `BasicBlock`).
#[derive(Module, Debug)]
pub struct BasicBlock {
    /// convbn + ReLU (torch `conv1.0`).
    pub conv1: ConvBn2d,
    /// convbn (torch `conv2`).
    pub conv2: ConvBn2d,
    /// 1x1 conv + BN on the skip path when the shape changes (torch `downsample`).
    pub downsample: Option<ConvBn2d>,
}

impl BasicBlock {
    fn new(
        cin: usize,
        cout: usize,
        stride: usize,
        dilation: usize,
        with_downsample: bool,
        device: &Device,
    ) -> Self {
        Self {
            conv1: ConvBn2d::new(cin, cout, 3, stride, 1, dilation, device),
            conv2: ConvBn2d::new(cout, cout, 3, 1, 1, dilation, device),
            downsample: with_downsample.then(|| ConvBn2d::new(cin, cout, 1, stride, 0, 1, device)),
        }
    }

    /// Forward pass of the block.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let out = self.conv1.forward_relu(x.clone());
        let skip = match &self.downsample {
            Some(d) => d.forward(x),
            None => x,
        };
        self.conv2.forward_fused(out, Some(skip), false)
    }
}

/// Builds `_make_layer`: `blocks` residual blocks, the first one with stride and a 1x1
/// downsample when the stride or the channel count changes.
fn make_layer(
    cin: usize,
    cout: usize,
    blocks: usize,
    stride: usize,
    dilation: usize,
    device: &Device,
) -> Vec<BasicBlock> {
    let mut layer = vec![BasicBlock::new(
        cin,
        cout,
        stride,
        dilation,
        stride != 1 || cin != cout,
        device,
    )];
    for _ in 1..blocks {
        layer.push(BasicBlock::new(cout, cout, 1, dilation, false, device));
    }
    layer
}

/// One SPP branch: AvgPool2d(k, stride k), 1x1 convbn 128->32 + ReLU, bilinear upsampling
/// back to the 1/4 map (torch `branchN`: the pool is index 0, the convbn index 1).
#[derive(Module, Debug)]
pub struct SppBranch {
    /// The pooling window (kernel = stride).
    pub pool: AvgPool2d,
    /// 1x1 convbn 128 -> 32 (torch `branchN.1`).
    pub conv: ConvBn2d,
}

impl SppBranch {
    fn new(pool: usize, device: &Device) -> Self {
        Self {
            pool: AvgPool2dConfig::new([pool, pool])
                .with_strides([pool, pool])
                .init(),
            conv: ConvBn2d::new(128, 32, 1, 1, 0, 1, device),
        }
    }

    fn forward(&self, x: Tensor<4>, size: [usize; 2], align_corners: bool) -> Tensor<4> {
        let y = self.conv.forward_relu(self.pool.forward(x));
        resize_bilinear(y, size, align_corners)
    }
}

/// `lastconv`: convbn 3x3 320->128 + ReLU, then a plain 1x1 Conv2d 128->32 (no bias, no BN).
#[derive(Module, Debug)]
pub struct LastConv {
    /// convbn 320 -> 128 (torch `lastconv.0`).
    pub convbn: ConvBn2d,
    /// 1x1 conv 128 -> 32 (torch `lastconv.2`).
    pub conv: Conv2d,
}

/// The shared feature extractor: image `[B, 3, H, W]` -> features `[B, 32, H/4, W/4]`.
#[derive(Module, Debug)]
pub struct FeatureExtraction {
    /// Three convbn + ReLU, the first with stride 2 (torch `firstconv.{0,2,4}`).
    pub firstconv: Vec<ConvBn2d>,
    /// 3 blocks 32->32 at 1/2.
    pub layer1: Vec<BasicBlock>,
    /// 16 blocks 32->64, stride 2 (`output_raw`, 1/4).
    pub layer2: Vec<BasicBlock>,
    /// 3 blocks 64->128.
    pub layer3: Vec<BasicBlock>,
    /// 3 blocks 128->128 with dilation 2 (`output_skip`).
    pub layer4: Vec<BasicBlock>,
    /// SPP branch with the largest pool (default 64).
    pub branch1: SppBranch,
    /// SPP branch (default pool 32).
    pub branch2: SppBranch,
    /// SPP branch (default pool 16).
    pub branch3: SppBranch,
    /// SPP branch with the smallest pool (default 8).
    pub branch4: SppBranch,
    /// Fusion of the 320 concatenated channels into 32 features.
    pub lastconv: LastConv,
    /// Bilinear SPP upsampling convention (see [`crate::PsmNetConfig::align_corners`]).
    pub align_corners: bool,
}

impl FeatureExtraction {
    /// Builds the extractor with SPP pools `[branch1, branch2, branch3, branch4]`
    /// (official: `[64, 32, 16, 8]`).
    pub fn new(spp_pools: [usize; 4], align_corners: bool, device: &Device) -> Self {
        Self {
            firstconv: vec![
                ConvBn2d::new(3, 32, 3, 2, 1, 1, device),
                ConvBn2d::new(32, 32, 3, 1, 1, 1, device),
                ConvBn2d::new(32, 32, 3, 1, 1, 1, device),
            ],
            layer1: make_layer(32, 32, 3, 1, 1, device),
            layer2: make_layer(32, 64, 16, 2, 1, device),
            layer3: make_layer(64, 128, 3, 1, 1, device),
            layer4: make_layer(128, 128, 3, 1, 2, device),
            branch1: SppBranch::new(spp_pools[0], device),
            branch2: SppBranch::new(spp_pools[1], device),
            branch3: SppBranch::new(spp_pools[2], device),
            branch4: SppBranch::new(spp_pools[3], device),
            lastconv: LastConv {
                convbn: ConvBn2d::new(320, 128, 3, 1, 1, 1, device),
                conv: Conv2dConfig::new([128, 32], [1, 1])
                    .with_bias(false)
                    .with_initializer(psm_init(1, 32))
                    .init(device),
            },
            align_corners,
        }
    }

    /// Image `[B, 3, H, W]` (ImageNet-normalised) -> features `[B, 32, H/4, W/4]`.
    pub fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let mut out = x;
        for c in &self.firstconv {
            out = c.forward_relu(out);
        }
        for b in &self.layer1 {
            out = b.forward(out);
        }
        let mut raw = out;
        for b in &self.layer2 {
            raw = b.forward(raw);
        }
        let mut skip = raw.clone();
        for b in self.layer3.iter().chain(&self.layer4) {
            skip = b.forward(skip);
        }
        let [_, _, h, w] = skip.dims();
        let ac = self.align_corners;
        // Concatenation order of the official code: raw, skip, branch4, branch3, branch2, branch1.
        let b4 = self.branch4.forward(skip.clone(), [h, w], ac);
        let b3 = self.branch3.forward(skip.clone(), [h, w], ac);
        let b2 = self.branch2.forward(skip.clone(), [h, w], ac);
        let b1 = self.branch1.forward(skip.clone(), [h, w], ac);
        let cat = crate::net::layers::cat_channels(vec![raw, skip, b4, b3, b2, b1]);
        crate::net::layers::conv2d_fast(&self.lastconv.conv, self.lastconv.convbn.forward_relu(cat))
    }
}
