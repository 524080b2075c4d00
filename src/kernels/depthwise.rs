//! Depthwise 2-D convolution (one k x k filter per channel) as a candle custom op: candle's
//! `conv2d` with `groups == channels` runs one tiny convolution per channel, which made
//! EfficientNet-Lite0 take ~0.9 s per image.
//!
//! One plane at a time: the plane is padded once into a per-thread scratch, then every group of
//! outputs sums all taps in registers and is stored once. The plane loop is plain Rust that the
//! compiler vectorises; on CPUs with a vector backend ([`dispatch::vector`]) the loop written
//! over [`simd`] keeps W outputs of up to 8 rows in registers, one chain of FMAs per row, so
//! the rows hide each other's FMA latency. Small planes are grouped into one unit of work.

use std::mem::MaybeUninit;

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape};

use super::base::{self, Act, Padding, split_phases};
use super::dispatch;
use super::simd::{self, Body, Simd};
use super::units;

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
        let offsets = tap_offsets(&g);
        let plane = oh * ow;
        // Several small planes to a unit of work: a 7x7 plane is ~60 FMAs, too few to pay for
        // taking a unit.
        let planes_per_unit = (UNIT_OUTPUTS / plane).max(1);
        let len = n * c * plane;
        let mut out = Vec::new();
        units::for_chunks_mut(
            base::unwritten(&mut out, len),
            planes_per_unit * plane,
            DwScratch::default,
            |scratch, unit, dst| {
                for (i, dst) in dst.chunks_exact_mut(plane).enumerate() {
                    let p = unit * planes_per_unit + i;
                    let src = &x[p * h * w..(p + 1) * h * w];
                    let filt = &k[(p % c) * kh * kw..(p % c + 1) * kh * kw];
                    let epi = DwEpilogue {
                        bias: bias.map_or(0.0, |b| b[p % c]),
                        act: self.act,
                    };
                    plane_on_isa(&g, &offsets, src, filt, epi, dst, scratch);
                }
            },
        );
        // SAFETY: every element is written by now: the units' chunks cover `len` in whole
        // planes, and both plane kernels store each of a plane's oh x ow outputs once (every
        // row, in groups of W or DW_LANES columns that cover it). A panic never gets here.
        unsafe { out.set_len(len) };
        Ok((CpuStorage::F32(out), Shape::from((n, c, oh, ow))))
    }
}

/// A depthwise convolution's geometry, resolved once per call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DwGeometry {
    h: usize,
    w: usize,
    kh: usize,
    kw: usize,
    s: usize,
    pt: usize,
    pl: usize,
    oh: usize,
    ow: usize,
}

/// What a depthwise plane's outputs get as they are stored: the channel's bias, then `act`.
#[derive(Debug, Clone, Copy)]
pub struct DwEpilogue {
    bias: f32,
    act: Act,
}

impl DwEpilogue {
    #[inline(always)]
    fn apply(self, v: f32) -> f32 {
        self.act.apply(v + self.bias)
    }
}

/// One thread's padded plane, kept between planes of one geometry: every plane writes the same
/// positions, so the zeros around them need writing only when the geometry changes.
#[derive(Debug, Default)]
pub struct DwScratch {
    geometry: Option<DwGeometry>,
    data: Vec<f32>,
}

/// The length of one phase of a padded row and of the row (its `s` phases).
fn padded_lengths(g: &DwGeometry) -> (usize, usize) {
    // Phase r of a padded row holds padded columns r, r + s, ...; output ox reads phase kx % s
    // at ox + kx / s. Whole groups of DW_LANES outputs are read, so phases are padded to them.
    let phase_len = g.ow.div_ceil(DW_LANES) * DW_LANES + (g.kw - 1) / g.s + 1;
    (phase_len, g.s * phase_len)
}

