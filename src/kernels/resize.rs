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
}
