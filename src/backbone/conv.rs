//! Convolution building blocks shared by the backbones: padding rules, conv + batch norm, and a
//! depthwise-convolution kernel.
//!
//! candle's `conv2d` with `groups == channels` runs one tiny convolution per channel, which made
//! EfficientNet-Lite0 take ~0.9 s per image; [`DepthwiseConv2d`] is a direct kernel instead.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp2, DType, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use super::{nchwc, sgemm, simd, units};

/// How a convolution pads its input.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Padding {
    /// The same number of zeros on every side (PyTorch style).
    Symmetric(usize),
    /// TensorFlow "SAME": output = ceil(input / stride), the odd zero goes bottom / right.
    TfSame,
}

impl Padding {
    /// Returns (pad_before, pad_after, output_len) along one spatial axis.
    pub fn resolve(self, input: usize, kernel: usize, stride: usize) -> (usize, usize, usize) {
        match self {
            Padding::Symmetric(p) => (p, p, (input + 2 * p).saturating_sub(kernel) / stride + 1),
            Padding::TfSame => {
                let out = input.div_ceil(stride);
                let total = ((out - 1) * stride + kernel).saturating_sub(input);
                (total / 2, total - total / 2, out)
            }
        }
    }
}

/// Depthwise 2-D convolution (one k x k filter per channel, no bias) as a candle custom op.
///
/// Inputs: x (N, C, H, W) and weight (C, 1, kh, kw), both f32; as a three-input op also a
/// per-channel bias (C), added before `act` as each output is stored.
#[derive(Debug, Clone, Copy)]
pub struct DepthwiseConv2d {
    /// Stride, the same along both axes.
    pub stride: usize,
    /// Padding rule.
    pub padding: Padding,
    /// Applied to each output as it is stored.
    pub act: Act,
}

impl CustomOp2 for DepthwiseConv2d {
    fn name(&self) -> &'static str {
        "depthwise-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.run(s1, l1, s2, l2, None)
    }
}

impl candle_core::CustomOp3 for DepthwiseConv2d {
    fn name(&self) -> &'static str {
        "depthwise-conv2d-bias-act"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (CpuStorage::F32(b), Some((b0, b1))) = (s3, l3.contiguous_offsets()) else {
            candle_core::bail!("depthwise-conv2d: the bias must be contiguous f32");
        };
        self.run(s1, l1, s2, l2, Some(&b[b0..b1]))
    }
}

impl DepthwiseConv2d {
    fn run(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        bias: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = l1.shape().dims4()?;
        let (wc, one, kh, kw) = l2.shape().dims4()?;
        if wc != c || one != 1 {
            candle_core::bail!(
                "depthwise-conv2d: weight {:?} does not match {c} input channels",
                l2.shape()
            );
        }
        let (CpuStorage::F32(x), CpuStorage::F32(k)) = (s1, s2) else {
            candle_core::bail!("depthwise-conv2d: only f32 is implemented");
        };
        let (Some((x0, x1)), Some((k0, k1))) = (l1.contiguous_offsets(), l2.contiguous_offsets())
        else {
            candle_core::bail!("depthwise-conv2d: inputs must be contiguous");
        };
        let (x, k) = (&x[x0..x1], &k[k0..k1]);
        if let Some(b) = bias
            && b.len() != c
        {
            candle_core::bail!("depthwise-conv2d: {} biases for {c} channels", b.len());
        }
        let s = self.stride;
        let (pt, _, oh) = self.padding.resolve(h, kh, s);
        let (pl, _, ow) = self.padding.resolve(w, kw, s);
        let g = DwGeometry {
            h,
            w,
            kh,
            kw,
            s,
            pt,
            pl,
            oh,
            ow,
        };
        let mut out = vec![0f32; n * c * oh * ow];
        units::for_chunks_mut(
            &mut out,
            oh * ow,
            DwScratch::default,
            |scratch, plane, dst| {
                let src = &x[plane * h * w..(plane + 1) * h * w];
                let filt = &k[(plane % c) * kh * kw..(plane % c + 1) * kh * kw];
                let epi = DwEpilogue {
                    bias: bias.map_or(0.0, |b| b[plane % c]),
                    act: self.act,
                };
                simd::depthwise_plane_avx512(&g, src, filt, epi, dst, scratch);
            },
        );
        Ok((CpuStorage::F32(out), Shape::from((n, c, oh, ow))))
    }
}

