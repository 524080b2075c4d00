//! Bilinear resizing of NCHW maps with PyTorch's arithmetic (`F.interpolate(mode="bilinear",
//! align_corners=False)`, no antialiasing): XFeat upsamples its coarse pyramid levels with it,
//! and shrinks an input whose sides are not multiples of 32.

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};

use super::units;

/// For each output position along one axis: the two source positions and the second's weight.
fn taps(input: usize, output: usize) -> Vec<(usize, usize, f32)> {
    // PyTorch's area_pixel_compute_source_index: scale * (dst + 0.5) - 0.5, clamped at 0.
    let scale = input as f32 / output as f32;
    (0..output)
        .map(|d| {
            let src = (scale * (d as f32 + 0.5) - 0.5).max(0.0);
            let i0 = (src as usize).min(input - 1);
            let i1 = if i0 < input - 1 { i0 + 1 } else { i0 };
            (i0, i1, src - i0 as f32)
        })
        .collect()
}

/// The resize as a candle op on a contiguous f32 (N, C, H, W) tensor.
#[derive(Debug, Clone, Copy)]
struct Bilinear {
    oh: usize,
    ow: usize,
}

impl CustomOp1 for Bilinear {
    fn name(&self) -> &'static str {
        "resize-bilinear"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        let (n, c, h, w) = layout.shape().dims4()?;
        let (CpuStorage::F32(x), Some((x0, x1))) = (storage, layout.contiguous_offsets()) else {
            candle_core::bail!("resize: the input must be contiguous f32");
        };
        let (oh, ow) = (self.oh, self.ow);
        if h == 0 || w == 0 || oh == 0 || ow == 0 {
            candle_core::bail!("resize: {h}x{w} -> {oh}x{ow}");
        }
        let x = &x[x0..x1];
        let (rows, cols) = (taps(h, oh), taps(w, ow));
        let mut out = vec![0f32; n * c * oh * ow];
        units::for_chunks_mut(
            &mut out,
            oh * ow,
            || (),
            |_, plane, dst| {
                let src = &x[plane * h * w..(plane + 1) * h * w];
                for (dst_row, &(y0, y1, ly)) in dst.chunks_exact_mut(ow).zip(&rows) {
                    let (r0, r1) = (&src[y0 * w..(y0 + 1) * w], &src[y1 * w..(y1 + 1) * w]);
                    for (d, &(c0, c1, lx)) in dst_row.iter_mut().zip(&cols) {
                        // The same association as PyTorch's kernel: rows first, then columns.
                        let top = (1.0 - lx) * r0[c0] + lx * r0[c1];
                        let bottom = (1.0 - lx) * r1[c0] + lx * r1[c1];
                        *d = (1.0 - ly) * top + ly * bottom;
                    }
                }
            },
        );
        Ok((CpuStorage::F32(out), Shape::from((n, c, oh, ow))))
    }
}

/// `x` (N, C, H, W) resized to (N, C, oh, ow); a copy when the size is unchanged.
pub fn bilinear(x: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
    x.contiguous()?.apply_op1_no_bwd(&Bilinear { oh, ow })
}

