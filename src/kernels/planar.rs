//! A direct convolution on planar (N, C, H, W) maps, for layers with few input channels at
//! high resolution: XFeat's first layers (1 -> 4 channels at 640x480, 4 -> 8 and 8 -> 8 at
//! 320x240, 8 -> 24), where unfolding the input into columns for a matrix product moves more
//! memory than the product does arithmetic (block1 took 14-24 ms of XFeat's 40 on two Zen 3
//! cores through im2col and candle's matmul).
//!
//! A unit of work is one band of output rows of one image. It first copies the input rows the
//! band reads, of every input channel, into a per-thread scratch with their zero padding, each
//! row split into its `stride` phases (input columns of one residue), so that for every tap
//! the inputs of [`STRIP`] neighbouring outputs are [`STRIP`] contiguous values. Then, for each
//! block of [`CO`] output channels ([`CO_WIDE`] where the layer's channels are a multiple of
//! it) and each strip, the accumulators stay in registers over all input channels and taps,
//! and are stored once with bias and activation.
//!
//! The loops are plain Rust that the compiler vectorises; [`dispatch`] picks the instance
//! compiled for the CPU (AVX-512 or AVX2 with fused multiply-adds, else baseline SSE2).

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

use super::base::{Act, split_phases, unwritten};
use super::dispatch::{self, Isa};
use super::units;

/// Output pixels per strip: two 8-lane registers (one 16-lane one with AVX-512).
pub const STRIP: usize = 16;
/// Output channels per block: 4 x 16 accumulators, 8 of AVX2's 16 registers.
pub const CO: usize = 4;
/// Output channels per block where the layer's are a multiple of it (XFeat's 24): 12 of
/// AVX2's registers, half again the multiply-adds per tap's loads and loop (Zen 3, the two
/// packings alternated in one process, best of 200 passes, the same bits: 24 -> 24 at 160x120
/// 0.84-0.92x the time, 8 -> 24 of stride 2 0.80-0.91x; blocks of 8 spill, 1.30-1.46x).
pub const CO_WIDE: usize = 6;
/// Output rows per unit of work.
const BAND: usize = 8;

/// A layer's shape.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Geometry {
    /// Input channels.
    pub c_in: usize,
    /// Output channels.
    pub c_out: usize,
    /// Square kernel size.
    pub kernel: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zeros on every side.
    pub pad: usize,
}

impl Geometry {
    /// Output (rows, columns) for an input of `h` x `w`.
    pub fn out_size(&self, h: usize, w: usize) -> (usize, usize) {
        let o = |n: usize| (n + 2 * self.pad).saturating_sub(self.kernel) / self.stride + 1;
        (o(h), o(w))
    }

    /// A 3x3 layer padded by one, the shape of every XFeat layer this kernel takes.
    #[cfg(test)]
    fn padded_3x3(c_in: usize, c_out: usize, stride: usize) -> Self {
        Self {
            c_in,
            c_out,
            kernel: 3,
            stride,
            pad: 1,
        }
    }
}

/// A convolution whose folded weights are packed for the kernel: per block of [`CO`] (or
/// [`CO_WIDE`]) output channels, per input channel, per tap, the block's weights (zero past
/// `c_out`).
#[derive(Debug, Clone)]
pub struct PlanarConv {
    g: Geometry,
    weights: Packed,
    bias: Vec<f32>,
}

/// The weights in blocks of one width or the other.
#[derive(Debug, Clone)]
enum Packed {
    Narrow(Vec<[f32; CO]>),
    Wide(Vec<[f32; CO_WIDE]>),
}

/// Per block of `B` output channels, per tap, the block's weights (zero past `c_out`).
fn pack<const B: usize>(weight: &[f32], c_out: usize, taps: usize) -> Vec<[f32; B]> {
    let mut weights = vec![[0f32; B]; c_out.div_ceil(B) * taps];
    for co in 0..c_out {
        let (b, lane) = (co / B, co % B);
        for t in 0..taps {
            weights[b * taps + t][lane] = weight[co * taps + t];
        }
    }
    weights
}

/// Why a layer cannot run on this kernel.
#[derive(Debug, thiserror::Error)]
#[error("planar conv: {0}")]
pub struct Unsupported(String);