/// Copies one plane into `scratch` (see [`depthwise_plane`]); returns (phase length, row length).
fn pad_plane(g: &DwGeometry, src: &[f32], scratch: &mut DwScratch) -> (usize, usize) {
    let DwGeometry {
        h,
        w,
        kh,
        s,
        pt,
        pl,
        oh,
        ..
    } = *g;
    let (phase_len, row_len) = padded_lengths(g);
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
        if s == 2 {
            split_phases(src_row, pl, row, phase_len);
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
fn depthwise_plane(
    g: &DwGeometry,
    src: &[f32],
    filt: &[f32],
    epi: DwEpilogue,
    dst: &mut [MaybeUninit<f32>],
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
                d.write(epi.apply(a));
            }
        }
    }
}

/// One plane on the backend [`dispatch::vector`] reports.
fn plane_on_isa(
    g: &DwGeometry,
    offsets: &[usize; MAX_TAPS],
    src: &[f32],
    filt: &[f32],
    epi: DwEpilogue,
    dst: &mut [MaybeUninit<f32>],
    scratch: &mut DwScratch,
) {
    if let Some(vector) = dispatch::vector()
        && g.kh * g.kw <= MAX_TAPS
    {
        let body = Plane {
            g,
            offsets,
            src,
            filt,
            epi,
            dst,
            scratch,
        };
        // SAFETY: the CPU has the backend `dispatch` reports.
        return unsafe { simd::run(vector, body) };
    }
    depthwise_plane(g, src, filt, epi, dst, scratch)
}

/// Taps the register version handles (7x7 at most); larger kernels take the plain loop.
const MAX_TAPS: usize = 49;

/// [`depthwise_plane`] with W outputs of up to [`ROWS`] rows at a time in registers.
struct Plane<'a> {
    g: &'a DwGeometry,
    /// [`tap_offsets`] of `g`.
    offsets: &'a [usize; MAX_TAPS],
    src: &'a [f32],
    filt: &'a [f32],
    epi: DwEpilogue,
    dst: &'a mut [MaybeUninit<f32>],
    scratch: &'a mut DwScratch,
}

impl Body for Plane<'_> {
    type Out = ();

    #[inline(always)]
    unsafe fn run<S: Simd>(self) {
        let Plane {
            g,
            offsets,
            src,
            filt,
            epi,
            dst,
            scratch,
        } = self;
        let DwGeometry {
            kh, kw, s, oh, ow, ..
        } = *g;
        let (_, row_len) = pad_plane(g, src, scratch);
        let n_taps = kh * kw;
        let mut taps = [(0usize, 0f32); MAX_TAPS];
        for ((slot, &off), &wgt) in taps.iter_mut().zip(offsets).zip(&filt[..n_taps]) {
            *slot = (off, wgt);
        }
        let rows = Rows {
            padded: &scratch.data,
            taps: &taps[..n_taps],
            max_off: offsets[..n_taps].iter().copied().max().unwrap_or(0),
            row_len,
            s,
            ow,
            epi,
        };
        // Up to ROWS output rows at a time: each output's taps are one chain of dependent FMAs
        // (the same order as the plain loop, so the same bits), and a chain alone waits the
        // FMA's latency at every tap; the rows' independent chains share each tap's broadcast.
        // A plane of 7 rows is one group of 7, not 4 + 2 + 1 (three latency-bound passes).
        let mut oy = 0;
        while oy < oh {
            let n = (oh - oy).min(ROWS);
            let dst = &mut dst[oy * ow..(oy + n) * ow];
            // SAFETY: the CPU has `S` (`run`'s contract).
            unsafe {
                match n {
                    8 => rows.run::<S, 8>(oy, dst),
                    7 => rows.run::<S, 7>(oy, dst),
                    6 => rows.run::<S, 6>(oy, dst),
                    5 => rows.run::<S, 5>(oy, dst),
                    4 => rows.run::<S, 4>(oy, dst),
                    3 => rows.run::<S, 3>(oy, dst),
                    2 => rows.run::<S, 2>(oy, dst),
                    _ => rows.run::<S, 1>(oy, dst),
                }
            }
            oy += n;
        }
    }
}

/// Outputs a unit of work of [`DepthwiseConv2d`] covers at least (whole planes).
const UNIT_OUTPUTS: usize = 4096;

