//! The public layers and free functions of the facade (`Conv2d`, `GroupNorm`, `relu`, `silu`, `upsample_nearest2x`), dispatching to the kernels.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::backend::{ops_backend, OpsBackend};
use crate::conv::{weight_matrix, FrozenConv, TrainConv};
use crate::norm::GroupNormOp;
use crate::pointwise::{Activation, ActivationOp, Upsample2x};
use crate::stock;

/// Whether the fast kernels run now.
fn fast() -> bool {
    ops_backend() == OpsBackend::Fast
}

/// Whether a layer's weights receive gradients.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Grad {
    /// Weights (and bias) are trained: backward computes their gradients and the input's.
    Trainable,
    /// Weights are constants (e.g. the frozen autoencoder): backward computes only the input
    /// gradient and no work is spent on the weights.
    Frozen,
}

/// Hyper-parameters of a square 2-D convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Conv2dConfig {
    /// Kernel side (1 or 3 on the fast path; any size on the stock path).
    pub kernel: usize,
    /// Stride in both spatial dimensions (1 or 2 on the fast path).
    pub stride: usize,
    /// Zero padding on every side.
    pub padding: usize,
    /// Whether the layer has a bias (`bias`, shape `(out_c,)`).
    pub bias: bool,
}

impl Conv2dConfig {
    /// A `kernel x kernel` convolution with stride 1, "same" padding (`kernel / 2`) and a bias.
    pub fn same(kernel: usize) -> Self {
        Self {
            kernel,
            stride: 1,
            padding: kernel / 2,
            bias: true,
        }
    }
}

/// 2-D convolution on NHWC tensors; weight OIHW `(out_c, in_c, k, k)` under `weight`, bias under `bias`.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    cfg: Conv2dConfig,
    grad: Grad,
    /// Prepared weight matrices of a frozen layer on the fast path (`None` if unsupported).
    frozen: Option<FrozenConv>,
    span: tracing::Span,
}

impl Conv2d {
    /// Loads (or, from a `VarMap`, initialises: Kaiming normal weights, uniform bias like
    /// PyTorch) a convolution from `vb`.
    pub fn new(
        vb: VarBuilder,
        in_c: usize,
        out_c: usize,
        cfg: Conv2dConfig,
        grad: Grad,
    ) -> Result<Self> {
        if cfg.kernel == 0 || cfg.stride == 0 {
            candle_core::bail!("conv2d: kernel and stride must be at least 1, got {cfg:?}")
        }
        let k = cfg.kernel;
        let weight = vb.get_with_hints(
            (out_c, in_c, k, k),
            "weight",
            candle_nn::init::DEFAULT_KAIMING_NORMAL,
        )?;
        let bias = if cfg.bias {
            let bound = 1.0 / ((in_c * k * k) as f64).sqrt();
            Some(vb.get_with_hints(
                out_c,
                "bias",
                Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
            )?)
        } else {
            None
        };
        let (weight, bias) = match grad {
            Grad::Trainable => (weight, bias),
            Grad::Frozen => (weight.detach(), bias.map(|b| b.detach())),
        };
        let frozen = match grad {
            Grad::Frozen if Self::fast_supported(cfg) => Some(FrozenConv::new(
                &weight,
                bias.as_ref(),
                cfg.stride,
                cfg.padding,
            )?),
            _ => None,
        };
        Ok(Self {
            weight,
            bias,
            cfg,
            grad,
            frozen,
            span: tracing::span!(tracing::Level::TRACE, "conv2d"),
        })
    }