/// Where a band's padded input lives, and its layout.
#[derive(Debug, Default)]
struct Scratch {
    data: Vec<f32>,
    /// The layout the data was zeroed for: its zeros are kept while it does not change.
    layout: Option<(usize, usize, usize)>,
}

impl PlanarConv {
    /// Packs a folded (c_out, c_in, k, k) weight and its bias.
    pub fn new(
        g: Geometry,
        weight: &[f32],
        bias: Vec<f32>,
    ) -> std::result::Result<Self, Unsupported> {
        let Geometry {
            c_in,
            c_out,
            kernel: k,
            stride,
            ..
        } = g;
        if c_in == 0 || c_out == 0 || k == 0 || stride == 0 || g.pad >= k {
            return Err(Unsupported(format!("{g:?}")));
        }
        if weight.len() != c_out * c_in * k * k || bias.len() != c_out {
            return Err(Unsupported(format!(
                "{} weights and {} biases for {g:?}",
                weight.len(),
                bias.len()
            )));
        }
        let taps = c_in * k * k;
        let weights = if c_out.is_multiple_of(CO_WIDE) {
            Packed::Wide(pack(weight, c_out, taps))
        } else {
            Packed::Narrow(pack(weight, c_out, taps))
        };
        Ok(Self { g, weights, bias })
    }

    /// The same layer in blocks of [`CO`] whatever its channels (the tests compare the two).
    #[cfg(test)]
    fn narrow(&self, weight: &[f32]) -> Self {
        let g = self.g;
        let taps = g.c_in * g.kernel * g.kernel;
        Self {
            weights: Packed::Narrow(pack(weight, g.c_out, taps)),
            ..self.clone()
        }
    }

    /// The layer's shape.
    pub fn geometry(&self) -> Geometry {
        self.g
    }

    /// `act(conv(x) + bias)` for a contiguous (n, c_in, h, w) input: the (n, c_out, oh, ow)
    /// output and its (oh, ow).
    pub fn run(
        &self,
        x: &[f32],
        (n, h, w): (usize, usize, usize),
        act: Act,
    ) -> Result<(Vec<f32>, (usize, usize))> {
        let g = self.g;
        if x.len() != n * g.c_in * h * w || h + 2 * g.pad < g.kernel || w + 2 * g.pad < g.kernel {
            candle_core::bail!(
                "planar conv: {} values for {n}x{}x{h}x{w} ({g:?})",
                x.len(),
                g.c_in
            );
        }
        let (oh, ow) = g.out_size(h, w);
        let bands = oh.div_ceil(BAND);
        let len = n * g.c_out * oh * ow;
        // Not zeroed first (as `sgemm`'s outputs): every element is written by one unit below,
        // and zeroing on this thread made it own every line the other core then writes
        // (`planar::speed`, XFeat's block1 alternated 3 times: the 1 -> 4 layer at 640x480
        // 465-470 us, zeroed first 557-581; the block 2.38-2.41 against 2.59-2.72 ms).
        let mut out: Vec<f32> = Vec::new();
        let spare = unwritten(&mut out, len);
        // One unit per (image, band): every output channel's rows of that band.
        let mut units: Vec<Vec<&mut [MaybeUninit<f32>]>> = (0..n * bands)
            .map(|_| Vec::with_capacity(g.c_out))
            .collect();
        for (p, plane) in spare.chunks_exact_mut(oh * ow).enumerate() {
            let image = p / g.c_out;
            for (b, rows) in plane.chunks_mut(BAND * ow).enumerate() {
                units[image * bands + b].push(rows);
            }
        }
        let isa = dispatch::isa();
        units::for_chunks_mut(&mut units, 1, Scratch::default, |scratch, u, unit| {
            let (image, band) = (u / bands, u % bands);
            let oy0 = band * BAND;
            let input = &x[image * g.c_in * h * w..(image + 1) * g.c_in * h * w];
            let band = Band {
                g,
                h,
                w,
                ow,
                oy0,
                oy1: (oy0 + BAND).min(oh),
            };
            let layout = band.pad(input, scratch);
            let (padded, out) = (&scratch.data, &mut unit[0]);
            match &self.weights {
                Packed::Narrow(w) => run_band(isa, &band, layout, padded, w, &self.bias, act, out),
                Packed::Wide(w) => run_band(isa, &band, layout, padded, w, &self.bias, act, out),
            }
        });
        // SAFETY: the units cover every (image, band), and `band` stores every element of its
        // rows: each block of channels below `c_out`, each row `oy0..oy1`, each strip of
        // `0..ow` (the last one cut to the row's end).
        unsafe { out.set_len(len) };
        Ok((out, (oh, ow)))
    }

