//! XFeat ("Accelerated Features for Lightweight Image Matching", Potje et al., CVPR 2024): a
//! small CNN made for CPUs that gives, at 1/8 of the input's resolution, a 64-d descriptor map,
//! 65 keypoint logits per 8x8 cell and a reliability heatmap. Names follow the original
//! checkpoint (`skip1`, `block1`..`block5`, `block_fusion`, `heatmap_head`, `keypoint_head`;
//! each `BasicLayer` is `layer.0` convolution + `layer.1` batch norm without affine
//! parameters + ReLU). The semi-dense matcher's MLP (`fine_matcher`) is not used for sparse
//! matching and not loaded.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor};
use candle_nn::VarBuilder;

use crate::kernels::base::{Act, Padding};
use crate::kernels::conv::{ConvBn, ConvSpec, PointwiseChain};
use crate::kernels::{dispatch, nchwc, resize, units};

/// Batch-norm epsilon of the original layers (PyTorch's default).
const BN_EPS: f64 = 1e-5;
/// Instance-norm epsilon of the input normalisation (PyTorch's default).
const IN_EPS: f32 = 1e-5;

/// Conv2d -> BatchNorm2d(affine=False) -> ReLU, the original `BasicLayer`.
#[derive(Debug, Clone)]
pub struct BasicLayer {
    conv: ConvBn,
}

impl BasicLayer {
    /// `layer.0` (the convolution, no bias) and `layer.1` (the running statistics) under `vb`.
    pub fn new(
        vb: VarBuilder,
        c_in: usize,
        c_out: usize,
        kernel: usize,
        stride: usize,
    ) -> Result<Self> {
        let spec = ConvSpec::dense(c_in, c_out, kernel, stride, Padding::Symmetric(kernel / 2));
        let vb = vb.pp("layer");
        Ok(Self {
            conv: ConvBn::with_stats(spec, BN_EPS, vb.pp("0"), vb.pp("1"))?,
        })
    }

    /// The same on the blocked layout ([`ConvBn::with_stats_nchwc`]): it reads NCHWc values
    /// whose zero border is its padding (planar ones when `c_in` is no multiple of 16) and
    /// writes `out_border` zeros around its output.
    pub fn new_blocked(
        vb: VarBuilder,
        (c_in, c_out, kernel, stride): (usize, usize, usize, usize),
        out_border: usize,
    ) -> Result<Self> {
        let spec = ConvSpec::dense(c_in, c_out, kernel, stride, Padding::Symmetric(kernel / 2));
        let vb = vb.pp("layer");
        Ok(Self {
            conv: ConvBn::with_stats_nchwc(spec, BN_EPS, vb.pp("0"), vb.pp("1"), out_border)?,
        })
    }

    /// relu(bn(conv(x))), the norm folded into the convolution.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.conv.forward_act(x, Act::Relu)
    }
}

/// A run of [`BasicLayer`]s numbered 0.. under one prefix.
fn layers(vb: &VarBuilder, specs: &[(usize, usize, usize, usize)]) -> Result<Vec<BasicLayer>> {
    specs
        .iter()
        .enumerate()
        .map(|(i, &(c_in, c_out, k, s))| BasicLayer::new(vb.pp(i.to_string()), c_in, c_out, k, s))
        .collect()
}

/// [`layers`] on the blocked layout, each writing the border the next one reads: `borders[i]`
/// around layer `i`'s output.
fn layers_blocked(
    vb: &VarBuilder,
    specs: &[(usize, usize, usize, usize)],
    borders: &[usize],
) -> Result<Vec<BasicLayer>> {
    specs
        .iter()
        .zip(borders)
        .enumerate()
        .map(|(i, (&spec, &border))| BasicLayer::new_blocked(vb.pp(i.to_string()), spec, border))
        .collect()
}

fn forward_all(layers: &[BasicLayer], x: &Tensor) -> Result<Tensor> {
    layers.iter().try_fold(x.clone(), |x, l| l.forward(&x))
}

/// A head: its layers (ReLU each), then its output layer; in one pass where it has its chain.
fn forward_head(
    chain: &Option<PointwiseChain>,
    layers: &[BasicLayer],
    out: &ConvBn,
    x: &Tensor,
) -> Result<Tensor> {
    match chain {
        Some(c) => c.forward(x),
        None => out.forward(&forward_all(layers, x)?),
    }
}

