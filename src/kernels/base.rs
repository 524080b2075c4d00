//! The types every kernel shares: the activation fused into a store, the padding rule, and the
//! pointer through which several threads write disjoint parts of one output. Nothing here
//! depends on another kernel file; every kernel file may depend on this one.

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

/// The first `len` values of a reused buffer, growing it when it is shorter (the contents are
/// whatever the last use left: callers overwrite what they read).
pub(crate) fn grown<T: Copy + Default>(buf: &mut Vec<T>, len: usize) -> &mut [T] {
    if buf.len() < len {
        buf.resize(len, T::default());
    }
    &mut buf[..len]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tf_same_padding_puts_the_odd_zero_last() {
        assert_eq!(Padding::TfSame.resolve(224, 3, 2), (0, 1, 112));
        assert_eq!(Padding::TfSame.resolve(112, 3, 1), (1, 1, 112));
        assert_eq!(Padding::TfSame.resolve(28, 5, 2), (1, 2, 14));
        assert_eq!(Padding::Symmetric(1).resolve(56, 3, 2), (1, 1, 28));
    }
}