    /// The layer as a candle op on an (N, c_in, H, W) f32 tensor.
    pub fn forward(&self, x: &Tensor, act: Act) -> Result<Tensor> {
        x.contiguous()?
            .apply_op1_no_bwd(&PlanarOp { conv: self, act })
    }
}

/// One unit's rows: output rows `oy0..oy1` of one image.
struct Band {
    g: Geometry,
    h: usize,
    w: usize,
    ow: usize,
    oy0: usize,
    oy1: usize,
}

impl Band {
    /// Copies the input rows this band reads into `scratch`, padded and split into phases;
    /// returns (phase length, row length, rows per channel).
    fn pad(&self, input: &[f32], scratch: &mut Scratch) -> (usize, usize, usize) {
        let Geometry {
            c_in,
            kernel: k,
            stride: s,
            pad,
            ..
        } = self.g;
        let (h, w) = (self.h, self.w);
        // Whole strips are read, so each phase holds every strip's values and the taps' reach.
        let phase_len = self.ow.div_ceil(STRIP) * STRIP + (k - 1) / s + 1;
        let row_len = s * phase_len;
        let rows = (BAND - 1) * s + k;
        let layout = (phase_len, row_len, rows);
        if scratch.layout != Some(layout) {
            scratch.data.clear();
            scratch.data.resize(c_in * rows * row_len, 0.0);
            scratch.layout = Some(layout);
        }
        let first = self.oy0 * s;
        let used = (self.oy1 - self.oy0 - 1) * s + k;
        for (c, plane) in scratch.data.chunks_exact_mut(rows * row_len).enumerate() {
            let src = &input[c * h * w..(c + 1) * h * w];
            for (r, row) in plane.chunks_exact_mut(row_len).take(used).enumerate() {
                // Padded row first + r is input row first + r - pad.
                let Some(iy) = (first + r).checked_sub(pad).filter(|&iy| iy < h) else {
                    row.fill(0.0);
                    continue;
                };
                let line = &src[iy * w..(iy + 1) * w];
                if s == 1 {
                    row[pad..pad + w].copy_from_slice(line);
                    continue;
                }
                if s == 2 {
                    split_phases(line, pad, row, phase_len);
                    continue;
                }
                for (phase_index, phase) in row.chunks_exact_mut(phase_len).enumerate() {
                    // Padded column phase_index + s * j is input column phase_index + s * j - pad.
                    let j0 = pad.saturating_sub(phase_index).div_ceil(s);
                    let col = phase_index + s * j0 - pad;
                    for (d, &v) in phase[j0..].iter_mut().zip(line.iter().skip(col).step_by(s)) {
                        *d = v;
                    }
                }
            }
        }
        layout
    }
}

/// [`band`] on the best backend [`dispatch::isa`] allows.
#[allow(clippy::too_many_arguments)]
fn run_band<const B: usize>(
    isa: Isa,
    b: &Band,
    layout: (usize, usize, usize),
    padded: &[f32],
    weights: &[[f32; B]],
    bias: &[f32],
    act: Act,
    out: &mut [&mut [MaybeUninit<f32>]],
) {
    #[cfg(target_arch = "x86_64")]
    {
        if isa >= Isa::Avx512 {
            // SAFETY: the CPU has every feature the function is compiled for (dispatch checked).
            return unsafe { wide::avx512(b, layout, padded, weights, bias, act, out) };
        }
        if isa >= Isa::Avx2 {
            // SAFETY: as above, for AVX2 and FMA.
            return unsafe { wide::avx2(b, layout, padded, weights, bias, act, out) };
        }
    }
    let _ = isa;
    band::<Separate, B>(b, layout, padded, weights, bias, act, out)
}

#[cfg(target_arch = "x86_64")]
mod wide {
    use super::*;

