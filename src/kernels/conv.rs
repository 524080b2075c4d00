//! The layers every network here is made of: a convolution with its batch norm folded in
//! ([`ConvBn`]), on whichever kernel suits its shape and the CPU (the packed product, the
//! blocked layout, the depthwise kernel, or candle's matmul on an NCHW im2col), plus the
//! pooling and the small helpers the backbones and XFeat share.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use super::base::{Act, Padding};
use super::blocked;
use super::depthwise::DepthwiseConv2d;
use super::dispatch::{self, Isa, Kernels, kernels};
use super::{nchwc, planar, sgemm};

/// y = act(y + bias[channel]) in place on a fresh contiguous (N, C, H, W) convolution output:
/// one pass where a broadcast add and a clamp would take three.
struct BiasAct(Act);

impl candle_core::InplaceOp2 for BiasAct {
    fn name(&self) -> &'static str {
        "bias-act"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let (_, c, h, w) = l1.shape().dims4()?;
        let (CpuStorage::F32(y), CpuStorage::F32(b)) = (s1, s2) else {
            candle_core::bail!("bias-act: only f32 is implemented");
        };
        let (Some((y0, y1)), Some((b0, b1))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            candle_core::bail!("bias-act: inputs must be contiguous");
        };
        let (y, b) = (&mut y[y0..y1], &b[b0..b1]);
        if b.len() != c {
            candle_core::bail!("bias-act: {} biases for {c} channels", b.len());
        }
        let act = self.0;
        y.par_chunks_mut(h * w).enumerate().for_each(|(plane, ys)| {
            let bias = b[plane % c];
            match act {
                Act::Identity => ys.iter_mut().for_each(|v| *v += bias),
                Act::Relu => ys.iter_mut().for_each(|v| *v = (*v + bias).max(0.0)),
                Act::Relu6 => ys.iter_mut().for_each(|v| *v = (*v + bias).clamp(0.0, 6.0)),
            }
        });
        Ok(())
    }
}

/// y = max(y + x, 0) in place: a residual connection and its ReLU in one pass.
struct AddRelu;

impl candle_core::InplaceOp2 for AddRelu {
    fn name(&self) -> &'static str {
        "add-relu"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let (CpuStorage::F32(y), CpuStorage::F32(x)) = (s1, s2) else {
            candle_core::bail!("add-relu: only f32 is implemented");
        };
        let (Some((y0, y1)), Some((x0, x1))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            candle_core::bail!("add-relu: inputs must be contiguous");
        };
        if l1.shape() != l2.shape() {
            candle_core::bail!("add-relu: shapes {:?} and {:?}", l1.shape(), l2.shape());
        }
        let (y, x) = (&mut y[y0..y1], &x[x0..x1]);
        y.par_chunks_mut(1 << 14)
            .zip(x.par_chunks(1 << 14))
            .for_each(|(ys, xs)| {
                for (v, s) in ys.iter_mut().zip(xs) {
                    *v = (*v + s).max(0.0);
                }
            });
        Ok(())
    }
}

/// relu(y + x) for a fresh `y` (modified in place and returned) and a same-shaped `x`.
pub fn add_relu(y: Tensor, x: &Tensor) -> Result<Tensor> {
    let y = y.contiguous()?;
    y.inplace_op2(&x.contiguous()?, &AddRelu)?;
    Ok(y)
}

/// A bias-free convolution followed by batch norm, the unit every backbone here is made of.
///
/// The batch norm is folded into the convolution when the weights are loaded (inference only):
/// w' = w * gamma / sqrt(var + eps), b' = beta - mean * gamma / sqrt(var + eps), so a forward
/// pass is one convolution and one bias add instead of a convolution and four elementwise passes.
/// Names follow the checkpoints' (`conv`, `bn`) only through the `VarBuilder` paths given to
/// [`ConvBn::new`], so one struct serves torchvision and TF-style layouts alike.
#[derive(Debug, Clone)]
pub struct ConvBn {
    weight: Weight,
    /// (1, C_out, 1, 1).
    bias: Tensor,
    /// Square kernel size.
    kernel: usize,
    stride: usize,
    padding: Padding,
    depthwise: bool,
}

/// A layer's weights packed for [`sgemm`] and its bias.
type Packed = (sgemm::PackedWeights, Vec<f32>);

/// A [`ConvBn`]'s folded weight in one form only (ResNet50's are 100 MB; both would double it).
#[derive(Debug, Clone)]
enum Weight {
    /// (C_out, C_in / groups, k, k) for candle's matmul and the depthwise kernel.
    Tensor(Tensor),
    /// The same, and packed for the [`planar`] direct kernel, which the layer runs on maps
    /// at least [`PLANAR_MIN_WIDTH`] outputs wide (the product on narrower ones). Kept only
    /// for layers of at most [`PLANAR_MAX_DEPTH`] values per output, whose weights are small.
    Planar(Tensor, Arc<planar::PlanarConv>),
    /// Packed for [`sgemm`] (dense convolutions on CPUs with AVX2 or AVX-512), with the bias
    /// as a plain vector.
    Packed(Arc<Packed>),
    /// Packed for the blocked-layout kernels: this layer reads and writes NCHWc tensors.
    Blocked(Arc<blocked::Conv>),
}

