//! The types every kernel shares: the activation fused into a store, the padding rule, the
//! pointer through which several threads write disjoint parts of one output, the split of a
//! padded row into the phases of a stride-2 layer, and the allocator setting that keeps large
//! outputs' memory from one pass to the next. Nothing here depends on another kernel file;
//! every kernel file may depend on this one.

/// The activation applied to a convolution's output as it is stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Act {
    /// None (a projection).
    Identity,
    /// max(x, 0).
    Relu,
    /// min(max(x, 0), 6).
    Relu6,
}

impl Act {
    /// The activation of one value.
    #[inline(always)]
    pub fn apply(self, v: f32) -> f32 {
        match self {
            Act::Identity => v,
            Act::Relu => v.max(0.0),
            Act::Relu6 => v.clamp(0.0, 6.0),
        }
    }
}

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

/// An output buffer written by several threads through raw pointers (the pieces of one image
/// in `sgemm`, the rows of a layer in `nchwc` and `winograd`): two `&mut` slices of the same
/// buffer may not coexist even when their writes are disjoint.
#[derive(Debug, Clone, Copy)]
pub(crate) struct OutPtr {
    pub(crate) ptr: *mut f32,
    pub(crate) len: usize,
}
// SAFETY: an `OutPtr` is only shared between workers that write disjoint elements (the pieces
// of one image, the rows of one layer), while the buffer it points into is borrowed by the
// function that made it (`conv_product`, `DirectConv::run`, `Winograd::run`) for the whole loop.
unsafe impl Send for OutPtr {}
unsafe impl Sync for OutPtr {}

impl OutPtr {
    /// The `per_image` values of image `image` (which must lie inside this buffer).
    pub(crate) fn image(&self, image: usize, per_image: usize) -> OutPtr {
        assert!(
            (image + 1) * per_image <= self.len,
            "kernels: image {image} outside the output"
        );
        OutPtr {
            ptr: self.ptr.wrapping_add(image * per_image),
            len: per_image,
        }
    }
}

/// Room for `len` values in `out` (empty), left unwritten: a kernel whose units write every
/// element once skips the zeroing, which would make this thread own every line the other core
/// then writes (see `sgemm::conv_product`). Under test the room is NaN, so an element no unit
/// writes fails the kernels' tests. The caller sets the length once every element is written.
pub(crate) fn unwritten(out: &mut Vec<f32>, len: usize) -> &mut [std::mem::MaybeUninit<f32>] {
    out.reserve(len);
    let spare = &mut out.spare_capacity_mut()[..len];
    #[cfg(test)]
    spare.fill(std::mem::MaybeUninit::new(f32::NAN));
    spare
}

impl OutPtr {
    /// The room `unwritten` made, for several threads to write.
    pub(crate) fn over(spare: &mut [std::mem::MaybeUninit<f32>]) -> OutPtr {
        OutPtr {
            ptr: spare.as_mut_ptr().cast::<f32>(),
            len: spare.len(),
        }
    }
}

/// The first `len` values of a reused buffer, growing it when it is shorter (the contents are
/// whatever the last use left: callers overwrite what they read).
pub(crate) fn grown<T: Copy + Default>(buf: &mut Vec<T>, len: usize) -> &mut [T] {
    if buf.len() < len {
        buf.resize(len, T::default());
    }
    &mut buf[..len]
}