    #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
    pub(super) fn avx512<const B: usize>(
        b: &Band,
        layout: (usize, usize, usize),
        padded: &[f32],
        weights: &[[f32; B]],
        bias: &[f32],
        act: Act,
        out: &mut [&mut [MaybeUninit<f32>]],
    ) {
        band::<Fused, B>(b, layout, padded, weights, bias, act, out)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) fn avx2<const B: usize>(
        b: &Band,
        layout: (usize, usize, usize),
        padded: &[f32],
        weights: &[[f32; B]],
        bias: &[f32],
        act: Act,
        out: &mut [&mut [MaybeUninit<f32>]],
    ) {
        band::<Fused, B>(b, layout, padded, weights, bias, act, out)
    }
}

/// How a multiply-add is spelled for one backend: one fused instruction where the CPU has it,
/// a multiply and an add on the baseline (where `mul_add` would be a library call).
trait MulAdd {
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}

struct Fused;
impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

struct Separate;
impl MulAdd for Separate {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

/// The band's outputs: for each block of `B` channels, each row, each strip, every input
/// channel and tap summed in registers, then bias and activation on store.
#[inline(always)]
fn band<M: MulAdd, const B: usize>(
    b: &Band,
    (phase_len, row_len, rows): (usize, usize, usize),
    padded: &[f32],
    weights: &[[f32; B]],
    bias: &[f32],
    act: Act,
    out: &mut [&mut [MaybeUninit<f32>]],
) {
    let Geometry {
        c_in,
        c_out,
        kernel: k,
        stride: s,
        ..
    } = b.g;
    let ow = b.ow;
    let taps = c_in * k * k;
    // Where each tap's inputs start, from the strip's first input: no division in the loop.
    let offsets: Vec<usize> = (0..taps)
        .map(|t| {
            let (c, ky, kx) = (t / (k * k), t / k % k, t % k);
            c * rows * row_len + ky * row_len + (kx % s) * phase_len + kx / s
        })
        .collect();
    for block in 0..c_out.div_ceil(B) {
        let wb = &weights[block * taps..(block + 1) * taps];
        for oy in b.oy0..b.oy1 {
            let r0 = (oy - b.oy0) * s;
            for x0 in (0..ow).step_by(STRIP) {
                let acc = strip::<M, B>(&padded[r0 * row_len + x0..], &offsets, wb);
                let n = STRIP.min(ow - x0);
                let local = (oy - b.oy0) * ow + x0;
                for (lane, a) in acc.iter().enumerate() {
                    let co = block * B + lane;
                    if co >= c_out {
                        break;
                    }
                    let dst = &mut out[co][local..local + n];
                    for (d, &v) in dst.iter_mut().zip(a) {
                        d.write(act.apply(v + bias[co]));
                    }
                }
            }
        }
    }
}

/// One strip's `B` x [`STRIP`] sums over every tap. Returned by value and free of panics
/// (a tap outside `window` is skipped; `pad` sized the scratch so none is), so the
/// accumulators stay in registers for the whole loop: indexing that could panic kept them in
/// memory, one store per multiply-add.
#[inline(always)]
fn strip<M: MulAdd, const B: usize>(
    window: &[f32],
    offsets: &[usize],
    weights: &[[f32; B]],
) -> [[f32; STRIP]; B] {
    let mut acc = [[0f32; STRIP]; B];
    for (&off, w) in offsets.iter().zip(weights) {
        let Some(x) = window.get(off..off + STRIP) else {
            continue;
        };
        for (a, &wv) in acc.iter_mut().zip(w) {
            for (v, &xv) in a.iter_mut().zip(x) {
                *v = M::mul_add(xv, wv, *v);
            }
        }
    }
    acc
}

/// [`PlanarConv`] as a candle op.
struct PlanarOp<'a> {
    conv: &'a PlanarConv,
    act: Act,
}