/// `skip1`: a 4x4 average pool of the normalised gray image, a 1 -> 24 1x1 convolution with
/// bias, added to `block1`'s output. One pass instead of a pool, a convolution and an add, each
/// writing its own map (a tenth of block1's time).
#[derive(Debug, Clone)]
struct Skip1 {
    weight: Vec<f32>,
    bias: Vec<f32>,
}

impl Skip1 {
    /// `weight` (24, 1, 1, 1) and `bias` (24) under `vb` (`skip1.1`).
    fn new(vb: VarBuilder) -> Result<Self> {
        let weight = vb.get((24, 1, 1, 1), "weight")?.flatten_all()?.to_vec1()?;
        let bias = vb.get(24, "bias")?.to_vec1()?;
        Ok(Self { weight, bias })
    }

    /// `x1 + conv(avg_pool4(gray))` for `x1` (N, 24, H/4, W/4) and `gray` (N, 1, H, W).
    fn add_to(&self, x1: &Tensor, gray: &Tensor) -> Result<Tensor> {
        x1.contiguous()?.apply_op2_no_bwd(&gray.contiguous()?, self)
    }
}

impl CustomOp2 for Skip1 {
    fn name(&self) -> &'static str {
        "xfeat-skip1"
    }

    fn cpu_fwd(
        &self,
        xs: &CpuStorage,
        xl: &Layout,
        gs: &CpuStorage,
        gl: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (n, c, h4, w4) = xl.shape().dims4()?;
        let (gn, gc, h, w) = gl.shape().dims4()?;
        if (gn, gc, c) != (n, 1, self.bias.len()) || (h / 4, w / 4) != (h4, w4) {
            candle_core::bail!("xfeat: skip of {:?} onto {:?}", gl.shape(), xl.shape());
        }
        let (CpuStorage::F32(x), Some((x0, x1)), CpuStorage::F32(g), Some((g0, g1))) =
            (xs, xl.contiguous_offsets(), gs, gl.contiguous_offsets())
        else {
            candle_core::bail!("xfeat: the skip's inputs must be contiguous f32");
        };
        let (g, x) = (&g[g0..g1], &x[x0..x1]);
        let plane = h4 * w4;
        let mut pooled = vec![0f32; n * plane];
        units::for_chunks_mut(
            &mut pooled,
            w4,
            || (),
            |_, row, dst| {
                let (image, y) = (row / h4, row % h4);
                let src = &g[image * h * w..(image + 1) * h * w];
                // Summed as candle's avg_pool2d sums: the window's rows, each left to right.
                for (px, p) in dst.iter_mut().enumerate() {
                    let mut sum = 0f32;
                    for ky in 0..4 {
                        for &v in &src[(4 * y + ky) * w + 4 * px..][..4] {
                            sum += v;
                        }
                    }
                    *p = sum / 16.0;
                }
            },
        );
        let mut out = vec![0f32; n * c * plane];
        units::for_chunks_mut(
            &mut out,
            plane,
            || (),
            |_, p, dst| {
                let (image, channel) = (p / c, p % c);
                let (wc, bc) = (self.weight[channel], self.bias[channel]);
                let pool = &pooled[image * plane..(image + 1) * plane];
                let src = &x[p * plane..(p + 1) * plane];
                for ((d, &v), &q) in dst.iter_mut().zip(src).zip(pool) {
                    *d = v + (q * wc + bc);
                }
            },
        );
        Ok((CpuStorage::F32(out), Shape::from((n, c, h4, w4))))
    }
}

/// A plain 1x1 convolution with bias at index `i` under `vb`.
fn head(vb: &VarBuilder, i: usize, c_in: usize, c_out: usize) -> Result<ConvBn> {
    ConvBn::with_bias(
        ConvSpec::dense(c_in, c_out, 1, 1, Padding::Symmetric(0)),
        vb.pp(i.to_string()),
    )
}

/// The raw network outputs for a batch of N images of H x W (multiples of 32).
#[derive(Debug, Clone)]
pub struct XFeatOutput {
    /// Dense descriptors, (N, 64, H/8, W/8), not yet normalised.
    pub feats: Tensor,
    /// Keypoint logits, (N, 65, H/8, W/8): 64 positions of each 8x8 cell and "no keypoint".
    pub keypoint_logits: Tensor,
    /// Reliability, (N, 1, H/8, W/8), in (0, 1).
    pub heatmap: Tensor,
}