/// Narrowest output (in pixels) on which the [`planar`] kernel runs: its strips of 16 waste
/// too much of a narrower row. Measured on 2 Zen 3 cores (AVX2, XFeat's layers at 640x480,
/// `planar::speed`): planar 1.5-6x faster than im2col + candle's matmul from 40 outputs wide,
/// level at 20 (where strips waste 38 %).
pub const PLANAR_MIN_WIDTH: usize = 40;
/// Largest input depth (C_in x k x k) packed for the [`planar`] kernel on AVX2.
pub const PLANAR_MAX_DEPTH: usize = 576;
/// The same on AVX-512, where the packed product's 8 x 32 tile is twice as wide and wins from
/// 24 input channels on. Measured on 2 Zen 5 cores (`planar_against_im2col`, XFeat's layers at
/// 640x480): planar 254-392 us against the product's 443-842 on the four layers of depth 9 to
/// 72, the product 763 against 808 us at depth 216 and ahead by 1.1-2x from there (planar then in
/// blocks of 4 channels).
pub const PLANAR_MAX_DEPTH_AVX512: usize = 128;
/// The same for layers whose output channels are a multiple of [`planar::CO_WIDE`], which take
/// its wider blocks: XFeat's two 24 -> 24 layers of block2 (depth 216). Those blocks made the
/// planar kernel 0.77-0.81x its time on that layer on one and two Zen 5 cores (blocks of 4
/// against 6 alternated in one process, best of 200), ahead of the product; with the layers moved, XFeat's
/// network took 0.89-0.98x its time and detect-and-compute 0.90-0.98x (in-process alternation,
/// 20 rounds of 30 passes each, medians; the same keypoints).
pub const PLANAR_MAX_DEPTH_AVX512_WIDE: usize = 216;

/// The deepest layer (input channels x taps) that runs on [`planar`] on `isa`, for a layer of
/// `c_out` output channels.
fn planar_max_depth(isa: Isa, c_out: usize) -> usize {
    match isa {
        Isa::Avx2 => PLANAR_MAX_DEPTH,
        Isa::Avx512 if c_out.is_multiple_of(planar::CO_WIDE) => PLANAR_MAX_DEPTH_AVX512_WIDE,
        Isa::Avx512 => PLANAR_MAX_DEPTH_AVX512,
        Isa::Scalar => 0,
    }
}

/// The weight and bias of a batch norm without affine parameters (running statistics only)
/// folded in: w' = w / sqrt(var + eps), b' = -mean / sqrt(var + eps).
fn fold_stats(
    spec: ConvSpec,
    eps: f64,
    conv: VarBuilder,
    bn: VarBuilder,
) -> Result<(Tensor, Tensor)> {
    let c = spec.c_out;
    let weight = conv.get(weight_shape(spec), "weight")?;
    let mean = bn.get(c, "running_mean")?;
    let scale = (bn.get(c, "running_var")? + eps)?.sqrt()?.recip()?;
    let weight = weight.broadcast_mul(&scale.reshape((c, 1, 1, 1))?)?;
    let bias = mean.mul(&scale)?.neg()?.reshape((1, c, 1, 1))?;
    Ok((weight, bias))
}

/// The (C_out, C_in / groups, k, k) weight with the batch norm folded in, and the (1, C, 1, 1)
/// bias: w' = w * gamma / sqrt(var + eps), b' = beta - mean * gamma / sqrt(var + eps).
fn fold(spec: ConvSpec, eps: f64, conv: VarBuilder, bn: VarBuilder) -> Result<(Tensor, Tensor)> {
    let weight = conv.get(weight_shape(spec), "weight")?;
    let c = spec.c_out;
    let gamma = bn.get(c, "weight")?;
    let beta = bn.get(c, "bias")?;
    let mean = bn.get(c, "running_mean")?;
    let var = bn.get(c, "running_var")?;
    let scale = gamma.div(&(var + eps)?.sqrt()?)?;
    let weight = weight.broadcast_mul(&scale.reshape((c, 1, 1, 1))?)?;
    let bias = (beta - mean.mul(&scale)?)?.reshape((1, c, 1, 1))?;
    Ok((weight, bias))
}

/// The checkpoint shape of a layer's weight: (C_out, C_in / groups, k, k).
fn weight_shape(spec: ConvSpec) -> (usize, usize, usize, usize) {
    let per_group = if spec.depthwise { 1 } else { spec.c_in };
    (spec.c_out, per_group, spec.kernel, spec.kernel)
}

/// Shape of a [`ConvBn`]: channels, kernel, stride, padding and whether it is depthwise.
#[derive(Debug, Clone, Copy)]
pub struct ConvSpec {
    /// Input channels.
    pub c_in: usize,
    /// Output channels (equal to `c_in` when depthwise).
    pub c_out: usize,
    /// Square kernel size.
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Padding rule.
    pub padding: Padding,
    /// One filter per channel.
    pub depthwise: bool,
}

impl ConvSpec {
    /// A dense convolution.
    pub fn dense(
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
        padding: Padding,
    ) -> Self {
        Self {
            c_in,
            c_out,
            kernel,
            stride,
            padding,
            depthwise: false,
        }
    }

    /// A depthwise convolution over `c` channels.
    pub fn depthwise(c: usize, kernel: usize, stride: usize, padding: Padding) -> Self {
        Self {
            c_in: c,
            c_out: c,
            kernel,
            stride,
            padding,
            depthwise: true,
        }
    }
}

impl ConvBn {
    /// Loads `{conv}.weight` and the batch-norm parameters and statistics under `bn`, and folds
    /// them together.
    pub fn new(spec: ConvSpec, eps: f64, conv: VarBuilder, bn: VarBuilder) -> Result<Self> {
        let (weight, bias) = fold(spec, eps, conv, bn)?;
        Self::from_folded(spec, weight, bias)
    }

