//! 3-D cost aggregation (SPEC §1): the stacked-hourglass network of the official
//! `stackhourglass.PSMNet` and the plain residual stack of the "basic" variant.

use burn::nn::conv::{Conv3d, Conv3dConfig};
use burn::nn::PaddingConfig3d;
use burn::prelude::*;

use crate::net::layers::{psm_init, ConvBn3d, DeconvBn3d};

/// Encoder-decoder over the cost volume (official `hourglass(32)`).
#[derive(Module, Debug)]
pub struct Hourglass {
    /// convbn_3d C->2C stride 2 + ReLU (1/4 -> 1/8).
    pub conv1: ConvBn3d,
    /// convbn_3d 2C->2C; ReLU applied after adding `postsqu`.
    pub conv2: ConvBn3d,
    /// convbn_3d 2C->2C stride 2 + ReLU (1/8 -> 1/16).
    pub conv3: ConvBn3d,
    /// convbn_3d 2C->2C + ReLU.
    pub conv4: ConvBn3d,
    /// Transposed conv 2C->2C + BN (1/16 -> 1/8).
    pub conv5: DeconvBn3d,
    /// Transposed conv 2C->C + BN (1/8 -> 1/4).
    pub conv6: DeconvBn3d,
}

impl Hourglass {
    /// Builds `hourglass(c)`.
    pub fn new(c: usize, device: &Device) -> Self {
        Self {
            conv1: ConvBn3d::new(c, 2 * c, 2, device),
            conv2: ConvBn3d::new(2 * c, 2 * c, 1, device),
            conv3: ConvBn3d::new(2 * c, 2 * c, 2, device),
            conv4: ConvBn3d::new(2 * c, 2 * c, 1, device),
            conv5: DeconvBn3d::new(2 * c, 2 * c, device),
            conv6: DeconvBn3d::new(2 * c, c, device),
        }
    }

    /// Returns `(out, pre, post)` exactly as the official `hourglass.forward(x, presqu, postsqu)`.
    pub fn forward(
        &self,
        x: Tensor<5>,
        presqu: Option<Tensor<5>>,
        postsqu: Option<Tensor<5>>,
    ) -> (Tensor<5>, Tensor<5>, Tensor<5>) {
        let out = self.conv1.forward_relu(x);
        // relu(conv2(out) + postsqu) / relu(conv2(out)).
        let pre = self.conv2.forward_fused(out, postsqu, true);
        let out = self.conv3.forward_relu(pre.clone());
        let out = self.conv4.forward_relu(out);
        // relu(conv5(out) + presqu), or + pre without one.
        let skip = presqu.unwrap_or_else(|| pre.clone());
        let post = self.conv5.forward_fused(out, Some(skip), true);
        let out = self.conv6.forward(post.clone());
        (out, pre, post)
    }
}

/// Regression head: convbn_3d 32->32 + ReLU, then Conv3d 32->1 (no bias): one cost per level
/// (official `classif1..3` / `classify`).
#[derive(Module, Debug)]
pub struct Classifier {
    /// convbn_3d + ReLU (torch `.0`).
    pub convbn: ConvBn3d,
    /// Conv3d 32->1 (torch `.2`).
    pub conv: Conv3d,
}

impl Classifier {
    /// Builds a 32-channel head.
    pub fn new(device: &Device) -> Self {
        Self {
            convbn: ConvBn3d::new(32, 32, 1, device),
            conv: Conv3dConfig::new([32, 1], [3, 3, 3])
                .with_padding(PaddingConfig3d::Explicit(1, 1, 1))
                .with_bias(false)
                .with_initializer(psm_init(27, 1))
                .init(device),
        }
    }

    /// `[B, 32, D, H, W]` -> cost `[B, 1, D, H, W]`.
    pub fn forward(&self, x: Tensor<5>) -> Tensor<5> {
        crate::net::layers::conv3d_fast(&self.conv, self.convbn.forward_relu(x))
    }
}

/// Two convbn_3d with a ReLU between, plus a residual on its input,
/// `convbn(relu(convbn(x))) + x` (`dres1` and the basic variant's `dres2..4`), the add fused
/// into the second convolution at inference.
pub(crate) fn two_convbn_residual(block: &[ConvBn3d], x: Tensor<5>) -> Tensor<5> {
    block[1].forward_fused(block[0].forward_relu(x.clone()), Some(x), false)
}

fn make_pair(cin: usize, device: &Device) -> Vec<ConvBn3d> {
    vec![
        ConvBn3d::new(cin, 32, 1, device),
        ConvBn3d::new(32, 32, 1, device),
    ]
}

/// Costs before upsampling, `[B, 1, D/4, H/4, W/4]` each: three cumulative heads for the
/// stacked hourglass (`cost1`, `cost2 = c2 + cost1`, `cost3 = c3 + cost2`), one for basic.
pub type Costs = Vec<Tensor<5>>;

/// The stacked-hourglass aggregation (official `stackhourglass.PSMNet` after the volume).
#[derive(Module, Debug)]
pub struct StackedHourglass {
    /// convbn_3d 64->32 + ReLU, convbn_3d 32->32 + ReLU.
    pub dres0: Vec<ConvBn3d>,
    /// convbn_3d + ReLU, convbn_3d; residual on `dres0`'s output.
    pub dres1: Vec<ConvBn3d>,
    /// First hourglass.
    pub dres2: Hourglass,
    /// Second hourglass.
    pub dres3: Hourglass,
    /// Third hourglass (takes `pre1`, not `pre2`: SPEC gotcha).
    pub dres4: Hourglass,
    /// Head on `out1`.
    pub classif1: Classifier,
    /// Head on `out2`.
    pub classif2: Classifier,
    /// Head on `out3`.
    pub classif3: Classifier,
}

