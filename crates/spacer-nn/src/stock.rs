//! Stock candle implementations of the facade's ops (permute NHWC to NCHW, candle op, permute back): the reference the fast kernels are checked against.

use candle_core::{Result, Tensor};

/// NHWC -> NCHW.
fn to_nchw(x: &Tensor) -> Result<Tensor> {
    x.permute((0, 3, 1, 2))
}

/// NCHW -> contiguous NHWC.
fn to_nhwc(x: &Tensor) -> Result<Tensor> {
    x.permute((0, 2, 3, 1))?.contiguous()
}

/// Convolution of an NHWC input with an OIHW weight, optional bias `(out_c,)`.
pub(super) fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let y = to_nchw(x)?.conv2d(weight, padding, stride, 1, 1)?;
    let y = match bias {
        Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?)?,
        None => y,
    };
    to_nhwc(&y)
}

/// Group norm over NHWC with per-channel affine `weight`, `bias`.
pub(super) fn group_norm(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    groups: usize,
    eps: f64,
) -> Result<Tensor> {
    let channels = weight.dim(0)?;
    let gn = candle_nn::GroupNorm::new(weight.clone(), bias.clone(), channels, groups, eps)?;
    to_nhwc(&candle_core::Module::forward(&gn, &to_nchw(x)?)?)
}

/// Nearest-neighbour upsampling by 2 in both spatial dimensions.
pub(super) fn upsample_nearest2x(x: &Tensor) -> Result<Tensor> {
    let (_, h, w, _) = x.dims4()?;
    to_nhwc(&to_nchw(x)?.upsample_nearest2d(2 * h, 2 * w)?)
}

/// `max(x, 0)`.
pub(super) fn relu(x: &Tensor) -> Result<Tensor> {
    x.relu()
}

/// `x * sigmoid(x)`.
pub(super) fn silu(x: &Tensor) -> Result<Tensor> {
    x.silu()
}