/// The XFeat network.
#[derive(Debug, Clone)]
pub struct XFeat {
    /// 4x4 average pool then a 1x1 convolution (1 -> 24), added to `block1`'s output.
    skip1: Skip1,
    block1: Vec<BasicLayer>,
    block2: Vec<BasicLayer>,
    block3: Vec<BasicLayer>,
    block4: Vec<BasicLayer>,
    block5: Vec<BasicLayer>,
    block_fusion: Vec<BasicLayer>,
    /// `block_fusion.2`: the last 1x1 convolution, no activation.
    fusion_out: ConvBn,
    heatmap_head: Vec<BasicLayer>,
    /// `heatmap_head.2`: 64 -> 1, then a sigmoid.
    heatmap_out: ConvBn,
    keypoint_head: Vec<BasicLayer>,
    /// `keypoint_head.3`: 64 -> 65 logits.
    keypoint_out: ConvBn,
    /// Each head's 1x1 layers in one pass, where they run on the f32 product kernel (a band
    /// of pixels through every layer: the same bits as layer by layer, tested in
    /// `kernels::conv`).
    heatmap_chain: Option<PointwiseChain>,
    keypoint_chain: Option<PointwiseChain>,
    /// `block3` to `block5` and `block_fusion` run on the blocked layout ([`nchwc`]; where
    /// the CPU has its kernels): their 64 and 128 channels suit its 16-channel blocks and
    /// Winograd, 2.5-5x the planar kernel's speed on those layers (`xfeat_layers_blocked`).
    blocked: bool,
}

impl XFeat {
    /// Descriptor dimension.
    pub const DIM: usize = 64;
    /// The output maps' stride in pixels.
    pub const STRIDE: usize = 8;
    /// Input sides must be multiples of this (the deepest level is at 1/32).
    pub const ALIGN: usize = 32;

    /// Loads the network from the original checkpoint's names.
    pub fn new(vb: VarBuilder) -> Result<Self> {
        let block =
            |name: &str, specs: &[(usize, usize, usize, usize)]| layers(&vb.pp(name), specs);
        let blocked = dispatch::nchwc_enabled();
        // The deep blocks, on the blocked layout with the borders their readers need.
        let deep = |name: &str, specs: &[(usize, usize, usize, usize)], borders: &[usize]| {
            if blocked {
                layers_blocked(&vb.pp(name), specs, borders)
            } else {
                layers(&vb.pp(name), specs)
            }
        };
        let fusion = vb.pp("block_fusion");
        let heat = vb.pp("heatmap_head");
        let kp = vb.pp("keypoint_head");
        Ok(Self {
            skip1: Skip1::new(vb.pp("skip1.1"))?,
            block1: block(
                "block1",
                &[(1, 4, 3, 1), (4, 8, 3, 2), (8, 8, 3, 1), (8, 24, 3, 2)],
            )?,
            block2: block("block2", &[(24, 24, 3, 1), (24, 24, 3, 1)])?,
            block3: deep(
                "block3",
                &[(24, 64, 3, 2), (64, 64, 3, 1), (64, 64, 1, 1)],
                &[1, 0, 1],
            )?,
            block4: deep(
                "block4",
                &[(64, 64, 3, 2), (64, 64, 3, 1), (64, 64, 3, 1)],
                &[1, 1, 1],
            )?,
            block5: deep(
                "block5",
                &[
                    (64, 128, 3, 2),
                    (128, 128, 3, 1),
                    (128, 128, 3, 1),
                    (128, 64, 1, 1),
                ],
                &[1, 1, 0, 0],
            )?,
            block_fusion: deep("block_fusion", &[(64, 64, 3, 1), (64, 64, 3, 1)], &[1, 0])?,
            fusion_out: head(&fusion, 2, 64, 64)?,
            heatmap_head: layers(&heat, &[(64, 64, 1, 1), (64, 64, 1, 1)])?,
            heatmap_out: head(&heat, 2, 64, 1)?,
            keypoint_head: layers(&kp, &[(64, 64, 1, 1), (64, 64, 1, 1), (64, 64, 1, 1)])?,
            keypoint_out: head(&kp, 3, 64, 65)?,
            heatmap_chain: None,
            keypoint_chain: None,
            blocked,
        }
        .with_chains())
    }