    /// Like [`ConvBn::new`] for a batch norm without affine parameters (PyTorch's
    /// `affine=False`: only `running_mean` and `running_var` under `bn`), as XFeat has.
    pub fn with_stats(spec: ConvSpec, eps: f64, conv: VarBuilder, bn: VarBuilder) -> Result<Self> {
        let (weight, bias) = fold_stats(spec, eps, conv, bn)?;
        Self::from_folded(spec, weight, bias)
    }

    /// [`ConvBn::with_stats`] on the blocked layout, as [`ConvBn::nchwc`] is for
    /// [`ConvBn::new`].
    pub fn with_stats_nchwc(
        spec: ConvSpec,
        eps: f64,
        conv: VarBuilder,
        bn: VarBuilder,
        out_border: usize,
    ) -> Result<Self> {
        let (weight, bias) = fold_stats(spec, eps, conv, bn)?;
        Self::blocked_from_folded(spec, weight, bias, out_border)
    }

    /// A plain convolution with its own bias (`{conv}.weight`, `{conv}.bias`), no norm.
    pub fn with_bias(spec: ConvSpec, conv: VarBuilder) -> Result<Self> {
        let weight = conv.get(weight_shape(spec), "weight")?;
        let bias = conv
            .get(spec.c_out, "bias")?
            .reshape((1, spec.c_out, 1, 1))?;
        Self::from_folded(spec, weight, bias)
    }

    /// The layer for a folded (C_out, C_in / groups, k, k) weight and its (1, C_out, 1, 1)
    /// bias, packed for the product kernel where the CPU and `POSEGNN_KERNELS` allow.
    fn from_folded(spec: ConvSpec, weight: Tensor, bias: Tensor) -> Result<Self> {
        let (c, k) = (spec.c_out, spec.c_in * spec.kernel * spec.kernel);
        let planar = Self::planar(spec, &weight, &bias)?;
        let packed = match kernels() {
            _ if spec.depthwise || weight.device().is_cuda() || planar.is_some() => None,
            Kernels::Stock => None,
            Kernels::Fast | Kernels::Direct => {
                sgemm::PackedWeights::new(&weight.flatten_all()?.to_vec1()?, c, k)
            }
            Kernels::Bf16 => sgemm::PackedWeights::bf16(&weight.flatten_all()?.to_vec1()?, c, k),
        };
        let weight = match packed {
            Some(p) => Weight::Packed(Arc::new((p, bias.flatten_all()?.to_vec1()?))),
            None => match planar {
                Some(p) => Weight::Planar(weight, Arc::new(p)),
                None => Weight::Tensor(weight),
            },
        };
        Ok(Self::with_weight(spec, weight, bias))
    }

    /// The [`planar`] form of a dense k x k layer with symmetric padding, where the default
    /// kernels run and the layer is shallow enough: on AVX2 up to [`PLANAR_MAX_DEPTH`] (it
    /// beats `sgemm` with the image unfolded while packing: XFeat detect-and-compute 57-60
    /// against 65-72 ms on Zen 3), on AVX-512 up to [`PLANAR_MAX_DEPTH_AVX512`] (XFeat's
    /// block1), or [`PLANAR_MAX_DEPTH_AVX512_WIDE`] for layers in wide blocks (block2); without
    /// AVX2, candle's product was faster on deep layers.
    fn planar(
        spec: ConvSpec,
        weight: &Tensor,
        bias: &Tensor,
    ) -> Result<Option<planar::PlanarConv>> {
        let Padding::Symmetric(pad) = spec.padding else {
            return Ok(None);
        };
        let depth = spec.c_in * spec.kernel * spec.kernel;
        if spec.depthwise
            || spec.kernel < 2
            || pad >= spec.kernel
            || !matches!(kernels(), Kernels::Fast | Kernels::Direct | Kernels::Bf16)
            || depth > planar_max_depth(dispatch::isa(), spec.c_out)
            || weight.device().is_cuda()
        {
            return Ok(None);
        }
        let g = planar::Geometry {
            c_in: spec.c_in,
            c_out: spec.c_out,
            kernel: spec.kernel,
            stride: spec.stride,
            pad,
        };
        planar::PlanarConv::new(
            g,
            &weight.flatten_all()?.to_vec1()?,
            bias.flatten_all()?.to_vec1()?,
        )
        .map(Some)
        .map_err(|e| candle_core::Error::Msg(e.to_string()))
    }

    /// Like [`ConvBn::new`], for the blocked layout ([`nchwc`]): the layer then reads NCHWc
    /// tensors whose zero border is its padding (planar ones for the stem) and writes
    /// `out_border` zeros around its output. Fails where [`dispatch::nchwc_enabled`] is false or the
    /// shape has no blocked kernel.
    pub fn nchwc(
        spec: ConvSpec,
        eps: f64,
        conv: VarBuilder,
        bn: VarBuilder,
        out_border: usize,
    ) -> Result<Self> {
        let (weight, bias) = fold(spec, eps, conv, bn)?;
        Self::blocked_from_folded(spec, weight, bias, out_border)
    }

