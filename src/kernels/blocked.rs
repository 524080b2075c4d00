//! A layer on the blocked layout on either of its kernels: the direct convolution of
//! [`nchwc`], or [`winograd`] for the stride-1 3x3 layers it suits. It sits above both, so
//! neither kernel file knows the other's caller.

use candle_core::{Result, Tensor};

use super::base::Act;
use super::nchwc::{Buffers, Dims, DirectConv, Geometry, Residual, Unsupported, forward_op};
use super::winograd::Winograd;

/// A blocked convolution: the direct kernel, or [`Winograd`] for the 3x3 layers it suits.
#[derive(Debug, Clone)]
pub enum Conv {
    /// [`DirectConv`].
    Direct(DirectConv),
    /// [`Winograd`] F(2x2, 3x3).
    Winograd(Winograd),
}

impl Conv {
    /// Packs a folded (c_out, c_in, k, k) weight and its bias: as [`Winograd`] when `winograd`
    /// and the layer suits it, else direct; in bf16 when `bf16` (where the CPU runs the bf16
    /// tiles: [`DirectConv::new_bf16`], and Winograd's products in F(2x2),
    /// [`Winograd::new_bf16`]). Alone on two threads F(2x2) in bf16 ran ResNet50's 3x3 layers
    /// in 132-186 us against F(4x4) f32's 196-232 and F(2x2) f32's 232-308, XFeat's 69-86
    /// against 87 except its 60x80 layer (300 against 257): kept for every layer, since
    /// F(4x4)'s rounding in bf16 is 13x F(2x2)'s.
    pub fn new(
        g: Geometry,
        weight: &[f32],
        bias: Vec<f32>,
        winograd: bool,
        bf16: bool,
    ) -> std::result::Result<Self, Unsupported> {
        // ResNet50's last stage too: its weights, 16/9 the size, come from memory at batch 1,
        // which then gains nothing (fastest 30.5 vs 30.1 ms) but loses nothing either, and
        // batch 8 gains 0.2-0.4 ms per image.
        let bf16 = bf16 && DirectConv::bf16_runs(&g);
        match (winograd && Winograd::suits(&g), bf16) {
            (true, true) => Winograd::new_bf16(g, weight, bias).map(Self::Winograd),
            (true, false) => Winograd::new(g, weight, bias).map(Self::Winograd),
            (false, true) => DirectConv::new_bf16(g, weight, bias).map(Self::Direct),
            (false, false) => DirectConv::new(g, weight, bias).map(Self::Direct),
        }
    }

    /// The layer's geometry.
    pub fn geometry(&self) -> Geometry {
        match self {
            Self::Direct(c) => c.geometry(),
            Self::Winograd(c) => c.geometry(),
        }
    }

    /// Values of the output, border included, for an input of `dims`.
    pub fn out_len(&self, dims: Dims) -> usize {
        match self {
            Self::Direct(c) => c.out_len(dims),
            Self::Winograd(c) => c.out_len(dims),
        }
    }

    /// [`DirectConv::run`] or [`Winograd::run`] (whose scratch maps come from `buffers`).
    pub fn run(
        &self,
        x: &[f32],
        dims: Dims,
        act: Act,
        residual: Residual<'_>,
        out: Vec<f32>,
        buffers: &Buffers,
    ) -> Result<(Vec<f32>, Dims)> {
        match self {
            Self::Direct(c) => c.run(x, dims, act, residual, out),
            Self::Winograd(c) => c.run(x, dims, act, residual, out, buffers),
        }
    }

    /// `act(conv(x) + bias (+ residual))` on a blocked (or, for the stem, planar) batch.
    pub fn forward(&self, x: &Tensor, act: Act, residual: Option<&Tensor>) -> Result<Tensor> {
        let buffers = Buffers::default();
        let run = |x: &[f32], dims: Dims, residual: Residual<'_>| {
            self.run(x, dims, act, residual, Vec::new(), &buffers)
        };
        forward_op(x, residual, self.geometry().planar, &run)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::nchwc::LANES;
    use candle_core::Device;