/// A depthwise convolution's geometry, resolved once per call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DwGeometry {
    pub(crate) h: usize,
    pub(crate) w: usize,
    pub(crate) kh: usize,
    pub(crate) kw: usize,
    pub(crate) s: usize,
    pub(crate) pt: usize,
    pub(crate) pl: usize,
    pub(crate) oh: usize,
    pub(crate) ow: usize,
}

/// What a depthwise plane's outputs get as they are stored: the channel's bias, then `act`.
#[derive(Debug, Clone, Copy)]
pub struct DwEpilogue {
    pub(crate) bias: f32,
    pub(crate) act: Act,
}

impl DwEpilogue {
    #[inline(always)]
    fn apply(self, v: f32) -> f32 {
        let v = v + self.bias;
        match self.act {
            Act::Identity => v,
            Act::Relu => v.max(0.0),
            Act::Relu6 => v.clamp(0.0, 6.0),
        }
    }
}

/// One thread's padded plane, kept between planes of one geometry: every plane writes the same
/// positions, so the zeros around them need writing only when the geometry changes.
#[derive(Debug, Default)]
pub struct DwScratch {
    geometry: Option<DwGeometry>,
    pub(crate) data: Vec<f32>,
}

/// Copies one plane into `scratch` (see [`depthwise_plane`]); returns (phase length, row length).
pub fn pad_plane(g: &DwGeometry, src: &[f32], scratch: &mut DwScratch) -> (usize, usize) {
    let DwGeometry {
        h,
        w,
        kh,
        kw,
        s,
        pt,
        pl,
        oh,
        ow,
    } = *g;
    // Phase r of a padded row holds padded columns r, r + s, ...; output ox reads phase kx % s
    // at ox + kx / s. Whole groups of DW_LANES outputs are read, so phases are padded to them.
    let phase_len = ow.div_ceil(DW_LANES) * DW_LANES + (kw - 1) / s + 1;
    let row_len = s * phase_len;
    let rows = (oh - 1) * s + kh;
    if scratch.geometry != Some(*g) {
        scratch.data.clear();
        scratch.data.resize(rows * row_len, 0.0);
        scratch.geometry = Some(*g);
    }
    for (py, row) in scratch.data.chunks_exact_mut(row_len).enumerate() {
        let Some(iy) = py.checked_sub(pt).filter(|&iy| iy < h) else {
            continue;
        };
        let src_row = &src[iy * w..(iy + 1) * w];
        if s == 1 {
            row[pl..pl + w].copy_from_slice(src_row);
            continue;
        }
        for (r, phase) in row.chunks_exact_mut(phase_len).enumerate() {
            // Padded column r + s * j is input column r + s * j - pl.
            let j0 = pl.saturating_sub(r).div_ceil(s);
            let first = r + s * j0 - pl;
            for (d, &v) in phase[j0..]
                .iter_mut()
                .zip(src_row.iter().skip(first).step_by(s))
            {
                *d = v;
            }
        }
    }
    (phase_len, row_len)
}

/// Output columns computed together: one 16-lane register (four 4-lane ones on baseline x86-64).
const DW_LANES: usize = 16;