    /// The blocked layer of a folded weight and bias (see [`ConvBn::nchwc`]).
    fn blocked_from_folded(
        spec: ConvSpec,
        weight: Tensor,
        bias: Tensor,
        out_border: usize,
    ) -> Result<Self> {
        let Padding::Symmetric(pad) = spec.padding else {
            candle_core::bail!("nchwc: only symmetric padding is implemented");
        };
        if spec.depthwise || !dispatch::nchwc_enabled() {
            candle_core::bail!("nchwc: no blocked kernel for {spec:?} here");
        }
        let g = nchwc::Geometry {
            c_in: spec.c_in,
            c_out: spec.c_out,
            kernel: spec.kernel,
            stride: spec.stride,
            pad,
            planar: !spec.c_in.is_multiple_of(nchwc::LANES),
            out_border,
        };
        let blocked = blocked::Conv::new(
            g,
            &weight.flatten_all()?.to_vec1()?,
            bias.flatten_all()?.to_vec1()?,
            matches!(kernels(), Kernels::Fast | Kernels::Bf16),
            kernels() == Kernels::Bf16,
        )
        .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        Ok(Self::with_weight(
            spec,
            Weight::Blocked(Arc::new(blocked)),
            bias,
        ))
    }

    fn with_weight(spec: ConvSpec, weight: Weight, bias: Tensor) -> Self {
        Self {
            weight,
            bias,
            kernel: spec.kernel,
            stride: spec.stride,
            padding: spec.padding,
            depthwise: spec.depthwise,
        }
    }

    /// Convolution with the folded batch norm.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_act(x, Act::Identity)
    }

    /// The blocked-layout kernel, when this layer was built by [`ConvBn::nchwc`].
    pub fn blocked(&self) -> Option<&blocked::Conv> {
        match &self.weight {
            Weight::Blocked(blocked) => Some(blocked),
            _ => None,
        }
    }

    /// conv(x) + shortcut, the add applied as the product is stored (a mobile block's
    /// projection and its skip connection: one pass over the output instead of two).
    pub fn forward_add(&self, x: &Tensor, shortcut: &Tensor) -> Result<Tensor> {
        match self.fused_add(x, shortcut, Act::Identity) {
            Some(y) => y,
            None => self.forward(x)? + shortcut,
        }
    }

    /// relu(conv(x) + shortcut): the last convolution of a residual block with its add and
    /// ReLU applied as the product is stored.
    pub fn forward_add_relu(&self, x: &Tensor, shortcut: &Tensor) -> Result<Tensor> {
        match self.fused_add(x, shortcut, Act::Relu) {
            Some(y) => y,
            None => add_relu(self.forward(x)?, shortcut),
        }
    }

    /// act(conv(x) + shortcut) on the kernels that apply a residual as they store; `None` for
    /// the others, which add it after the product.
    fn fused_add(&self, x: &Tensor, shortcut: &Tensor, act: Act) -> Option<Result<Tensor>> {
        match &self.weight {
            Weight::Packed(packed) => Some(self.packed_forward(packed, x, act, Some(shortcut))),
            Weight::Blocked(blocked) => Some(blocked.forward(x, act, Some(shortcut))),
            Weight::Tensor(_) | Weight::Planar(..) => None,
        }
    }

    /// The [`sgemm`] path: the input as columns (itself for a 1x1 stride-1 convolution), one
    /// product per image with bias, residual and activation applied on store.
    fn packed_forward(
        &self,
        packed: &Arc<Packed>,
        x: &Tensor,
        act: Act,
        residual: Option<&Tensor>,
    ) -> Result<Tensor> {
        let (kh, kw) = (self.kernel, self.kernel);
        let (n, _, h, w) = x.dims4()?;
        let (c, s) = (x.dim(1)?, self.stride);
        let (pad_top, _, oh) = self.padding.resolve(h, kh, s);
        let (pad_left, _, ow) = self.padding.resolve(w, kw, s);
        let input = if kh == 1 && kw == 1 && s == 1 {
            sgemm::Input::Matrix { cols: h * w }
        } else {
            sgemm::Input::Unfold(sgemm::Unfold {
                c,
                h,
                w,
                kh,
                kw,
                stride: s,
                pad_top,
                pad_left,
                oh,
                ow,
            })
        };
        let op = PackedConv {
            packed: packed.clone(),
            act,
            input,
            out: (n, oh, ow),
        };
        let cols = x.contiguous()?;
        match residual {
            Some(r) => cols.apply_op2_no_bwd(&r.contiguous()?, &op),
            None => cols.apply_op1_no_bwd(&op),
        }
    }

    /// Convolution with the folded batch norm, then `act`, the bias and activation in one pass.
    pub fn forward_act(&self, x: &Tensor, act: Act) -> Result<Tensor> {
        let weight = match &self.weight {
            Weight::Packed(packed) => return self.packed_forward(packed, x, act, None),
            Weight::Blocked(blocked) => return blocked.forward(x, act, None),
            Weight::Planar(w, planar) => {
                let (_, _, _, width) = x.dims4()?;
                let (_, _, ow) = self.padding.resolve(width, self.kernel, self.stride);
                if ow >= PLANAR_MIN_WIDTH {
                    return planar.forward(x, act);
                }
                w
            }
            Weight::Tensor(w) => w,
        };
        let (_, _, kh, kw) = weight.dims4()?;
        if self.depthwise {
            let op = DepthwiseConv2d {
                stride: self.stride,
                padding: self.padding,
                act,
            };
            let bias = self.bias.flatten_all()?;
            return x.contiguous()?.apply_op3_no_bwd(weight, &bias, &op);
        }
        let y = if kh == 1 && kw == 1 && self.stride == 1 {
            pointwise(x, weight)?
        } else {
            im2col_conv(x, weight, self.stride, self.padding)?
        };
        // The product is a fresh tensor nobody else holds, so it may be modified in place.
        let y = y.contiguous()?;
        y.inplace_op2(&self.bias, &BiasAct(act))?;
        Ok(y)
    }
}