    /// The heads' one-pass forms, where their layers allow it.
    fn with_chains(mut self) -> Self {
        let chain = |layers: &[BasicLayer], out: &ConvBn| {
            let mut all: Vec<(&ConvBn, Act)> =
                layers.iter().map(|l| (&l.conv, Act::Relu)).collect();
            all.push((out, Act::Identity));
            PointwiseChain::new(&all)
        };
        self.heatmap_chain = chain(&self.heatmap_head, &self.heatmap_out);
        self.keypoint_chain = chain(&self.keypoint_head, &self.keypoint_out);
        self
    }

    /// The network on an (N, C, H, W) f32 batch (C = 3 for RGB in [0, 1], or 1 for grayscale;
    /// H and W multiples of [`XFeat::ALIGN`]). Runs on the kernels' thread pool.
    pub fn forward(&self, x: &Tensor) -> Result<XFeatOutput> {
        units::on_pool(|| self.forward_here(x))
    }

    fn forward_here(&self, x: &Tensor) -> Result<XFeatOutput> {
        let (_, _, h, w) = x.dims4()?;
        if x.dtype() != DType::F32 || h % Self::ALIGN != 0 || w % Self::ALIGN != 0 {
            candle_core::bail!(
                "xfeat: input must be f32 (N, C, H, W) with H and W multiples of {}, got {:?} {:?}",
                Self::ALIGN,
                x.dtype(),
                x.shape()
            );
        }
        let x = x.contiguous()?.apply_op1_no_bwd(&GrayInstanceNorm)?;
        let x1 = forward_all(&self.block1, &x)?;
        let x2 = forward_all(&self.block2, &self.skip1.add_to(&x1, &x)?)?;
        let fused = if self.blocked {
            self.deep_blocked(&x2)?
        } else {
            let x3 = forward_all(&self.block3, &x2)?;
            let x4 = forward_all(&self.block4, &x3)?;
            let x5 = forward_all(&self.block5, &x4)?;
            let (_, _, h3, w3) = x3.dims4()?;
            let x4 = resize::bilinear(&x4, h3, w3)?;
            let x5 = resize::bilinear(&x5, h3, w3)?;
            let fused = ((x3 + x4)? + x5)?;
            forward_all(&self.block_fusion, &fused)?
        };
        let feats = self.fusion_out.forward(&fused)?;
        let heatmap = candle_nn::ops::sigmoid(&forward_head(
            &self.heatmap_chain,
            &self.heatmap_head,
            &self.heatmap_out,
            &feats,
        )?)?;
        let cells = x.apply_op1_no_bwd(&Unfold8)?;
        let keypoint_logits = forward_head(
            &self.keypoint_chain,
            &self.keypoint_head,
            &self.keypoint_out,
            &cells,
        )?;
        Ok(XFeatOutput {
            feats,
            keypoint_logits,
            heatmap,
        })
    }

    /// `block3` to `block_fusion` on the blocked layout, from `block2`'s planar output to the
    /// fusion's planar output. Each layer writes the zero border its reader pads with, and the
    /// three scales are added without leaving the layout.
    fn deep_blocked(&self, x2: &Tensor) -> Result<Tensor> {
        // block3's first layer reads 24 planar channels, padded like the blocked stems.
        let x3 = forward_all(&self.block3, &nchwc::pad_planar(x2, 1)?)?;
        let x4 = forward_all(&self.block4, &x3)?;
        let x5 = forward_all(&self.block5, &x4)?;
        let fused = resize::add_upsampled_blocked(&x3, 1, &[(&x4, 1), (&x5, 0)])?;
        nchwc::to_nchw(&forward_all(&self.block_fusion, &fused)?)
    }
}

/// (N, C, H, W) -> (N, 1, H, W): the channels' mean, then each image standardised by its own
/// mean and (biased) variance, as the original's `x.mean(dim=1)` and `InstanceNorm2d(1)`.
struct GrayInstanceNorm;