/// One channel plane of a depthwise convolution into `dst`.
///
/// The plane is first copied into `padded`: zero rows and columns around it, each row split
/// into its `s` phases (input columns of one residue mod s), so that for every tap the inputs
/// of DW_LANES neighbouring outputs are DW_LANES contiguous values and no bound is tested. Each
/// group of outputs then sums all kh * kw taps in registers and is stored once; adding tap by
/// tap into `dst` cost a load and a store of the output per tap.
#[inline(always)]
pub fn depthwise_plane(
    g: &DwGeometry,
    src: &[f32],
    filt: &[f32],
    epi: DwEpilogue,
    dst: &mut [f32],
    scratch: &mut DwScratch,
) {
    let DwGeometry {
        kh, kw, s, oh, ow, ..
    } = *g;
    let (phase_len, row_len) = pad_plane(g, src, scratch);
    let padded = &scratch.data;
    let groups = ow.div_ceil(DW_LANES);
    for oy in 0..oh {
        let dst_row = &mut dst[oy * ow..(oy + 1) * ow];
        for group in 0..groups {
            let ox0 = group * DW_LANES;
            let mut acc = [0f32; DW_LANES];
            for ky in 0..kh {
                let row = &padded[(oy * s + ky) * row_len..(oy * s + ky + 1) * row_len];
                for kx in 0..kw {
                    let wgt = filt[ky * kw + kx];
                    let at = (kx % s) * phase_len + kx / s + ox0;
                    let x: &[f32; DW_LANES] =
                        row[at..at + DW_LANES].try_into().expect("DW_LANES values");
                    for (a, v) in acc.iter_mut().zip(x) {
                        *a += wgt * v;
                    }
                }
            }
            let n = DW_LANES.min(ow - ox0);
            for (d, &a) in dst_row[ox0..ox0 + n].iter_mut().zip(&acc) {
                *d = epi.apply(a);
            }
        }
    }
}

/// The activation fused into a [`ConvBn`]'s bias add.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    /// None (a projection).
    Identity,
    /// max(x, 0).
    Relu,
    /// min(max(x, 0), 6).
    Relu6,
}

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

/// A [`ConvBn`]'s folded weight in one form only (ResNet50's are 100 MB; both would double it).
#[derive(Debug, Clone)]
enum Weight {
    /// (C_out, C_in / groups, k, k) for candle's matmul and the depthwise kernel.
    Tensor(Tensor),
    /// Packed for [`sgemm`] (dense convolutions on CPUs with AVX-512), with the bias as a
    /// plain vector.
    Packed(Arc<(sgemm::PackedWeights, Vec<f32>)>),
    /// Packed for the blocked-layout kernels: this layer reads and writes NCHWc tensors.
    Blocked(Arc<nchwc::Conv>),
}

/// Which kernels the dense convolutions use, from `POSEGNN_KERNELS`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kernels {
    /// Candle's matmul everywhere (`stock`): for comparisons and as a way out.
    Stock,
    /// [`sgemm`] in f32 where the CPU has AVX-512 (`fast`, the default).
    Fast,
    /// `fast` with ResNet50's 3x3 layers on the direct kernel rather than Winograd (`direct`):
    /// for comparisons.
    Direct,
    /// [`sgemm::amx`] in bf16 where the CPU has AMX (`bf16-amx`): faster, the features change
    /// slightly (BENCHMARKS.md measures by how much), never on unless asked.
    Bf16Amx,
}

fn kernels() -> Kernels {
    static CHOICE: std::sync::OnceLock<Kernels> = std::sync::OnceLock::new();
    *CHOICE.get_or_init(|| match std::env::var("POSEGNN_KERNELS").as_deref() {
        Ok("stock") => Kernels::Stock,
        Ok("bf16-amx") if sgemm::amx::available() => Kernels::Bf16Amx,
        Ok("bf16-amx") => {
            tracing::warn!(
                "POSEGNN_KERNELS=bf16-amx: no AMX on this CPU (or not permitted), using f32"
            );
            Kernels::Fast
        }
        Ok("fast") | Err(_) => Kernels::Fast,
        Ok("direct") => Kernels::Direct,
        Ok(other) => {
            tracing::warn!(
                "POSEGNN_KERNELS={other}: expected fast, direct, bf16-amx or stock; using fast"
            );
            Kernels::Fast
        }
    })
}