/// 1x1 stride-1 layers applied one after another in one pass ([`sgemm::pointwise_chain`]): a
/// head of per-pixel layers (XFeat's keypoint and heatmap heads) without a whole map written
/// between two of them. The same bits as running the layers one by one.
#[derive(Debug, Clone)]
pub struct PointwiseChain {
    layers: Vec<(Arc<Packed>, Act)>,
}

impl PointwiseChain {
    /// The chain of `layers`, each with its activation; `None` unless every one is a 1x1
    /// stride-1 layer on the f32 [`sgemm`] path (elsewhere they run one by one).
    pub fn new(layers: &[(&ConvBn, Act)]) -> Option<Self> {
        let layers = layers
            .iter()
            .map(|(conv, act)| match &conv.weight {
                Weight::Packed(p)
                    if conv.kernel == 1
                        && conv.stride == 1
                        && matches!(conv.padding, Padding::Symmetric(0))
                        && !p.0.is_bf16() =>
                {
                    Some((p.clone(), *act))
                }
                _ => None,
            })
            .collect::<Option<Vec<_>>>()?;
        (!layers.is_empty()).then_some(Self { layers })
    }

    /// The chain over an (N, C, H, W) map.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        x.contiguous()?.apply_op1_no_bwd(self)
    }
}

impl candle_core::CustomOp1 for PointwiseChain {
    fn name(&self) -> &'static str {
        "pointwise-chain"
    }

    fn cpu_fwd(&self, x: &CpuStorage, lx: &Layout) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(x), Some((x0, x1))) = (x, lx.contiguous_offsets()) else {
            candle_core::bail!("pointwise chain: the input must be contiguous f32");
        };
        let (n, _, h, w) = lx.shape().dims4()?;
        let layers: Vec<sgemm::Pointwise> = self
            .layers
            .iter()
            .map(|(p, act)| sgemm::Pointwise {
                weights: &p.0,
                bias: &p.1,
                act: *act,
            })
            .collect();
        let y = sgemm::pointwise_chain(&layers, &x[x0..x1], n, h * w)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let m = layers.last().map_or(0, |l| l.weights.rows());
        Ok((CpuStorage::F32(y), Shape::from((n, m, h, w))))
    }
}

/// A dense convolution's product through [`sgemm`] on its (N, K, OH*OW) columns, optionally
/// with a residual (N, C_out, OH, OW) added before the activation.
struct PackedConv {
    packed: Arc<Packed>,
    act: Act,
    input: sgemm::Input,
    /// (N, OH, OW) of the output.
    out: (usize, usize, usize),
}

impl PackedConv {
    fn run(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        residual: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        let (w, bias) = (&self.packed.0, &self.packed.1);
        let (n, oh, ow) = self.out;
        let CpuStorage::F32(x) = x else {
            candle_core::bail!("packed conv: only f32 is implemented");
        };
        let Some((x0, x1)) = lx.contiguous_offsets() else {
            candle_core::bail!("packed conv: the input must be contiguous");
        };
        let epi = sgemm::Epilogue {
            bias,
            residual,
            act: self.act,
        };
        let y = sgemm::conv_product(w, &x[x0..x1], n, self.input, epi)
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        Ok((CpuStorage::F32(y), Shape::from((n, w.rows(), oh, ow))))
    }
}

impl candle_core::CustomOp1 for PackedConv {
    fn name(&self) -> &'static str {
        "packed-conv"
    }

    fn cpu_fwd(&self, x: &CpuStorage, lx: &Layout) -> Result<(CpuStorage, Shape)> {
        self.run(x, lx, None)
    }
}

impl CustomOp2 for PackedConv {
    fn name(&self) -> &'static str {
        "packed-conv-add-relu"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        lx: &Layout,
        r: &CpuStorage,
        lr: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(r), Some((r0, r1))) = (r, lr.contiguous_offsets()) else {
            candle_core::bail!("packed conv: the residual must be contiguous f32");
        };
        self.run(x, lx, Some(&r[r0..r1]))
    }
}

/// A 1x1, stride-1 convolution as the matrix product it is: (C_out, C_in) x (C_in, H*W) per
/// image, already in NCHW order. candle's `conv2d` would copy the input into columns first and
/// transpose the product back, two full passes over the activations.
fn pointwise(x: &Tensor, weight: &Tensor) -> Result<Tensor> {
    let (n, c_in, h, w) = x.dims4()?;
    let c_out = weight.dim(0)?;
    let k = weight.reshape((c_out, c_in))?;
    let x = x.contiguous()?.reshape((n, c_in, h * w))?;
    k.broadcast_left(n)?.matmul(&x)?.reshape((n, c_out, h, w))
}

/// (N, C, H, W).
type Dims4 = (usize, usize, usize, usize);

/// The f32 values and (N, C, H, W) dims of a contiguous 4-d input of the custom op `op`.
fn contiguous_nchw<'a>(
    op: &str,
    storage: &'a CpuStorage,
    layout: &Layout,
) -> Result<(&'a [f32], Dims4)> {
    let dims = layout.shape().dims4()?;
    let CpuStorage::F32(x) = storage else {
        candle_core::bail!("{op}: only f32 is implemented");
    };
    let Some((x0, x1)) = layout.contiguous_offsets() else {
        candle_core::bail!("{op}: the input must be contiguous");
    };
    Ok((&x[x0..x1], dims))
}

/// Unfolds (N, C, H, W) into the (N, C*kh*kw, OH*OW) matrix whose product with the weight
/// (C_out, C*kh*kw) is the convolution, already in NCHW order. candle's own im2col writes the
/// transposed layout (one pixel's taps contiguous), which costs a scattered write per tap and a
/// transposed copy of the product afterwards; here each tap row is a run of contiguous copies.
#[derive(Debug, Clone, Copy)]
struct Im2Col {
    kh: usize,
    kw: usize,
    stride: usize,
    padding: Padding,
}