    /// The OIHW weight.
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }

    /// The bias, if any.
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }

    /// The layer's hyper-parameters.
    pub fn config(&self) -> Conv2dConfig {
        self.cfg
    }

    /// Whether the weights are trained.
    pub fn grad(&self) -> Grad {
        self.grad
    }

    /// The frozen fast kernel of a [`Grad::Frozen`] layer (`None` when trainable or unsupported).
    pub(super) fn frozen_op(&self) -> Option<&FrozenConv> {
        self.frozen.as_ref()
    }

    /// The fast kernels handle padding below the kernel size (every conv of this project).
    fn fast_supported(cfg: Conv2dConfig) -> bool {
        cfg.padding < cfg.kernel
    }
}

impl Module for Conv2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let _enter = self.span.enter();
        if fast() && Self::fast_supported(self.cfg) {
            let xs = xs.contiguous()?;
            if let Some(op) = &self.frozen {
                return xs.apply_op1(op.clone());
            }
            let op = TrainConv {
                stride: self.cfg.stride,
                pad: self.cfg.padding,
            };
            let wk = weight_matrix(&self.weight)?;
            return match &self.bias {
                Some(b) => xs.apply_op3(&wk, b, op),
                None => xs.apply_op2(&wk, op),
            };
        }
        stock::conv2d(
            xs,
            &self.weight,
            self.bias.as_ref(),
            self.cfg.stride,
            self.cfg.padding,
        )
    }
}

/// Group normalisation over NHWC: channels split into `groups` contiguous groups, statistics over
/// (height, width, channels of the group), then a per-channel affine `weight`, `bias`.
#[derive(Debug, Clone)]
pub struct GroupNorm {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
    eps: f64,
    span: tracing::Span,
}

impl GroupNorm {
    /// Loads (or initialises to weight 1, bias 0) a group norm from `vb` (`weight`, `bias`, shape `(channels,)`).
    pub fn new(vb: VarBuilder, groups: usize, channels: usize, eps: f64) -> Result<Self> {
        if groups == 0 || !channels.is_multiple_of(groups) {
            candle_core::bail!(
                "group norm: {groups} groups must be at least 1 and divide {channels} channels"
            )
        }
        let weight = vb.get_with_hints(channels, "weight", Init::Const(1.0))?;
        let bias = vb.get_with_hints(channels, "bias", Init::Const(0.0))?;
        Ok(Self {
            weight,
            bias,
            groups,
            eps,
            span: tracing::span!(tracing::Level::TRACE, "group_norm"),
        })
    }
}

impl GroupNorm {
    /// The op with the scale and shift copied out, for the native pass of a frozen network.
    pub(super) fn native(&self) -> Result<(GroupNormOp, Vec<f32>, Vec<f32>)> {
        let op = GroupNormOp {
            groups: self.groups,
            eps: self.eps,
        };
        Ok((
            op,
            crate::cpu::to_vec(&self.weight)?,
            crate::cpu::to_vec(&self.bias)?,
        ))
    }
}

impl Module for GroupNorm {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let _enter = self.span.enter();
        if fast() {
            let op = GroupNormOp {
                groups: self.groups,
                eps: self.eps,
            };
            return xs.contiguous()?.apply_op3(&self.weight, &self.bias, op);
        }
        stock::group_norm(xs, &self.weight, &self.bias, self.groups, self.eps)
    }
}

/// `max(x, 0)`, elementwise.
pub fn relu(xs: &Tensor) -> Result<Tensor> {
    if fast() {
        return xs.contiguous()?.apply_op1(ActivationOp(Activation::Relu));
    }
    stock::relu(xs)
}

/// `x * sigmoid(x)`, elementwise.
pub fn silu(xs: &Tensor) -> Result<Tensor> {
    if fast() {
        return xs.contiguous()?.apply_op1(ActivationOp(Activation::Silu));
    }
    stock::silu(xs)
}

/// Nearest-neighbour upsampling of an NHWC tensor by 2 in height and width.
pub fn upsample_nearest2x(xs: &Tensor) -> Result<Tensor> {
    if fast() {
        xs.dims4()?;
        return xs.contiguous()?.apply_op1(Upsample2x);
    }
    stock::upsample_nearest2x(xs)
}