/// Whether the dense convolutions of ResNet50 run on the blocked layout ([`nchwc`]): the
/// default `fast` kernels on a CPU with AVX-512.
pub fn nchwc_enabled() -> bool {
    matches!(kernels(), Kernels::Fast | Kernels::Direct) && nchwc::available()
}

/// The (C_out, C_in / groups, k, k) weight with the batch norm folded in, and the (1, C, 1, 1)
/// bias: w' = w * gamma / sqrt(var + eps), b' = beta - mean * gamma / sqrt(var + eps).
fn fold(spec: ConvSpec, eps: f64, conv: VarBuilder, bn: VarBuilder) -> Result<(Tensor, Tensor)> {
    let per_group = if spec.depthwise { 1 } else { spec.c_in };
    let weight = conv.get((spec.c_out, per_group, spec.kernel, spec.kernel), "weight")?;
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
        let (c, k) = (spec.c_out, spec.c_in * spec.kernel * spec.kernel);
        let packed = match kernels() {
            _ if spec.depthwise || weight.device().is_cuda() => None,
            Kernels::Stock => None,
            Kernels::Fast | Kernels::Direct => {
                sgemm::PackedWeights::new(&weight.flatten_all()?.to_vec1()?, c, k)
            }
            Kernels::Bf16Amx => {
                sgemm::PackedWeights::bf16_amx(&weight.flatten_all()?.to_vec1()?, c, k)
            }
        };
        let weight = match packed {
            Some(p) => Weight::Packed(Arc::new((p, bias.flatten_all()?.to_vec1()?))),
            None => Weight::Tensor(weight),
        };
        Ok(Self::with_weight(spec, weight, bias))
    }

    /// Like [`ConvBn::new`], for the blocked layout ([`nchwc`]): the layer then reads NCHWc
    /// tensors whose zero border is its padding (planar ones for the stem) and writes
    /// `out_border` zeros around its output. Fails where [`nchwc_enabled`] is false or the
    /// shape has no blocked kernel.
    pub fn nchwc(
        spec: ConvSpec,
        eps: f64,
        conv: VarBuilder,
        bn: VarBuilder,
        out_border: usize,
    ) -> Result<Self> {
        let Padding::Symmetric(pad) = spec.padding else {
            candle_core::bail!("nchwc: only symmetric padding is implemented");
        };
        if spec.depthwise || !nchwc_enabled() {
            candle_core::bail!("nchwc: no blocked kernel for {spec:?} here");
        }
        let (weight, bias) = fold(spec, eps, conv, bn)?;
        let g = nchwc::Geometry {
            c_in: spec.c_in,
            c_out: spec.c_out,
            kernel: spec.kernel,
            stride: spec.stride,
            pad,
            planar: !spec.c_in.is_multiple_of(nchwc::LANES),
            out_border,
        };
        let blocked = nchwc::Conv::new(
            g,
            &weight.flatten_all()?.to_vec1()?,
            bias.flatten_all()?.to_vec1()?,
            kernels() == Kernels::Fast,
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
    pub fn blocked(&self) -> Option<&nchwc::Conv> {
        match &self.weight {
            Weight::Blocked(blocked) => Some(blocked),
            _ => None,
        }
    }

    /// relu(conv(x) + shortcut): the last convolution of a residual block with its add and
    /// ReLU applied as the product is stored.
    pub fn forward_add_relu(&self, x: &Tensor, shortcut: &Tensor) -> Result<Tensor> {
        match &self.weight {
            Weight::Packed(packed) => {
                return self.packed_forward(packed, x, Act::Relu, Some(shortcut));
            }
            Weight::Blocked(blocked) => return blocked.forward(x, Act::Relu, Some(shortcut)),
            Weight::Tensor(_) => {}
        }
        add_relu(self.forward(x)?, shortcut)
    }

    /// The [`sgemm`] path: the input as columns (itself for a 1x1 stride-1 convolution), one
    /// product per image with bias, residual and activation applied on store.
    fn packed_forward(
        &self,
        packed: &Arc<(sgemm::PackedWeights, Vec<f32>)>,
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

/// A dense convolution's product through [`sgemm`] on its (N, K, OH*OW) columns, optionally
/// with a residual (N, C_out, OH, OW) added before the activation.
struct PackedConv {
    packed: Arc<(sgemm::PackedWeights, Vec<f32>)>,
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
fn im2col_conv(x: &Tensor, weight: &Tensor, stride: usize, padding: Padding) -> Result<Tensor> {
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

    /// candle's own grouped convolution, with the padding applied explicitly.
    fn stock_depthwise(x: &Tensor, k: &Tensor, stride: usize, padding: Padding) -> Tensor {
        let (_, c, h, w) = x.dims4().unwrap();
        let (_, _, kh, kw) = k.dims4().unwrap();
        let (pt, pb, _) = padding.resolve(h, kh, stride);
        let (pl, pr, _) = padding.resolve(w, kw, stride);
        let x = x
            .pad_with_zeros(2, pt, pb)
            .unwrap()
            .pad_with_zeros(3, pl, pr)
            .unwrap();
        x.conv2d(k, 0, stride, 1, c).unwrap()
    }

    #[test]
    fn depthwise_kernel_matches_candle_grouped_conv() {
        let dev = Device::Cpu;
        for (n, c, h, w) in [(2, 8, 17, 12), (1, 3, 7, 7), (3, 5, 224 / 16, 224 / 16)] {
            for kernel in [3, 5] {
                for stride in [1, 2] {
                    for padding in [
                        Padding::TfSame,
                        Padding::Symmetric(kernel / 2),
                        Padding::Symmetric(0),
                    ] {
                        let x = Tensor::randn(0f32, 1., (n, c, h, w), &dev).unwrap();
                        let k = Tensor::randn(0f32, 1., (c, 1, kernel, kernel), &dev).unwrap();
                        let op = DepthwiseConv2d {
                            stride,
                            padding,
                            act: Act::Identity,
                        };
                        let ours = x.apply_op2_no_bwd(&k, &op).unwrap();
                        let reference = stock_depthwise(&x, &k, stride, padding);
                        assert_eq!(
                            ours.dims(),
                            reference.dims(),
                            "{padding:?} k{kernel} s{stride}"
                        );
                        let err = max_abs_diff(&ours, &reference);
                        assert!(err < 1e-4, "{padding:?} k{kernel} s{stride}: {err}");
                    }
                }
            }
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
                stock_depthwise(&x, &w, spec.stride, spec.padding)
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
                assert!(err < 1e-4, "case {i} {spec:?} {act:?}: {err}");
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

    #[test]
    fn tf_same_padding_puts_the_odd_zero_last() {
        assert_eq!(Padding::TfSame.resolve(224, 3, 2), (0, 1, 112));
        assert_eq!(Padding::TfSame.resolve(112, 3, 1), (1, 1, 112));
        assert_eq!(Padding::TfSame.resolve(28, 5, 2), (1, 2, 14));
        assert_eq!(Padding::Symmetric(1).resolve(56, 3, 2), (1, 1, 28));
    }

    #[test]
    fn depthwise_refuses_mismatched_or_non_f32_inputs() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((1, 4, 8, 8), DType::F32, &dev).unwrap();
        let op = DepthwiseConv2d {
            stride: 1,
            padding: Padding::TfSame,
            act: Act::Identity,
        };
        let wrong_channels = Tensor::zeros((3, 1, 3, 3), DType::F32, &dev).unwrap();
        assert!(x.apply_op2_no_bwd(&wrong_channels, &op).is_err());
        let f64_kernel = Tensor::zeros((4, 1, 3, 3), DType::F64, &dev).unwrap();
        assert!(
            x.to_dtype(DType::F64)
                .unwrap()
                .apply_op2_no_bwd(&f64_kernel, &op)
                .is_err()
        );
    }
}