impl CustomOp1 for GrayInstanceNorm {
    fn name(&self) -> &'static str {
        "gray-instance-norm"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = layout.shape().dims4()?;
        let (CpuStorage::F32(x), Some((x0, x1))) = (storage, layout.contiguous_offsets()) else {
            candle_core::bail!("xfeat: the input must be contiguous f32");
        };
        if c == 0 || h * w == 0 {
            candle_core::bail!("xfeat: empty input {n}x{c}x{h}x{w}");
        }
        let x = &x[x0..x1];
        let plane = h * w;
        let mut out = vec![0f32; n * plane];
        // Bands of rows on the pool: the channels' mean with each band's sums, then every
        // value standardised by its image's statistics.
        let band = w * 16;
        let bands = plane.div_ceil(band);
        let mut sums = vec![(0f64, 0f64); n * bands];
        {
            let mut pieces: Vec<(&mut [f32], &mut (f64, f64))> = out
                .chunks_mut(plane)
                .flat_map(|img| img.chunks_mut(band))
                .zip(sums.iter_mut())
                .collect();
            units::for_chunks_mut(
                &mut pieces,
                1,
                || (),
                |_, u, piece| {
                    let (gray, sum) = &mut piece[0];
                    let (image, start) = (u / bands, u % bands * band);
                    let src = &x[image * c * plane..(image + 1) * c * plane];
                    // The channels summed in order (the original's mean), a plane at a time.
                    let len = gray.len();
                    gray.copy_from_slice(&src[start..start + len]);
                    for ch in 1..c {
                        let run = &src[ch * plane + start..ch * plane + start + len];
                        for (g, &v) in gray.iter_mut().zip(run) {
                            *g += v;
                        }
                    }
                    if c > 1 {
                        gray.iter_mut().for_each(|g| *g /= c as f32);
                    }
                    // In f64: 307k values of similar size lose digits in f32. Eight running
                    // sums, not one, so the adds do not wait on each other.
                    let (mut s, mut q) = ([0f64; 8], [0f64; 8]);
                    let lanes = gray.chunks_exact(8);
                    for &v in lanes.remainder() {
                        s[0] += v as f64;
                        q[0] += (v as f64) * (v as f64);
                    }
                    for run in lanes {
                        for ((s, q), &v) in s.iter_mut().zip(q.iter_mut()).zip(run) {
                            *s += v as f64;
                            *q += (v as f64) * (v as f64);
                        }
                    }
                    **sum = (s.iter().sum(), q.iter().sum());
                },
            );
        }
        let stats: Vec<(f32, f32)> = sums
            .chunks(bands)
            .map(|s| {
                let (a, b) = s
                    .iter()
                    .fold((0f64, 0f64), |(a, b), &(x, y)| (a + x, b + y));
                let mean = a / plane as f64;
                // Biased variance, as InstanceNorm2d.
                let var = (b / plane as f64 - mean * mean).max(0.0);
                (mean as f32, 1.0 / (var as f32 + IN_EPS).sqrt())
            })
            .collect();
        units::for_chunks_mut(
            &mut out,
            band,
            || (),
            |_, u, gray| {
                let (mean, inv) = stats[u / bands];
                for g in gray.iter_mut() {
                    *g = (*g - mean) * inv;
                }
            },
        );
        Ok((CpuStorage::F32(out), Shape::from((n, 1, h, w))))
    }
}

/// (N, 1, H, W) -> (N, 64, H/8, W/8): each 8x8 cell's pixels as channels, channel ky*8+kx.
struct Unfold8;

impl CustomOp1 for Unfold8 {
    fn name(&self) -> &'static str {
        "unfold-8x8"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = layout.shape().dims4()?;
        let (CpuStorage::F32(x), Some((x0, x1))) = (storage, layout.contiguous_offsets()) else {
            candle_core::bail!("xfeat: the unfold input must be contiguous f32");
        };
        if c != 1 || h % 8 != 0 || w % 8 != 0 {
            candle_core::bail!("xfeat: unfold needs (N, 1, 8k, 8m), got {n}x{c}x{h}x{w}");
        }
        let x = &x[x0..x1];
        let (ch, cw) = (h / 8, w / 8);
        let mut out = vec![0f32; n * 64 * ch * cw];
        units::for_chunks_mut(
            &mut out,
            ch * cw,
            || (),
            |_, plane, dst| {
                let (image, k) = (plane / 64, plane % 64);
                let (ky, kx) = (k / 8, k % 8);
                let src = &x[image * h * w..(image + 1) * h * w];
                for (cy, row) in dst.chunks_exact_mut(cw).enumerate() {
                    let line = &src[(cy * 8 + ky) * w..(cy * 8 + ky + 1) * w];
                    for (cx, d) in row.iter_mut().enumerate() {
                        *d = line[cx * 8 + kx];
                    }
                }
            },
        );
        Ok((CpuStorage::F32(out), Shape::from((n, 64, ch, cw))))
    }
}