impl StackedHourglass {
    /// Builds the aggregation for a 64-channel concatenation volume.
    pub fn new(device: &Device) -> Self {
        Self {
            dres0: make_pair(64, device),
            dres1: make_pair(32, device),
            dres2: Hourglass::new(32, device),
            dres3: Hourglass::new(32, device),
            dres4: Hourglass::new(32, device),
            classif1: Classifier::new(device),
            classif2: Classifier::new(device),
            classif3: Classifier::new(device),
        }
    }

    /// Volume -> `[cost1, cost2, cost3]` (all three only when `all_heads`, else `[cost3]`).
    pub fn forward(&self, cost: Tensor<5>, all_heads: bool) -> Costs {
        self.forward_from(self.dres0[0].forward_relu(cost), all_heads)
    }

    /// [`StackedHourglass::forward`] from the output of `dres0`'s first convolution.
    pub(crate) fn forward_from(&self, first: Tensor<5>, all_heads: bool) -> Costs {
        let cost0 = self.dres0[1].forward_fused(first, None, true);
        let cost0 = two_convbn_residual(&self.dres1, cost0);
        let (out1, pre1, post1) = self.dres2.forward(cost0.clone(), None, None);
        let out1 = out1 + cost0.clone();
        let (out2, _pre2, post2) =
            self.dres3
                .forward(out1.clone(), Some(pre1.clone()), Some(post1));
        let out2 = out2 + cost0.clone();
        let (out3, _pre3, _post3) = self.dres4.forward(out2.clone(), Some(pre1), Some(post2));
        let out3 = out3 + cost0;
        let cost1 = self.classif1.forward(out1);
        let cost2 = self.classif2.forward(out2) + cost1.clone();
        let cost3 = self.classif3.forward(out3) + cost2.clone();
        if all_heads {
            vec![cost1, cost2, cost3]
        } else {
            vec![cost3]
        }
    }
}

/// The "basic" aggregation: five residual pairs of convbn_3d and one head
/// (official `basic.PSMNet`).
#[derive(Module, Debug)]
pub struct BasicAggregation {
    /// convbn_3d 64->32 + ReLU, convbn_3d 32->32 + ReLU.
    pub dres0: Vec<ConvBn3d>,
    /// Residual pair.
    pub dres1: Vec<ConvBn3d>,
    /// Residual pair.
    pub dres2: Vec<ConvBn3d>,
    /// Residual pair.
    pub dres3: Vec<ConvBn3d>,
    /// Residual pair.
    pub dres4: Vec<ConvBn3d>,
    /// The single head.
    pub classify: Classifier,
}

impl BasicAggregation {
    /// Builds the basic aggregation for a 64-channel concatenation volume.
    pub fn new(device: &Device) -> Self {
        Self {
            dres0: make_pair(64, device),
            dres1: make_pair(32, device),
            dres2: make_pair(32, device),
            dres3: make_pair(32, device),
            dres4: make_pair(32, device),
            classify: Classifier::new(device),
        }
    }

    /// Volume -> `[cost]`.
    pub fn forward(&self, cost: Tensor<5>) -> Costs {
        self.forward_from(self.dres0[0].forward_relu(cost))
    }

    /// [`BasicAggregation::forward`] from the output of `dres0`'s first convolution.
    pub(crate) fn forward_from(&self, first: Tensor<5>) -> Costs {
        let mut cost0 = self.dres0[1].forward_fused(first, None, true);
        for block in [&self.dres1, &self.dres2, &self.dres3, &self.dres4] {
            cost0 = two_convbn_residual(block, cost0);
        }
        vec![self.classify.forward(cost0)]
    }
}

/// The 3-D aggregation of either variant (enum variant names are not part of weight paths).
/// One per model, so the size difference of the variants does not matter.
#[derive(Module, Debug)]
#[allow(clippy::large_enum_variant)]
pub enum Aggregation {
    /// Stacked hourglass (three heads).
    Stacked(StackedHourglass),
    /// Basic residual stack (one head).
    Basic(BasicAggregation),
}

impl Aggregation {
    /// Volume `[B, 64, D/4, H/4, W/4]` -> costs before upsampling.
    pub fn forward(&self, cost: Tensor<5>, all_heads: bool) -> Costs {
        match self {
            Self::Stacked(m) => m.forward(cost, all_heads),
            Self::Basic(m) => m.forward(cost),
        }
    }

    /// `dres0`'s first convolution (64 -> 32), the one that reads the volume.
    pub(crate) fn first(&self) -> &crate::net::layers::ConvBn3d {
        match self {
            Self::Stacked(m) => &m.dres0[0],
            Self::Basic(m) => &m.dres0[0],
        }
    }

    /// [`Aggregation::forward`] from the output of [`Aggregation::first`].
    pub(crate) fn forward_from(&self, first: Tensor<5>, all_heads: bool) -> Costs {
        match self {
            Self::Stacked(m) => m.forward_from(first, all_heads),
            Self::Basic(m) => m.forward_from(first),
        }
    }
}