/// Input row `src` into the two phases of a padded row of a stride-2 layer (`row`: phase 0,
/// then phase 1, each `phase_len` long, whose padded column `r + 2 j` is phase `r`'s `j`):
/// input column `c` is padded column `c + pad`. Each phase takes as many values as it holds.
/// Pairs of columns rather than a step of two, so the compiler splits them with shuffles (the
/// copy by steps was a third of the time of XFeat's 4 -> 8 layer, 2.6 % of a serving core's).
pub(crate) fn split_phases(src: &[f32], pad: usize, row: &mut [f32], phase_len: usize) {
    let (p0, p1) = row.split_at_mut(phase_len.min(row.len()));
    let (even, odd) = if pad.is_multiple_of(2) {
        (p0, p1)
    } else {
        (p1, p0)
    };
    let (e0, o0) = ((pad / 2).min(even.len()), pad.div_ceil(2).min(odd.len()));
    let (even, odd) = (&mut even[e0..], &mut odd[o0..]);
    let pairs = src.chunks_exact(2);
    let (last, n) = (pairs.remainder().first().copied(), pairs.len());
    for (d, p) in even.iter_mut().zip(pairs.clone()) {
        *d = p[0];
    }
    for (d, p) in odd.iter_mut().zip(pairs) {
        *d = p[1];
    }
    if let (Some(v), Some(d)) = (last, even.get_mut(n)) {
        *d = v;
    }
}

/// bf16 bits of an f32 (in the low 16 bits), rounded to nearest even; NaN stays a quiet NaN.
/// The rounding of every bf16 kernel's operands (`sgemm::bf16`, `nchwc`'s bf16 tiles).
pub fn bf16_bits(v: f32) -> u32 {
    if v.is_nan() {
        return 0x7FC0;
    }
    let b = v.to_bits();
    (b + 0x7FFF + ((b >> 16) & 1)) >> 16
}

/// Allocations up to this size come from glibc's heaps rather than their own mapping.
const MMAP_THRESHOLD_BYTES: i32 = 256 << 20;
/// glibc gives free memory at a heap's top back to the kernel only beyond this much.
const TRIM_THRESHOLD_BYTES: i32 = 1 << 30;

/// Keeps the memory a pass frees for the next pass instead of handing it back to the kernel,
/// where glibc is the allocator; true when it took the settings.
///
/// The layers that run on candle tensors (EfficientNet-Lite0, XFeat) allocate each output
/// afresh. glibc maps every block above its threshold (at most 32 MB by its own adaptation)
/// on its own and unmaps it when freed, and trims its heaps' tops, so every page of the next
/// pass's outputs faults again: EfficientNet-Lite0 at batch 8 spent 17 % of its time in the
/// kernel. With the blocks kept it took 7.1-8.4 ms per image against 9.3-11.2 on a 2-vCPU
/// Zen 5, its peak memory 146 against 131 MB (batch 1: 65 against 46); batch 1 and 4 and
/// XFeat ran as fast as before (BENCHMARKS.md). The process keeps its high-water mark of
/// freed memory.
pub fn retain_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only sets glibc's allocator parameters (under its arena locks); it
        // reads and writes no memory of ours.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_the_settings_that_keep_freed_memory() {
        assert!(retain_freed_memory());
    }

    #[test]
    fn tf_same_padding_puts_the_odd_zero_last() {
        assert_eq!(Padding::TfSame.resolve(224, 3, 2), (0, 1, 112));
        assert_eq!(Padding::TfSame.resolve(112, 3, 1), (1, 1, 112));
        assert_eq!(Padding::TfSame.resolve(28, 5, 2), (1, 2, 14));
        assert_eq!(Padding::Symmetric(1).resolve(56, 3, 2), (1, 1, 28));
    }

    #[test]
    fn split_phases_is_the_step_of_two() {
        for w in [1usize, 2, 7, 8, 33] {
            for pad in 0..3 {
                for phase_len in [w.div_ceil(2), w.div_ceil(2) + 2, 3] {
                    let src: Vec<f32> = (0..w).map(|c| c as f32 + 1.0).collect();
                    let mut row = vec![0f32; 2 * phase_len];
                    split_phases(&src, pad, &mut row, phase_len);
                    // The definition: padded column c + pad is phase (c + pad) % 2's value
                    // (c + pad) / 2, where the phase holds it.
                    let mut want = vec![0f32; 2 * phase_len];
                    for (c, &v) in src.iter().enumerate() {
                        let (r, j) = ((c + pad) % 2, (c + pad) / 2);
                        if j < phase_len {
                            want[r * phase_len + j] = v;
                        }
                    }
                    assert_eq!(row, want, "w {w} pad {pad} phase {phase_len}");
                }
            }
        }
    }
}
