//! The elementwise kernels compiled a second time for AVX-512, chosen at run time.
//!
//! The crate is built for baseline x86-64 (SSE2) so one binary runs on any CPU; the loops that
//! the compiler vectorises (depthwise taps) then use 4-lane vectors. Compiling the same Rust
//! body again inside a `#[target_feature]` function gives 16-lane code, used only where the
//! CPU reports AVX-512.

use super::conv::{DwEpilogue, DwGeometry, DwScratch, depthwise_plane};

/// Whether this CPU runs the AVX-512 versions (checked once; the answer never changes).
pub fn has_avx512() -> bool {
    static WIDE: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *WIDE.get_or_init(|| {
        #[cfg(target_arch = "x86_64")]
        {
            std::arch::is_x86_feature_detected!("avx512f")
                && std::arch::is_x86_feature_detected!("avx512vl")
                && std::arch::is_x86_feature_detected!("fma")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    })
}

/// [`depthwise_plane`] as AVX-512 code where [`has_avx512`] holds, the baseline one elsewhere.
pub fn depthwise_plane_avx512(
    g: &DwGeometry,
    src: &[f32],
    filt: &[f32],
    epi: DwEpilogue,
    dst: &mut [f32],
    scratch: &mut DwScratch,
) {
    #[cfg(target_arch = "x86_64")]
    if has_avx512() && g.kh * g.kw <= wide::MAX_TAPS {
        // SAFETY: the CPU has every feature the function is compiled for (checked just above).
        return unsafe { wide::depthwise_plane(g, src, filt, epi, dst, scratch) };
    }
    depthwise_plane(g, src, filt, epi, dst, scratch)
}

#[cfg(target_arch = "x86_64")]
mod wide {
    use std::arch::x86_64::*;

    use super::{DwEpilogue, DwGeometry, DwScratch};
    use crate::backbone::conv::{Act, pad_plane};

    /// Taps handled here (7x7 at most); larger kernels take the baseline path.
    pub(super) const MAX_TAPS: usize = 49;

    /// [`super::depthwise_plane`] with each group of 16 outputs in one register.
    #[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
    pub(super) fn depthwise_plane(
        g: &DwGeometry,
        src: &[f32],
        filt: &[f32],
        epi: DwEpilogue,
        dst: &mut [f32],
        scratch: &mut DwScratch,
    ) {
        let (bias, zero, six) = (
            _mm512_set1_ps(epi.bias),
            _mm512_setzero_ps(),
            _mm512_set1_ps(6.0),
        );
        let DwGeometry {
            kh, kw, s, oh, ow, ..
        } = *g;
        let (phase_len, row_len) = pad_plane(g, src, scratch);
        let padded = &scratch.data;
        // Where each tap's inputs start relative to its output row's first padded row: no
        // division in the loop (the stride is only known at run time).
        let mut taps = [(0usize, 0f32); MAX_TAPS];
        let n_taps = kh * kw;
        for (t, slot) in taps.iter_mut().enumerate().take(n_taps) {
            let (ky, kx) = (t / kw, t % kw);
            *slot = (ky * row_len + (kx % s) * phase_len + kx / s, filt[t]);
        }
        for oy in 0..oh {
            let dst_row = &mut dst[oy * ow..(oy + 1) * ow];
            let base = oy * s * row_len;
            for ox0 in (0..ow).step_by(16) {
                let mut acc = _mm512_setzero_ps();
                for &(off, wgt) in &taps[..n_taps] {
                    let x = &padded[base + off + ox0..base + off + ox0 + 16];
                    // SAFETY: `x` is a slice of exactly 16 values.
                    let v = unsafe { _mm512_loadu_ps(x.as_ptr()) };
                    acc = _mm512_fmadd_ps(_mm512_set1_ps(wgt), v, acc);
                }
                acc = _mm512_add_ps(acc, bias);
                acc = match epi.act {
                    Act::Identity => acc,
                    Act::Relu => _mm512_max_ps(acc, zero),
                    Act::Relu6 => _mm512_min_ps(_mm512_max_ps(acc, zero), six),
                };
                let out = &mut dst_row[ox0..(ox0 + 16).min(ow)];
                let mask = ((1u32 << out.len()) - 1) as __mmask16;
                // SAFETY: the mask covers exactly `out.len()` lanes of `out`.
                unsafe { _mm512_mask_storeu_ps(out.as_mut_ptr(), mask, acc) };
            }
        }
    }
}