impl candle_core::CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col-nchw"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, (n, c, h, w)) = contiguous_nchw("im2col", storage, layout)?;
        let (kh, kw, s) = (self.kh, self.kw, self.stride);
        let (pt, _, oh) = self.padding.resolve(h, kh, s);
        let (pl, _, ow) = self.padding.resolve(w, kw, s);
        let taps = kh * kw;
        let mut out = vec![0f32; n * c * taps * oh * ow];
        out.par_chunks_mut(taps * oh * ow)
            .enumerate()
            .for_each(|(plane, dst)| {
                let src = &x[plane * h * w..(plane + 1) * h * w];
                for ky in 0..kh {
                    for kx in 0..kw {
                        let lo = pl.saturating_sub(kx).div_ceil(s);
                        let hi = ((w + pl).saturating_sub(kx)).div_ceil(s).min(ow);
                        if lo >= hi {
                            continue;
                        }
                        let row = &mut dst[(ky * kw + kx) * oh * ow..(ky * kw + kx + 1) * oh * ow];
                        for oy in 0..oh {
                            let iy = oy * s + ky;
                            if iy < pt || iy - pt >= h {
                                continue;
                            }
                            let src_row = &src[(iy - pt) * w..(iy - pt + 1) * w];
                            let d = &mut row[oy * ow + lo..oy * ow + hi];
                            let first = lo * s + kx - pl;
                            if s == 1 {
                                d.copy_from_slice(&src_row[first..first + (hi - lo)]);
                            } else {
                                for (v, x) in d.iter_mut().zip(src_row[first..].iter().step_by(s)) {
                                    *v = *x;
                                }
                            }
                        }
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((n, c * taps, oh * ow))))
    }
}

/// Max pooling over k x k windows with implicit -inf padding (PyTorch's `MaxPool2d(k, s, p)`),
/// one pass over each plane. candle has no padded max pool: padding first copies the whole
/// activation twice (`pad_with_zeros` on each axis) before the pool reads it again.
#[derive(Debug, Clone, Copy)]
struct MaxPool {
    k: usize,
    stride: usize,
    pad: usize,
}

impl candle_core::CustomOp1 for MaxPool {
    fn name(&self) -> &'static str {
        "max-pool-padded"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, (n, c, h, w)) = contiguous_nchw("max pool", storage, layout)?;
        let (k, s, p) = (self.k, self.stride, self.pad);
        if h + 2 * p < k || w + 2 * p < k || s == 0 || p >= k {
            candle_core::bail!("max pool: window {k}, stride {s}, padding {p} on {h}x{w}");
        }
        let (oh, ow) = ((h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1);

        let mut out = vec![0f32; n * c * oh * ow];
        out.par_chunks_mut(oh * ow)
            .enumerate()
            .for_each(|(plane, dst)| {
                let src = &x[plane * h * w..(plane + 1) * h * w];
                for oy in 0..oh {
                    // The window's rows and columns clipped to the image: padding never wins.
                    let (y0, y1) = ((oy * s).saturating_sub(p), (oy * s + k - p).min(h));
                    for ox in 0..ow {
                        let (xa, xb) = ((ox * s).saturating_sub(p), (ox * s + k - p).min(w));
                        let mut m = f32::NEG_INFINITY;
                        for row in src[y0 * w..y1 * w].chunks_exact(w) {
                            for &v in &row[xa..xb] {
                                m = m.max(v);
                            }
                        }
                        dst[oy * ow + ox] = m;
                    }
                }
            });
        Ok((CpuStorage::F32(out), Shape::from((n, c, oh, ow))))
    }
}

/// `MaxPool2d(k, stride, pad)` on an (N, C, H, W) f32 tensor, padding as -inf.
pub fn max_pool2d(x: &Tensor, k: usize, stride: usize, pad: usize) -> Result<Tensor> {
    x.contiguous()?
        .apply_op1_no_bwd(&MaxPool { k, stride, pad })
}

/// A dense k x k convolution as im2col ([`Im2Col`]) and one matrix product per batch.
pub(crate) fn im2col_conv(
    x: &Tensor,
    weight: &Tensor,
    stride: usize,
    padding: Padding,
) -> Result<Tensor> {
    let (n, _, h, w) = x.dims4()?;
    let (c_out, c_in, kh, kw) = weight.dims4()?;
    let (_, _, oh) = padding.resolve(h, kh, stride);
    let (_, _, ow) = padding.resolve(w, kw, stride);
    let cols = x.contiguous()?.apply_op1_no_bwd(&Im2Col {
        kh,
        kw,
        stride,
        padding,
    })?;
    let k = weight.reshape((c_out, c_in * kh * kw))?;
    k.broadcast_left(n)?
        .matmul(&cols)?
        .reshape((n, c_out, oh, ow))
}

/// Dense convolution with either padding rule (asymmetric TF padding is applied explicitly).
pub fn conv2d(x: &Tensor, weight: &Tensor, stride: usize, padding: Padding) -> Result<Tensor> {
    let (_, _, h, w) = x.dims4()?;
    let (_, _, kh, kw) = weight.dims4()?;
    let (pt, pb, _) = padding.resolve(h, kh, stride);
    let (pl, pr, _) = padding.resolve(w, kw, stride);
    if pt == pb && pl == pr && pt == pl {
        return x.conv2d(weight, pt, stride, 1, 1);
    }
    let x = x.pad_with_zeros(2, pt, pb)?.pad_with_zeros(3, pl, pr)?;
    x.conv2d(weight, 0, stride, 1, 1)
}