/// Where each tap's inputs start relative to its output row's first padded value in
/// [`pad_plane`]'s layout: computed once per layer, not per plane (four divisions a tap).
fn tap_offsets(g: &DwGeometry) -> [usize; MAX_TAPS] {
    let (phase_len, row_len) = padded_lengths(g);
    let mut offsets = [0; MAX_TAPS];
    for (t, slot) in offsets.iter_mut().enumerate().take(g.kh * g.kw) {
        let (ky, kx) = (t / g.kw, t % g.kw);
        *slot = ky * row_len + (kx % g.s) * phase_len + kx / g.s;
    }
    offsets
}

/// Output rows of one plane computed together in [`Plane`], at most: 8 accumulators (of
/// AVX2's 16 registers) keep both FMA units busy through their latency.
const ROWS: usize = 8;

/// What every group of output rows of one padded plane reads.
struct Rows<'a> {
    padded: &'a [f32],
    /// Each tap's offset from its output row's first padded value, and its weight.
    taps: &'a [(usize, f32)],
    /// The largest of the taps' offsets.
    max_off: usize,
    row_len: usize,
    s: usize,
    ow: usize,
    epi: DwEpilogue,
}

impl Rows<'_> {
    /// Output rows `oy..oy + R` into `dst` (R rows of `ow`), W outputs of each row at a time.
    ///
    /// # Safety
    /// The CPU has `S`.
    #[inline(always)]
    unsafe fn run<S: Simd, const R: usize>(&self, oy: usize, dst: &mut [MaybeUninit<f32>]) {
        let Rows {
            padded,
            taps,
            max_off,
            row_len,
            s,
            ow,
            epi,
        } = *self;
        // SAFETY (all `S` calls): the CPU has `S` (the caller's contract).
        let bias = unsafe { S::splat(epi.bias) };
        let bases: [usize; R] = std::array::from_fn(|r| (oy + r) * s * row_len);
        // The furthest read below: the last row's furthest tap at the last group of W outputs.
        // `pad_plane` pads each phase to whole groups of DW_LANES outputs (a multiple of W), so
        // it lies inside the padded plane; checked once here rather than at every tap, where
        // the checks took more instructions than the products.
        let last_ox = (ow - 1) / S::W * S::W;
        assert!(bases[R - 1] + max_off + last_ox + S::W <= padded.len());
        for ox in (0..ow).step_by(S::W) {
            // SAFETY: base + off + ox + W <= the bound asserted above for every row and tap.
            let starts: [*const f32; R] =
                std::array::from_fn(|r| unsafe { padded.as_ptr().add(bases[r] + ox) });
            let mut acc = [unsafe { S::zero() }; R];
            for &(off, wgt) in taps {
                let wv = unsafe { S::splat(wgt) };
                for r in 0..R {
                    // SAFETY: W values from `starts[r] + off`, inside `padded` (asserted above).
                    acc[r] = unsafe { S::fma(wv, S::load(starts[r].add(off)), acc[r]) };
                }
            }
            let n = S::W.min(ow - ox);
            for (r, &a) in acc.iter().enumerate() {
                let a = unsafe { simd::act::<S>(S::add(a, bias), epi.act) };
                let out = &mut dst[r * ow + ox..r * ow + ox + n];
                // SAFETY: the store covers exactly `out.len()` lanes of `out`.
                unsafe {
                    if n == S::W {
                        S::store(out.as_mut_ptr().cast(), a)
                    } else {
                        S::store_first(out.as_mut_ptr().cast(), a, n)
                    }
                }
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use candle_core::{DType, Device, Tensor};

    /// Largest absolute elementwise difference.
    fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
        let d = (a - b).unwrap().abs().unwrap();
        d.max_all().unwrap().to_scalar::<f32>().unwrap()
    }

    /// candle's own grouped convolution, with the padding applied explicitly.
    pub(crate) fn stock_depthwise(
        x: &Tensor,
        k: &Tensor,
        stride: usize,
        padding: Padding,
    ) -> Tensor {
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
        // The last two: more planes than one unit of work holds (several units of several
        // planes, filters taken across images), and planes of more than ROWS rows.
        for (n, c, h, w) in [
            (2, 8, 17, 12),
            (1, 3, 7, 7),
            (3, 5, 224 / 16, 224 / 16),
            (2, 101, 7, 7),
            (1, 4, 37, 21),
        ] {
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
