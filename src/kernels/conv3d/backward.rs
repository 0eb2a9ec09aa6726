//! The autodiff side of [`Conv3dOps`]: backward steps that call the same kernels (the
//! transposed convolution's gradients as a strided convolution and a weight gradient).

use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::autodiff::NodeId;
use burn::backend::ops::{ConvOptions, ConvTransposeOptions};
use burn::backend::tensor::FloatTensor;
use burn::backend::TensorMetadata;
use burn::backend::{Autodiff, Backend};

use super::Conv3dOps;

/// Backward step of [`Conv3dOps::gs_conv3d`] under autodiff.
#[derive(Debug)]
pub(crate) struct Conv3dBackward;

impl<B: Conv3dOps> Backward<B, 2> for Conv3dBackward {
    /// The input as [`Conv3dOps::gs_conv3d_saved_input`] kept it (bf16 where the weight
    /// gradient rounds it so anyway), the kernel's node, the options.
    type State = (FloatTensor<B>, NodeId, ConvOptions<3>);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_weight] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x, weight_state, options) = ops.state;
        let weight = checkpointer.retrieve_node_output::<FloatTensor<B>>(weight_state);
        if let Some(node) = node_x {
            let dx = B::gs_conv3d_x_grad(x.clone(), weight.clone(), grad.clone(), options.clone());
            grads.register::<B>(node.id, dx);
        }
        if let Some(node) = node_weight {
            grads.register::<B>(node.id, B::gs_conv3d_weight_grad(x, weight, grad, options));
        }
    }
}

/// Backward step of [`Conv3dOps::gs_conv_transpose3d`] under autodiff. The transposed
/// convolution `y = T(x, W)` is the adjoint of `conv(., W)` with its stride and padding, so
/// `dX = conv(dY, W)` and `dW = conv_weight_grad(input dY, output gradient x)`.
#[derive(Debug)]
pub(crate) struct ConvTranspose3dBackward;

impl<B: Conv3dOps> Backward<B, 2> for ConvTranspose3dBackward {
    type State = (NodeId, NodeId, ConvTransposeOptions<3>);

    fn backward(
        self,
        ops: Ops<Self::State, 2>,
        grads: &mut Gradients,
        checkpointer: &mut Checkpointer,
    ) {
        let [node_x, node_weight] = ops.parents;
        let grad = grads.consume::<B>(&ops.node);
        let (x_state, weight_state, options) = ops.state;
        let x = checkpointer.retrieve_node_output::<FloatTensor<B>>(x_state);
        let weight = checkpointer.retrieve_node_output::<FloatTensor<B>>(weight_state);
        let conv = ConvOptions::new(options.stride, options.padding, options.dilation, 1);
        let plain = options.groups == 1;
        if let Some(node) = node_x {
            let direct = B::gs_conv3d(grad.clone(), weight.clone(), conv.clone());
            let dx = if plain && direct.shape() == x.shape() {
                direct
            } else {
                B::conv_transpose3d_x_backward(weight.clone(), grad.clone(), options.clone())
            };
            grads.register::<B>(node.id, dx);
        }
        if let Some(node) = node_weight {
            let dw = if plain {
                B::gs_conv3d_weight_grad(grad, weight, x, conv)
            } else {
                B::conv_transpose3d_weight_backward(x, weight, grad, options)
            };
            grads.register::<B>(node.id, dw);
        }
    }
}

impl<B: Backend + Conv3dOps, C: CheckpointStrategy> Conv3dOps for Autodiff<B, C> {
    fn gs_conv3d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvOptions<3>,
    ) -> FloatTensor<Self> {
        match Conv3dBackward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let weight_state = prep.checkpoint(&weight);
                let x_saved = B::gs_conv3d_saved_input(
                    x.clone().into_primitive(),
                    weight.clone().into_primitive(),
                    options.clone(),
                );
                let out =
                    B::gs_conv3d(x.into_primitive(), weight.into_primitive(), options.clone());
                prep.finish((x_saved, weight_state, options), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::gs_conv3d(
                x.into_primitive(),
                weight.into_primitive(),
                options,
            )),
        }
    }

    fn gs_conv_transpose3d(
        x: FloatTensor<Self>,
        weight: FloatTensor<Self>,
        options: ConvTransposeOptions<3>,
    ) -> FloatTensor<Self> {
        match ConvTranspose3dBackward
            .prepare::<C>([x.node(), weight.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(mut prep) => {
                let x_state = prep.checkpoint(&x);
                let weight_state = prep.checkpoint(&weight);
                let out = B::gs_conv_transpose3d(
                    x.into_primitive(),
                    weight.into_primitive(),
                    options.clone(),
                );
                prep.finish((x_state, weight_state, options), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(B::gs_conv_transpose3d(
                x.into_primitive(),
                weight.into_primitive(),
                options,
            )),
        }
    }
}