/// ReLU clipped at 6, as MobileNet and EfficientNet-Lite use it.
pub fn relu6(x: &Tensor) -> Result<Tensor> {
    x.clamp(0f32, 6f32)
}

/// Global average pooling of an (N, D, h, w) map into (N, D).
pub fn global_avg_pool(map: &Tensor) -> Result<Tensor> {
    map.mean((2, 3))
}

/// A fully connected classifier head (`weight`, `bias`), present only in some checkpoints.
pub fn optional_linear(
    vb: &VarBuilder,
    d_in: usize,
    d_out: usize,
) -> Result<Option<candle_nn::Linear>> {
    if vb.contains_tensor("weight") {
        Ok(Some(candle_nn::linear(d_in, d_out, vb.clone())?))
    } else {
        Ok(None)
    }
}

/// Applies an optional head to pooled features.
pub fn apply_head(head: Option<&candle_nn::Linear>, pooled: &Tensor) -> Result<Option<Tensor>> {
    head.map(|h| h.forward(pooled)).transpose()
}

/// Checks the input is an f32 (N, 3, H, W) batch before a forward pass.
pub fn check_input(x: &Tensor) -> Result<()> {
    let (_, c, _, _) = x.dims4()?;
    if c != 3 || x.dtype() != DType::F32 {
        candle_core::bail!(
            "backbone input must be f32 (N, 3, H, W), got {:?} {:?}",
            x.dtype(),
            x.shape()
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {

    #[test]
    fn padded_max_pool_matches_explicit_minus_infinity_padding() {
        let x = Tensor::randn(0f32, 1., (2, 3, 11, 10), &Device::Cpu).unwrap();
        let ours = max_pool2d(&x, 3, 2, 1).unwrap();
        // Reference: pad with a value below every input, then candle's unpadded pool.
        let low = (x.min_all().unwrap().to_scalar::<f32>().unwrap() - 1.0) as f64;
        let padded = x
            .pad_with_zeros(2, 1, 1)
            .unwrap()
            .pad_with_zeros(3, 1, 1)
            .unwrap();
        let mask = Tensor::ones((2, 3, 11, 10), candle_core::DType::F32, &Device::Cpu)
            .unwrap()
            .pad_with_zeros(2, 1, 1)
            .unwrap()
            .pad_with_zeros(3, 1, 1)
            .unwrap();
        // Where the mask is 0 (padding) put `low`, elsewhere the input.
        let filled =
            ((&padded * &mask).unwrap() + ((1.0 - &mask).unwrap() * low).unwrap()).unwrap();
        let want = filled.max_pool2d_with_stride(3, 2).unwrap();
        assert_eq!(ours.dims(), want.dims());
        assert_eq!(max_abs_diff(&ours, &want), 0.0);
        assert!(max_pool2d(&x, 3, 2, 3).is_err());
    }
    use super::*;
    use candle_core::Device;

    /// Largest absolute elementwise difference.
    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b).unwrap().abs().unwrap();
        d.max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    /// Which of XFeat's NCHW layers run on `planar` (input channels, output channels): on AVX2
    /// all, on AVX-512 block1 and block2's 24-channel layers (planar's blocks of 6 beat `sgemm`
    /// there) but not block3's first, 24 -> 64 (its depth 216 is `sgemm`'s on AVX-512).
    #[test]
    fn planar_takes_xfeat_block1_and_block2_on_avx512_and_every_shallow_layer_on_avx2() {
        let depth = |c_in: usize| c_in * 9;
        let on = |isa: Isa, c_in: usize, c_out: usize| depth(c_in) <= planar_max_depth(isa, c_out);
        let block1_2 = [(1, 4), (4, 8), (8, 8), (8, 24), (24, 24)];
        for (c_in, c_out) in block1_2 {
            assert!(on(Isa::Avx512, c_in, c_out), "{c_in} -> {c_out} on AVX-512");
            assert!(on(Isa::Avx2, c_in, c_out), "{c_in} -> {c_out} on AVX2");
            assert!(!on(Isa::Scalar, c_in, c_out));
        }
        assert!(!on(Isa::Avx512, 24, 64));
        assert!(on(Isa::Avx2, 24, 64));
        assert!(on(Isa::Avx2, 64, 64) && !on(Isa::Avx2, 128, 128));
    }

    /// The chain of 1x1 layers in one pass against the same layers one by one: the same bits,
    /// on ragged shapes (depths not a multiple of a tile, pixels not a multiple of a band,
    /// one output channel).
    #[test]
    fn a_chain_of_1x1_layers_gives_the_bits_of_the_layers_one_by_one() {
        let dev = Device::Cpu;
        let layer = |c_in: usize, c_out: usize| {
            let spec = ConvSpec::dense(c_in, c_out, 1, 1, Padding::Symmetric(0));
            let w = Tensor::randn(0f32, 0.3, (c_out, c_in, 1, 1), &dev).unwrap();
            let b = Tensor::randn(0f32, 0.1, (1, c_out, 1, 1), &dev).unwrap();
            ConvBn::from_folded(spec, w, b).unwrap()
        };
        for (dims, (n, h, w)) in [
            (vec![64, 64, 64, 65], (1, 60, 80)),
            (vec![37, 64, 1], (2, 7, 45)),
            (vec![16, 23], (3, 1, 1)),
        ] {
            let layers: Vec<ConvBn> = dims.windows(2).map(|d| layer(d[0], d[1])).collect();
            let with_acts: Vec<(&ConvBn, Act)> = layers
                .iter()
                .enumerate()
                .map(|(i, l)| {
                    (
                        l,
                        if i + 1 < layers.len() {
                            Act::Relu
                        } else {
                            Act::Identity
                        },
                    )
                })
                .collect();
            let chain = PointwiseChain::new(&with_acts);
            // A chain is built over f32 packed layers only (bf16 ones run layer by layer).
            let packed = layers
                .iter()
                .all(|l| matches!(&l.weight, Weight::Packed(p) if !p.0.is_bf16()));
            assert_eq!(chain.is_some(), packed, "{dims:?}");
            let Some(chain) = chain else { continue };
            let x = Tensor::randn(0f32, 1., (n, dims[0], h, w), &dev).unwrap();
            let mut want = x.clone();
            for (l, act) in &with_acts {
                want = l.forward_act(&want, *act).unwrap();
            }
            let got = chain.forward(&x).unwrap();
            assert_eq!(got.dims(), want.dims());
            let bits = |t: &Tensor| -> Vec<u32> {
                let v: Vec<f32> = t.flatten_all().unwrap().to_vec1().unwrap();
                v.iter().map(|x| x.to_bits()).collect()
            };
            assert_eq!(bits(&got), bits(&want), "{dims:?}");
        }
    }

    /// The folded unit against candle's stock convolution + `BatchNorm` on random weights.
    #[test]
    fn folded_conv_bn_matches_stock_conv_then_batch_norm() {
        use candle_nn::{BatchNormConfig, ModuleT, VarMap};
        let dev = Device::Cpu;
        let cases = [
            ConvSpec::dense(6, 10, 1, 1, Padding::Symmetric(0)),
            ConvSpec::dense(6, 10, 1, 2, Padding::Symmetric(0)),
            ConvSpec::dense(6, 10, 3, 1, Padding::Symmetric(1)),
            ConvSpec::dense(3, 8, 7, 2, Padding::Symmetric(3)),
            ConvSpec::dense(6, 10, 3, 2, Padding::TfSame),
            ConvSpec::depthwise(6, 5, 2, Padding::TfSame),
        ];
        for (i, spec) in cases.into_iter().enumerate() {
            let varmap = VarMap::new();
            let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
            let per_group = if spec.depthwise { 1 } else { spec.c_in };
            let c = spec.c_out;
            let shape = (c, per_group, spec.kernel, spec.kernel);
            let w = Tensor::randn(0f32, 0.3, shape, &dev).unwrap();
            let gamma = Tensor::rand(0.5f32, 1.5, c, &dev).unwrap();
            let beta = Tensor::randn(0f32, 0.5, c, &dev).unwrap();
            let mean = Tensor::randn(0f32, 0.5, c, &dev).unwrap();
            let var = Tensor::rand(0.2f32, 2.0, c, &dev).unwrap();
            {
                let mut data = varmap.data().lock().unwrap();
                for (name, t) in [
                    ("conv.weight", &w),
                    ("bn.weight", &gamma),
                    ("bn.bias", &beta),
                    ("bn.running_mean", &mean),
                    ("bn.running_var", &var),
                ] {
                    data.insert(name.into(), candle_core::Var::from_tensor(t).unwrap());
                }
            }
            let ours = ConvBn::new(spec, 1e-3, vb.pp("conv"), vb.pp("bn")).unwrap();
            let bn = candle_nn::batch_norm(
                c,
                BatchNormConfig {
                    eps: 1e-3,
                    ..Default::default()
                },
                vb.pp("bn"),
            )
            .unwrap();
            let x = Tensor::randn(0f32, 1., (2, spec.c_in, 13, 11), &dev).unwrap();
            let conv = if spec.depthwise {
                crate::kernels::depthwise::tests::stock_depthwise(&x, &w, spec.stride, spec.padding)
            } else {
                conv2d(&x, &w, spec.stride, spec.padding).unwrap()
            };
            let reference = bn.forward_t(&conv, false).unwrap();
            for (act, reference) in [
                (Act::Identity, reference.clone()),
                (Act::Relu, reference.relu().unwrap()),
                (Act::Relu6, relu6(&reference).unwrap()),
            ] {
                let got = ours.forward_act(&x, act).unwrap();
                assert_eq!(got.dims(), reference.dims(), "case {i}");
                let err = max_abs_diff(&got, &reference);
                // Under `POSEGNN_KERNELS=bf16` the dense layers round their operands to bf16.
                let tol = if kernels() == Kernels::Bf16 {
                    let size: f32 = reference
                        .abs()
                        .unwrap()
                        .max_all()
                        .unwrap()
                        .to_scalar()
                        .unwrap();
                    1e-4 + 2e-2 * size
                } else {
                    1e-4
                };
                assert!(err < tol, "case {i} {spec:?} {act:?}: {err}");
            }
        }
    }

    #[test]
    fn add_relu_matches_add_then_relu() {
        let dev = Device::Cpu;
        let y = Tensor::randn(0f32, 1., (2, 3, 70, 90), &dev).unwrap();
        let x = Tensor::randn(0f32, 1., (2, 3, 70, 90), &dev).unwrap();
        let want = (&y + &x).unwrap().relu().unwrap();
        let got = add_relu(y.copy().unwrap(), &x).unwrap();
        assert_eq!(max_abs_diff(&got, &want), 0.0);
        let other = Tensor::zeros((2, 3, 70, 91), DType::F32, &dev).unwrap();
        assert!(add_relu(y, &other).is_err());
    }
}