#[cfg(test)]
mod speed {
    use super::*;
    use candle_core::Device;

    /// Where the network's time goes at 640x480 on the kernels' threads: the best of 40 passes
    /// per segment, with the original weights. A measurement, not a check: `cargo test
    /// --release --lib xfeat_segments -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn xfeat_segments() {
        let shared = std::env::var_os("POSEGNN_SHARED_DIR")
            .map(std::path::PathBuf::from)
            .unwrap_or_else(|| {
                std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared")
            });
        let Ok(bytes) = std::fs::read(shared.join("weights/xfeat.safetensors")) else {
            println!(
                "skipped: no weights/xfeat.safetensors under {}",
                shared.display()
            );
            return;
        };
        let vb = VarBuilder::from_buffered_safetensors(bytes, DType::F32, &Device::Cpu).unwrap();
        let net = XFeat::new(vb).unwrap();
        let x = Tensor::rand(0f32, 1., (1, 1, 480, 640), &Device::Cpu).unwrap();
        let names = [
            "norm",
            "block1",
            "skip",
            "block2",
            "block3",
            "block4",
            "block5",
            "add",
            "fusion",
            "fusion_out",
            "heatmap",
            "keypoint",
            // The heads layer by layer, as they run where the chain does not: not in the sum.
            "heatmap 1x1",
            "keypoint 1x1",
        ];
        let mut best = [f64::MAX; 14];
        units::on_pool(|| {
            for _ in 0..40 {
                let mut at = 0;
                let mut t = std::time::Instant::now();
                let mut mark = |best: &mut [f64; 14]| {
                    best[at] = best[at].min(t.elapsed().as_secs_f64());
                    (at, t) = (at + 1, std::time::Instant::now());
                };
                let g = x.apply_op1_no_bwd(&GrayInstanceNorm).unwrap();
                mark(&mut best);
                let x1 = forward_all(&net.block1, &g).unwrap();
                mark(&mut best);
                let s = net.skip1.add_to(&x1, &g).unwrap();
                mark(&mut best);
                let x2 = forward_all(&net.block2, &s).unwrap();
                mark(&mut best);
                if !net.blocked {
                    println!("skipped: the blocked kernels are off on this CPU");
                    return;
                }
                let x3 = forward_all(&net.block3, &nchwc::pad_planar(&x2, 1).unwrap()).unwrap();
                mark(&mut best);
                let x4 = forward_all(&net.block4, &x3).unwrap();
                mark(&mut best);
                let x5 = forward_all(&net.block5, &x4).unwrap();
                mark(&mut best);
                let f = resize::add_upsampled_blocked(&x3, 1, &[(&x4, 1), (&x5, 0)]).unwrap();
                mark(&mut best);
                let f = nchwc::to_nchw(&forward_all(&net.block_fusion, &f).unwrap()).unwrap();
                mark(&mut best);
                let feats = net.fusion_out.forward(&f).unwrap();
                mark(&mut best);
                let (hh, ho) = (&net.heatmap_head, &net.heatmap_out);
                let heat = forward_head(&net.heatmap_chain, hh, ho, &feats).unwrap();
                candle_nn::ops::sigmoid(&heat).unwrap();
                mark(&mut best);
                let cells = g.apply_op1_no_bwd(&Unfold8).unwrap();
                let (kh, ko) = (&net.keypoint_head, &net.keypoint_out);
                forward_head(&net.keypoint_chain, kh, ko, &cells).unwrap();
                mark(&mut best);
                let heat = forward_head(&None, hh, ho, &feats).unwrap();
                candle_nn::ops::sigmoid(&heat).unwrap();
                mark(&mut best);
                let cells = g.apply_op1_no_bwd(&Unfold8).unwrap();
                forward_head(&None, kh, ko, &cells).unwrap();
                mark(&mut best);
            }
        });
        for (name, b) in names.iter().zip(best) {
            println!("{name:>10} {:6.0} us", b * 1e6);
        }
        println!("sum {:.0} us", best[..12].iter().sum::<f64>() * 1e6);
    }
}