impl CustomOp1 for PlanarOp<'_> {
    fn name(&self) -> &'static str {
        "planar-conv"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = layout.shape().dims4()?;
        let (CpuStorage::F32(x), Some((x0, x1))) = (storage, layout.contiguous_offsets()) else {
            candle_core::bail!("planar conv: the input must be contiguous f32");
        };
        if c != self.conv.g.c_in {
            candle_core::bail!(
                "planar conv: {c} input channels, expected {}",
                self.conv.g.c_in
            );
        }
        let (y, (oh, ow)) = self.conv.run(&x[x0..x1], (n, h, w), self.act)?;
        Ok((
            CpuStorage::F32(y),
            Shape::from((n, self.conv.g.c_out, oh, ow)),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Every shape XFeat's early layers have, ragged ones, and both strides, against candle's
    /// own convolution.
    #[test]
    fn matches_candle_conv2d() {
        let dev = Device::Cpu;
        // (n, c_in, c_out, h, w, k, stride, pad)
        let cases = [
            (1, 1, 4, 48, 64, 3, 1, 1),
            (2, 4, 8, 24, 32, 3, 2, 1),
            (1, 8, 8, 19, 37, 3, 1, 1),
            (1, 8, 24, 17, 23, 3, 2, 1),
            (1, 3, 5, 9, 9, 5, 2, 2),
            (1, 2, 6, 5, 40, 1, 1, 0),
            (1, 24, 24, 9, 15, 3, 1, 1),
        ];
        for (i, &(n, c_in, c_out, h, w, k, s, p)) in cases.iter().enumerate() {
            let x = Tensor::randn(0f32, 1., (n, c_in, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 0.3, (c_out, c_in, k, k), &dev).unwrap();
            let bias = Tensor::randn(0f32, 0.5, c_out, &dev).unwrap();
            let g = Geometry {
                c_in,
                c_out,
                kernel: k,
                stride: s,
                pad: p,
            };
            let conv = PlanarConv::new(
                g,
                &wt.flatten_all().unwrap().to_vec1().unwrap(),
                bias.to_vec1().unwrap(),
            )
            .unwrap();
            let want = x
                .conv2d(&wt, p, s, 1, 1)
                .unwrap()
                .broadcast_add(&bias.reshape((1, c_out, 1, 1)).unwrap())
                .unwrap()
                .relu()
                .unwrap();
            for threads in [1, 2, 3] {
                let pool = rayon::ThreadPoolBuilder::new()
                    .num_threads(threads)
                    .build()
                    .unwrap();
                let got = pool.install(|| conv.forward(&x, Act::Relu).unwrap());
                assert_eq!(got.dims(), want.dims(), "case {i}");
                let err = (&got - &want)
                    .unwrap()
                    .abs()
                    .unwrap()
                    .max_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap();
                assert!(err < 1e-4, "case {i} ({g:?}), {threads} threads: {err}");
            }
        }
    }

    /// Blocks of six channels sum each output's taps in the same order as blocks of four:
    /// the same bits, ragged strips and bands included.
    #[test]
    fn wide_blocks_give_the_bits_of_narrow_ones() {
        let dev = Device::Cpu;
        for (c_in, c_out, h, w, s) in [(24, 24, 11, 37, 1), (8, 24, 17, 23, 2), (3, 6, 9, 20, 1)] {
            let g = Geometry::padded_3x3(c_in, c_out, s);
            let wt = Tensor::randn(0f32, 0.3, (c_out, c_in, 3, 3), &dev).unwrap();
            let wt: Vec<f32> = wt.flatten_all().unwrap().to_vec1().unwrap();
            let bias: Vec<f32> = (0..c_out).map(|i| 0.1 * i as f32 - 0.5).collect();
            let wide = PlanarConv::new(g, &wt, bias).unwrap();
            assert!(matches!(wide.weights, Packed::Wide(_)), "{g:?}");
            let narrow = wide.narrow(&wt);
            let x = Tensor::randn(0f32, 1., (2, c_in, h, w), &dev).unwrap();
            let x: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
            let (a, _) = wide.run(&x, (2, h, w), Act::Relu).unwrap();
            let (b, _) = narrow.run(&x, (2, h, w), Act::Relu).unwrap();
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&a), bits(&b), "{g:?}");
        }
    }

    #[test]
    fn bad_shapes_are_refused() {
        let g = Geometry::padded_3x3(2, 4, 1);
        assert!(PlanarConv::new(g, &[0.0; 10], vec![0.0; 4]).is_err());
        let conv = PlanarConv::new(g, &[0.0; 72], vec![0.0; 4]).unwrap();
        let x = Tensor::zeros((1, 3, 8, 8), candle_core::DType::F32, &Device::Cpu).unwrap();
        assert!(conv.forward(&x, Act::Relu).is_err(), "wrong channel count");
        assert!(conv.run(&[0.0; 5], (1, 2, 2), Act::Relu).is_err());
    }
}

