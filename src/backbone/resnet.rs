//! ResNet50 (torchvision v1.5 layout: the stride sits on the 3x3 convolution), with torchvision /
//! timm checkpoint names: `conv1`, `bn1`, `layerL.B.convK` / `bnK`, `downsample.0/1`, `fc`.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::Features;
use crate::kernels::base::{Act, Padding};
use crate::kernels::conv::{self, ConvBn, ConvSpec};
use crate::kernels::nchwc::{self, Buffers, Dims, Residual};
use crate::kernels::{blocked, dispatch};
use std::sync::Arc;

const BN_EPS: f64 = 1e-5;
const EXPANSION: usize = 4;

/// One bottleneck block: 1x1 reduce, 3x3 (strided), 1x1 expand, plus the shortcut.
#[derive(Debug, Clone)]
struct Bottleneck {
    conv1: ConvBn,
    conv2: ConvBn,
    conv3: ConvBn,
    downsample: Option<ConvBn>,
}

impl Bottleneck {
    fn new(
        c_in: usize,
        width: usize,
        stride: usize,
        blocked: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        let c_out = width * EXPANSION;
        let cb = |spec, i: usize| {
            let (conv, bn) = (vb.pp(format!("conv{i}")), vb.pp(format!("bn{i}")));
            // conv1 writes the zero border that is conv2's padding.
            let border = usize::from(i == 1);
            unit(spec, conv, bn, blocked, border)
        };
        let conv1 = cb(ConvSpec::dense(c_in, width, 1, 1, Padding::Symmetric(0)), 1)?;
        let conv2 = cb(
            ConvSpec::dense(width, width, 3, stride, Padding::Symmetric(1)),
            2,
        )?;
        let conv3 = cb(
            ConvSpec::dense(width, c_out, 1, 1, Padding::Symmetric(0)),
            3,
        )?;
        let downsample = if stride != 1 || c_in != c_out {
            let spec = ConvSpec::dense(c_in, c_out, 1, stride, Padding::Symmetric(0));
            let (conv, bn) = (vb.pp("downsample.0"), vb.pp("downsample.1"));
            Some(unit(spec, conv, bn, blocked, 0)?)
        } else {
            None
        };
        Ok(Self {
            conv1,
            conv2,
            conv3,
            downsample,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv1.forward_act(x, Act::Relu)?;
        let y = self.conv2.forward_act(&y, Act::Relu)?;
        let shortcut = match &self.downsample {
            Some(d) => d.forward(x)?,
            None => x.clone(),
        };
        self.conv3.forward_add_relu(&y, &shortcut)
    }

    /// [`Bottleneck::forward`] on blocked values outside candle: `x`'s buffer and the inner
    /// maps' go back to `buffers`; the output replaces the shortcut in its buffer.
    fn forward_blocked(
        &self,
        (x, dims): (Vec<f32>, Dims),
        buffers: &Buffers,
    ) -> Result<(Vec<f32>, Dims)> {
        let (y, d) = step(&self.conv1, &x, dims, Act::Relu, buffers)?;
        let (z, d) = step(&self.conv2, &y, d, Act::Relu, buffers)?;
        buffers.give(y);
        let shortcut = match &self.downsample {
            Some(down) => {
                let (s, _) = step(down, &x, dims, Act::Identity, buffers)?;
                buffers.give(x);
                s
            }
            None => x,
        };
        // The shortcut is not needed after: writing over it spares the memory traffic of a
        // third map (its cache lines are read for the sum anyway).
        let y =
            blocked(&self.conv3)?.run(&z, d, Act::Relu, Residual::InPlace, shortcut, buffers)?;
        buffers.give(z);
        Ok(y)
    }
}

/// `act(conv(x))` of a blocked layer into a buffer from `buffers`.
fn step(
    conv: &ConvBn,
    x: &[f32],
    dims: Dims,
    act: Act,
    buffers: &Buffers,
) -> Result<(Vec<f32>, Dims)> {
    let conv = blocked(conv)?;
    conv.run(
        x,
        dims,
        act,
        Residual::None,
        buffers.take(conv.out_len(dims)),
        buffers,
    )
}

/// The blocked kernel of a layer that [`unit`] built with `blocked`.
fn blocked(conv: &ConvBn) -> Result<&blocked::Conv> {
    conv.blocked().ok_or_else(|| {
        candle_core::Error::Msg("resnet50: a layer is not on the blocked layout".into())
    })
}

/// A convolution + batch norm, on the blocked layout when `blocked` (writing `border` zeros
/// around its output there).
fn unit(
    spec: ConvSpec,
    conv: VarBuilder,
    bn: VarBuilder,
    blocked: bool,
    border: usize,
) -> Result<ConvBn> {
    if blocked {
        ConvBn::nchwc(spec, BN_EPS, conv, bn, border)
    } else {
        ConvBn::new(spec, BN_EPS, conv, bn)
    }
}

/// ResNet50 trunk, with the ImageNet classifier `fc` when the checkpoint has one.
#[derive(Debug, Clone)]
pub struct ResNet50 {
    conv1: ConvBn,
    layers: Vec<Vec<Bottleneck>>,
    fc: Option<candle_nn::Linear>,
    /// Every convolution runs on NCHWc values ([`nchwc`]), the input and the last map are
    /// converted at the ends.
    blocked: bool,
    /// The blocked path's activations, reused from pass to pass (shared by clones).
    buffers: Arc<Buffers>,
}

impl ResNet50 {
    /// Pooled feature dimension.
    pub const DIM: usize = 2048;

    /// Loads the network; `fc` is optional.
    pub fn new(vb: VarBuilder) -> Result<Self> {
        let blocked = dispatch::nchwc_enabled();
        // The stem writes the zero border the max pool reads as its padding.
        let conv1 = unit(
            ConvSpec::dense(3, 64, 7, 2, Padding::Symmetric(3)),
            vb.pp("conv1"),
            vb.pp("bn1"),
            blocked,
            1,
        )?;
        let mut layers = Vec::with_capacity(4);
        let mut c_in = 64;
        for (l, (blocks, width, stride)) in [(3, 64, 1), (4, 128, 2), (6, 256, 2), (3, 512, 2)]
            .into_iter()
            .enumerate()
        {
            let vb_l = vb.pp(format!("layer{}", l + 1));
            let mut layer = Vec::with_capacity(blocks);
            for b in 0..blocks {
                let s = if b == 0 { stride } else { 1 };
                layer.push(Bottleneck::new(
                    c_in,
                    width,
                    s,
                    blocked,
                    vb_l.pp(b.to_string()),
                )?);
                c_in = width * EXPANSION;
            }
            layers.push(layer);
        }
        let fc = conv::optional_linear(&vb.pp("fc"), Self::DIM, 1000)?;
        Ok(Self {
            conv1,
            layers,
            fc,
            blocked,
            buffers: Arc::default(),
        })
    }

    /// Runs the trunk on a normalised (N, 3, H, W) batch.
    pub fn forward(&self, x: &Tensor) -> Result<Features> {
        conv::check_input(x)?;
        if self.blocked {
            let (pooled, map) = nchwc::on_planar(x, |x, dims| {
                let (y, dims) = self.trunk_blocked(x, dims)?;
                let features = nchwc::unblock(&y, dims);
                self.buffers.give(y);
                features
            })?;
            return Ok(Features { pooled, map });
        }
        let x = self.conv1.forward_act(x, Act::Relu)?;
        let mut x = conv::max_pool2d(&x, 3, 2, 1)?;
        for layer in &self.layers {
            for block in layer {
                x = block.forward(&x)?;
            }
        }
        let pooled = conv::global_avg_pool(&x)?;
        Ok(Features { pooled, map: x })
    }

    /// The trunk on planar (N, 3, H, W) values, every layer on the blocked layout in buffers
    /// kept between passes: the last map, blocked, in one of those buffers.
    fn trunk_blocked(&self, x: &[f32], dims: Dims) -> Result<(Vec<f32>, Dims)> {
        let buffers = &*self.buffers;
        // The stem reads the planar image with its padding of 3 as a zero border.
        let padded = buffers.take(nchwc::pad_planar_len(dims, 3));
        let (padded, d) = nchwc::pad_planar_run(x, dims, 3, padded)?;
        let (y, d) = step(&self.conv1, &padded, d, Act::Relu, buffers)?;
        buffers.give(padded);
        // The stem's output is non-negative (ReLU), as the blocked max pool requires.
        let pooled = buffers.take(nchwc::max_pool_len(d, 3, 2));
        let mut x = nchwc::max_pool_run(&y, d, 3, 2, pooled)?;
        buffers.give(y);
        for block in self.layers.iter().flatten() {
            x = block.forward_blocked(x, buffers)?;
        }
        Ok(x)
    }

    /// ImageNet logits from pooled features, when the checkpoint carries `fc`.
    pub fn logits(&self, pooled: &Tensor) -> Result<Option<Tensor>> {
        conv::apply_head(self.fc.as_ref(), pooled)
    }
}