/// `base + up(coarse[0]) + up(coarse[1]) + ...` on blocked maps ((N, C/16, H, W, 16), see
/// [`super::nchwc`]), each coarse map upsampled by [`bilinear`]'s arithmetic onto `base`'s
/// interior and added in order; every map has a zero border of its own width (`base_border`,
/// the second of each pair), which the sum keeps. The same values as leaving the layout,
/// resizing and adding planar maps (XFeat's three scales), without the four conversions.
pub fn add_upsampled_blocked(
    base: &Tensor,
    base_border: usize,
    coarse: &[(&Tensor, usize)],
) -> Result<Tensor> {
    let lanes = super::nchwc::LANES;
    let (n, blocks, hp, wp, l) = base.dims5()?;
    if l != lanes || hp < 2 * base_border || wp < 2 * base_border {
        candle_core::bail!("resize: base of shape {:?}", base.dims());
    }
    let (h, w) = (hp - 2 * base_border, wp - 2 * base_border);
    let mut out: Vec<f32> = base.flatten_all()?.to_vec1()?;
    let mut sources = Vec::with_capacity(coarse.len());
    for &(c, border) in coarse {
        let (cn, cb, chp, cwp, cl) = c.dims5()?;
        if (cn, cb, cl) != (n, blocks, lanes) || chp <= 2 * border || cwp <= 2 * border {
            candle_core::bail!(
                "resize: {:?} (border {border}) onto {:?}",
                c.dims(),
                base.dims()
            );
        }
        let (ch, cw) = (chp - 2 * border, cwp - 2 * border);
        let values: Vec<f32> = c.flatten_all()?.to_vec1()?;
        sources.push((values, (chp, cwp), border, taps(ch, h), taps(cw, w)));
    }
    if h == 0 || w == 0 {
        return Tensor::from_vec(out, base.shape(), base.device());
    }
    units::for_chunks_mut(
        &mut out,
        hp * wp * lanes,
        || (),
        |_, plane, dst| {
            for (values, (chp, cwp), border, rows, cols) in &sources {
                let src = &values[plane * chp * cwp * lanes..(plane + 1) * chp * cwp * lanes];
                // One position's 16 channels in the source, border skipped.
                let at = |y: usize, x: usize| {
                    let i = ((y + border) * cwp + x + border) * lanes;
                    &src[i..i + lanes]
                };
                for (y, &(y0, y1, ly)) in rows.iter().enumerate() {
                    for (x, &(c0, c1, lx)) in cols.iter().enumerate() {
                        let i = ((y + base_border) * wp + x + base_border) * lanes;
                        let d = &mut dst[i..i + lanes];
                        let (a, b, c, e) = (at(y0, c0), at(y0, c1), at(y1, c0), at(y1, c1));
                        for k in 0..lanes {
                            // As `bilinear`: rows first, then columns.
                            let top = (1.0 - lx) * a[k] + lx * b[k];
                            let bottom = (1.0 - lx) * c[k] + lx * e[k];
                            d[k] += (1.0 - ly) * top + ly * bottom;
                        }
                    }
                }
            }
        },
    );
    Tensor::from_vec(out, base.shape(), base.device())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn upsampling_by_two_matches_hand_computed_values() {
        // PyTorch: F.interpolate(tensor([[[[0., 1.], [2., 3.]]]]), (4, 4), mode="bilinear")
        // = [[0, .25, .75, 1], [.5, .75, 1.25, 1.5], [1.5, 1.75, 2.25, 2.5], [2, 2.25, 2.75, 3]].
        let x = Tensor::new(&[[[[0f32, 1.], [2., 3.]]]], &Device::Cpu).unwrap();
        let y = bilinear(&x, 4, 4).unwrap();
        let got: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        let want = [
            0.0, 0.25, 0.75, 1.0, 0.5, 0.75, 1.25, 1.5, 1.5, 1.75, 2.25, 2.5, 2.0, 2.25, 2.75, 3.0,
        ];
        assert_eq!(got, want);
    }

    #[test]
    fn the_same_size_is_a_copy_and_a_constant_stays_constant() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (2, 3, 7, 5), &dev).unwrap();
        let same = bilinear(&x, 7, 5).unwrap();
        let d = (&same - &x).unwrap().abs().unwrap().max_all().unwrap();
        assert_eq!(d.to_scalar::<f32>().unwrap(), 0.0);
        let c = Tensor::full(2.5f32, (1, 2, 15, 20), &dev).unwrap();
        for (oh, ow) in [(60, 80), (7, 3), (1, 1)] {
            let y = bilinear(&c, oh, ow).unwrap();
            assert_eq!(y.dims(), [1, 2, oh, ow]);
            let v: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
            assert!(v.iter().all(|&v| (v - 2.5).abs() < 1e-6));
        }
        assert!(bilinear(&c, 0, 4).is_err());
    }

    #[test]
    fn adding_upsampled_blocked_maps_equals_the_planar_resize_and_sum() {
        use crate::kernels::nchwc::{from_nchw, to_nchw};
        let dev = Device::Cpu;
        let base = Tensor::randn(0f32, 1., (2, 32, 12, 16), &dev).unwrap();
        let a = Tensor::randn(0f32, 1., (2, 32, 6, 8), &dev).unwrap();
        let b = Tensor::randn(0f32, 1., (2, 32, 3, 4), &dev).unwrap();
        let want = ((&base + bilinear(&a, 12, 16).unwrap()).unwrap()
            + bilinear(&b, 12, 16).unwrap())
        .unwrap();
        let got = add_upsampled_blocked(
            &from_nchw(&base, 1).unwrap(),
            1,
            &[
                (&from_nchw(&a, 1).unwrap(), 1),
                (&from_nchw(&b, 0).unwrap(), 0),
            ],
        )
        .unwrap();
        assert_eq!(got.dims(), [2, 2, 14, 18, 16]);
        // The border stays zero, the inside is the planar result bit for bit.
        let inside = got.narrow(2, 1, 12).unwrap().narrow(3, 1, 16).unwrap();
        let inside: Vec<f32> = to_nchw(&inside)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let want: Vec<f32> = want.flatten_all().unwrap().to_vec1().unwrap();
        assert_eq!(inside, want);
        let total: f32 = got.abs().unwrap().sum_all().unwrap().to_scalar().unwrap();
        let inner: f32 = want.iter().map(|v| v.abs()).sum();
        assert!((total - inner).abs() <= 1e-3 * inner);
        let wrong = Tensor::zeros((2, 1, 5, 5, 16), candle_core::DType::F32, &dev).unwrap();
        assert!(add_upsampled_blocked(&from_nchw(&base, 1).unwrap(), 1, &[(&wrong, 0)]).is_err());
    }
}