#[cfg(test)]
mod speed {
    use super::*;
    use crate::kernels::base::Padding;
    use crate::kernels::conv::im2col_conv;
    use crate::kernels::{sgemm, units};
    use candle_core::Device;

    /// XFeat's 3x3 layers at 640x480 on this kernel, on the im2col product and on the packed
    /// product, in GFLOP/s. A
    /// measurement, not a check: `cargo test --release --lib planar_against_im2col -- --ignored
    /// --nocapture`.
    #[test]
    #[ignore]
    fn planar_against_im2col() {
        let dev = Device::Cpu;
        // On the kernels' threads, as the networks run.
        units::on_pool(|| {
            // (c_in, c_out, stride, input h, w)
            for (c_in, c_out, s, h, w) in [
                (1, 4, 1, 480, 640),
                (4, 8, 2, 480, 640),
                (8, 8, 1, 240, 320),
                (8, 24, 2, 240, 320),
                (24, 24, 1, 120, 160),
                (24, 64, 2, 120, 160),
                (64, 64, 1, 60, 80),
                (64, 64, 2, 60, 80),
                (64, 64, 1, 30, 40),
                (64, 128, 2, 30, 40),
                (128, 128, 1, 15, 20),
            ] {
                let g = Geometry::padded_3x3(c_in, c_out, s);
                let wt = Tensor::randn(0f32, 0.1, (c_out, c_in, 3, 3), &dev).unwrap();
                let planar = PlanarConv::new(
                    g,
                    &wt.flatten_all().unwrap().to_vec1().unwrap(),
                    vec![0.0; c_out],
                )
                .unwrap();
                let x = Tensor::randn(0f32, 1., (1, c_in, h, w), &dev).unwrap();
                let (oh, ow) = g.out_size(h, w);
                let flops = 2.0 * (c_out * c_in * 9 * oh * ow) as f64;
                let best = |f: &dyn Fn()| {
                    let mut best = f64::MAX;
                    for _ in 0..(2e9 / flops) as usize + 10 {
                        let t = std::time::Instant::now();
                        f();
                        best = best.min(t.elapsed().as_secs_f64());
                    }
                    best
                };
                let tp = best(&|| {
                    planar.forward(&x, Act::Relu).unwrap();
                });
                let ts = best(&|| {
                    // The product path `ConvBn` had on AVX2 before `sgemm` ran there, and has on
                    // the scalar level (its bias add fused with the ReLU there; a separate ReLU here).
                    im2col_conv(&x, &wt, s, Padding::Symmetric(1))
                        .unwrap()
                        .relu()
                        .unwrap();
                });
                // The packed product reading the image unfolded while packing, as `ConvBn` runs
                // these layers where the planar kernel does not.
                let w_flat: Vec<f32> = wt.flatten_all().unwrap().to_vec1().unwrap();
                let tg = sgemm::PackedWeights::new(&w_flat, c_out, c_in * 9).map(|packed| {
                    let xs: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
                    let bias = vec![0.0; c_out];
                    let input = sgemm::Input::Unfold(sgemm::Unfold {
                        c: c_in,
                        h,
                        w,
                        kh: 3,
                        kw: 3,
                        stride: s,
                        pad_top: 1,
                        pad_left: 1,
                        oh,
                        ow,
                    });
                    let epi = sgemm::Epilogue {
                        bias: &bias,
                        residual: None,
                        act: Act::Relu,
                    };
                    best(&|| {
                        sgemm::conv_product(&packed, &xs, 1, input, epi).unwrap();
                    })
                });
                println!(
                    "{c_in}->{c_out} s{s} {h}x{w}: planar {:.0} us ({:.0} GF/s), im2col {:.0} us ({:.0} GF/s), sgemm {}",
                    tp * 1e6,
                    flops / tp / 1e9,
                    ts * 1e6,
                    flops / ts / 1e9,
                    tg.map_or("-".into(), |t| format!(
                        "{:.0} us ({:.0} GF/s)",
                        t * 1e6,
                        flops / t / 1e9
                    )),
                );
            }
        });
    }
}