    #[test]
    fn the_candle_op_refuses_inputs_of_the_wrong_shape() {
        if crate::kernels::dispatch::products().is_none() {
            return;
        }
        let g = Geometry {
            c_in: 16,
            c_out: 64,
            kernel: 1,
            stride: 1,
            pad: 0,
            planar: false,
            out_border: 0,
        };
        let conv = Conv::Direct(DirectConv::new(g, &[0.0; 16 * 64], vec![0.0; 64]).unwrap());
        let dev = Device::Cpu;
        let wrong = Tensor::zeros((1, 2, 4, 4, LANES), candle_core::DType::F32, &dev).unwrap();
        assert!(conv.forward(&wrong, Act::Relu, None).is_err());
        let right = Tensor::zeros((1, 1, 4, 4, LANES), candle_core::DType::F32, &dev).unwrap();
        let bad_res = Tensor::zeros((1, 4, 3, 4, LANES), candle_core::DType::F32, &dev).unwrap();
        assert!(conv.forward(&right, Act::Relu, Some(&bad_res)).is_err());
        assert!(conv.forward(&right, Act::Relu, None).is_ok());
    }
}

#[cfg(test)]
mod choice {
    use super::*;

    #[test]
    fn winograd_where_it_suits_and_asked_the_direct_kernel_elsewhere() {
        if crate::kernels::dispatch::products().is_none() {
            return;
        }
        let g = Geometry {
            c_in: 16,
            c_out: 64,
            kernel: 3,
            stride: 2,
            pad: 1,
            planar: false,
            out_border: 0,
        };
        let w = vec![0.0; 16 * 64 * 9];
        let conv = Conv::new(g, &w, vec![0.0; 64], true, false).unwrap();
        assert!(matches!(conv, Conv::Direct(_)), "stride 2 stays direct");
        let g = Geometry { stride: 1, ..g };
        let conv = Conv::new(g, &w, vec![0.0; 64], true, false).unwrap();
        assert!(
            matches!(conv, Conv::Winograd(_)),
            "stride 1 3x3 takes Winograd"
        );
        let conv = Conv::new(g, &w, vec![0.0; 64], false, false).unwrap();
        assert!(matches!(conv, Conv::Direct(_)), "direct when asked");
    }
}

#[cfg(test)]
mod speed {
    use super::*;
    use crate::kernels::nchwc::{LANES, from_nchw, pad_planar};
    use candle_core::Device;

    /// Each layer shape (c_in, c_out, kernel, stride, pad, input h, w) alone on the blocked
    /// kernels (direct, Winograd where it suits, both in bf16 where the CPU has it), on pools
    /// of each of `threads`, in GFLOP/s; an input of fewer than 16 channels is read planar, as
    /// a stem's.
    fn measure(shapes: &[(usize, usize, usize, usize, usize, usize, usize)], threads: &[usize]) {
        if crate::kernels::dispatch::products().is_none() {
            return;
        }
        let dev = Device::Cpu;
        for &(c_in, c_out, k, s, pad, h, w) in shapes {
            let planar = !c_in.is_multiple_of(LANES);
            let g = Geometry {
                c_in,
                c_out,
                kernel: k,
                stride: s,
                pad,
                planar,
                out_border: 0,
            };
            let wt = vec![0.01f32; c_out * c_in * k * k];
            let ones = Tensor::ones((1, c_in, h, w), candle_core::DType::F32, &dev).unwrap();
            let x = if planar {
                pad_planar(&ones, pad).unwrap()
            } else {
                from_nchw(&ones, pad).unwrap()
            };
            let d = x.dims();
            let dims = (d[0], d[1], d[2], d[3]);
            let x: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
            let flops = 2.0 * (c_out * c_in * k * k * (h / s) * (w / s)) as f64;
            let bias = || vec![0.0; c_out];
            let mut convs = vec![Conv::Direct(DirectConv::new(g, &wt, bias()).unwrap())];
            if Winograd::suits(&g) {
                convs.push(Conv::Winograd(Winograd::new(g, &wt, bias()).unwrap()));
            }
            if DirectConv::bf16_runs(&g) {
                convs.push(Conv::Direct(DirectConv::new_bf16(g, &wt, bias()).unwrap()));
                if Winograd::suits(&g) {
                    convs.push(Conv::Winograd(Winograd::new_bf16(g, &wt, bias()).unwrap()));
                }
            }
            for conv in convs {
                let kind = match &conv {
                    Conv::Winograd(w) if w.is_bf16() => format!("winograd {:?} bf16", w.form()),
                    Conv::Winograd(w) => format!("winograd {:?}", w.form()),
                    Conv::Direct(d) if d.is_bf16() => "direct bf16".to_string(),
                    Conv::Direct(_) => "direct".to_string(),
                };
                let mut line = format!("{c_in}->{c_out} k{k} s{s} {h}x{w} {kind}:");
                let buffers = Buffers::default();
                for &threads in threads {
                    let pool = rayon::ThreadPoolBuilder::new()
                        .num_threads(threads)
                        .build()
                        .unwrap();
                    // The fastest of many single passes: this machine's noise only ever adds time.
                    let mut best = f64::MAX;
                    for _ in 0..(4e9 / flops) as usize + 20 {
                        let t = std::time::Instant::now();
                        let out = buffers.take(conv.out_len(dims));
                        let (out, _) = pool.install(|| {
                            conv.run(&x, dims, Act::Relu, Residual::None, out, &buffers)
                                .unwrap()
                        });
                        best = best.min(t.elapsed().as_secs_f64());
                        buffers.give(out);
                    }
                    line += &format!(
                        " {threads}T {:.0} GF/s ({:.0} us)",
                        flops / best / 1e9,
                        best * 1e6
                    );
                }
                println!("{line}");
            }
        }
    }

