//! ResNet50 (torchvision v1.5 layout: the stride sits on the 3x3 convolution), with torchvision /
//! timm checkpoint names: `conv1`, `bn1`, `layerL.B.convK` / `bnK`, `downsample.0/1`, `fc`.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::Features;
use super::conv::{self, Act, ConvBn, ConvSpec, Padding};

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
    fn new(c_in: usize, width: usize, stride: usize, vb: VarBuilder) -> Result<Self> {
        let c_out = width * EXPANSION;
        let cb = |spec, i: usize| {
            ConvBn::new(
                spec,
                BN_EPS,
                vb.pp(format!("conv{i}")),
                vb.pp(format!("bn{i}")),
            )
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
            Some(ConvBn::new(
                spec,
                BN_EPS,
                vb.pp("downsample.0"),
                vb.pp("downsample.1"),
            )?)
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
}

/// ResNet50 trunk, with the ImageNet classifier `fc` when the checkpoint has one.
#[derive(Debug, Clone)]
pub struct ResNet50 {
    conv1: ConvBn,
    layers: Vec<Vec<Bottleneck>>,
    fc: Option<candle_nn::Linear>,
}

impl ResNet50 {
    /// Pooled feature dimension.
    pub const DIM: usize = 2048;

    /// Loads the network; `fc` is optional.
    pub fn new(vb: VarBuilder) -> Result<Self> {
        let conv1 = ConvBn::new(
            ConvSpec::dense(3, 64, 7, 2, Padding::Symmetric(3)),
            BN_EPS,
            vb.pp("conv1"),
            vb.pp("bn1"),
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
                layer.push(Bottleneck::new(c_in, width, s, vb_l.pp(b.to_string()))?);
                c_in = width * EXPANSION;
            }
            layers.push(layer);
        }
        let fc = conv::optional_linear(&vb.pp("fc"), Self::DIM, 1000)?;
        Ok(Self { conv1, layers, fc })
    }

    /// Runs the trunk on a normalised (N, 3, H, W) batch.
    pub fn forward(&self, x: &Tensor) -> Result<Features> {
        conv::check_input(x)?;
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

    /// ImageNet logits from pooled features, when the checkpoint carries `fc`.
    pub fn logits(&self, pooled: &Tensor) -> Result<Option<Tensor>> {
        conv::apply_head(self.fc.as_ref(), pooled)
    }
}