    /// ResNet50 layer shapes alone, on one thread and on two. A measurement, not a check:
    /// `cargo test --release --lib direct_conv_alone -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn direct_conv_alone() {
        let square = |(c_in, c_out, k, s, pad, h)| (c_in, c_out, k, s, pad, h, h);
        let shapes = [
            (64, 64, 1, 1, 0, 56),
            (256, 64, 1, 1, 0, 56),
            (64, 256, 1, 1, 0, 56),
            (64, 64, 3, 1, 1, 56),
            (128, 128, 3, 1, 1, 28),
            (256, 256, 3, 1, 1, 14),
            (1024, 256, 1, 1, 0, 14),
            (512, 512, 3, 1, 1, 7),
            (64, 64, 3, 1, 1, 7),
            (128, 128, 3, 1, 1, 7),
            (512, 512, 3, 1, 1, 14),
            (512, 64, 3, 1, 1, 7),
            (2048, 512, 1, 1, 0, 7),
            (512, 2048, 1, 1, 0, 7),
        ]
        .map(square);
        measure(&shapes, &[1, 2]);
    }

    /// Every distinct convolution of ResNet50 at 224x224 (c_in, c_out, kernel, stride, pad,
    /// input side; how many times the network has it), on two threads, to set beside
    /// onnxruntime's per-layer profile (`benches/peers/ort_layers.py`): `cargo test --release
    /// --lib resnet50_layers_alone -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn resnet50_layers_alone() {
        let layers = [
            ((3, 64, 7, 2, 3, 224), 1),
            ((64, 64, 1, 1, 0, 56), 1),
            ((64, 64, 3, 1, 1, 56), 3),
            ((64, 256, 1, 1, 0, 56), 4),
            ((256, 64, 1, 1, 0, 56), 2),
            ((256, 128, 1, 1, 0, 56), 1),
            ((128, 128, 3, 2, 1, 56), 1),
            ((256, 512, 1, 2, 0, 56), 1),
            ((128, 512, 1, 1, 0, 28), 4),
            ((512, 128, 1, 1, 0, 28), 3),
            ((128, 128, 3, 1, 1, 28), 3),
            ((512, 256, 1, 1, 0, 28), 1),
            ((256, 256, 3, 2, 1, 28), 1),
            ((512, 1024, 1, 2, 0, 28), 1),
            ((256, 1024, 1, 1, 0, 14), 6),
            ((1024, 256, 1, 1, 0, 14), 5),
            ((256, 256, 3, 1, 1, 14), 5),
            ((1024, 512, 1, 1, 0, 14), 1),
            ((512, 512, 3, 2, 1, 14), 1),
            ((1024, 2048, 1, 2, 0, 14), 1),
            ((512, 2048, 1, 1, 0, 7), 3),
            ((2048, 512, 1, 1, 0, 7), 2),
            ((512, 512, 3, 1, 1, 7), 2),
        ];
        for ((c_in, c_out, k, s, pad, h), n) in layers {
            println!("x{n}");
            measure(&[(c_in, c_out, k, s, pad, h, h)], &[2]);
        }
    }

    /// XFeat's layers of 64 and more output channels (at 640x480) on the blocked kernels, on
    /// two threads, to set beside `planar_against_im2col`: `cargo test --release --lib
    /// xfeat_layers_blocked -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn xfeat_layers_blocked() {
        measure(
            &[
                (24, 64, 3, 2, 1, 120, 160),
                (64, 64, 3, 1, 1, 60, 80),
                (64, 64, 1, 1, 0, 60, 80),
                (64, 64, 3, 2, 1, 60, 80),
                (64, 64, 3, 1, 1, 30, 40),
                (64, 128, 3, 2, 1, 30, 40),
                (128, 128, 3, 1, 1, 15, 20),
                (128, 64, 1, 1, 0, 15, 20),
            ],
            &[2],
        );
    }
}
