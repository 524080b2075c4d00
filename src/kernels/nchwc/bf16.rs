//! The blocked kernel's tile on AVX512-BF16 (`POSEGNN_KERNELS=bf16`): the same tile as the
//! f32 one (4 or 2 output blocks by up to 8 pixels, the whole depth or a chunk of it in
//! registers), whose products are `vdpbf16ps`: each instruction adds, to 16 f32 sums, two
//! products per lane, of a pair of consecutive input channels broadcast from the activation
//! and the pair of weights of each output channel. Twice the f32 FMA's products per
//! instruction, and half the weights' bytes, which at batch 1 come from memory on every pass.
//!
//! The inputs must then be bf16 too: a layer converts its input once ([`to_bf16`]) into a
//! copy of the same blocked layout, in which one pixel's channels 2q and 2q + 1 are one 32-bit
//! word, so that a pair is one broadcast, exactly as one f32 value is in the f32 tile. Sums,
//! bias, residual, activation and the output stay f32.

#[cfg(target_arch = "x86_64")]
use std::arch::x86_64::*;

use super::{LANES, Tile};
use crate::kernels::base::Act;
use crate::kernels::base::bf16_bits as bits;

/// The operands of one bf16 tile: as the f32 tile's, the input in bf16 and the weights as
/// pairs (`u32`: the lower input channel in the low half).
#[derive(Clone, Copy)]
pub(super) struct PairArgs<'a> {
    pub t: &'a Tile,
    pub x: *const u16,
    pub w: *const u32,
    pub bias: *const f32,
    /// Null, or the residual added to the first chunk's sums.
    pub res: *const f32,
    pub out: *mut f32,
    /// Lines of the next group's weights to prefetch (one per 16 pairs).
    pub pf: *const u32,
}

/// One tile of `blocks` output blocks by `px` pixels: 4 by 1-6, or 2 by 1-8.
///
/// # Safety
/// The CPU has AVX-512F, BW and BF16; the operands satisfy the f32 tile's contract
/// (`super::TileCall`) with every f32 offset of the input an offset in bf16 values, and the
/// weights `blocks * kernel^2 * 8` steps of `w_step` pairs.
pub(super) unsafe fn run_tile(blocks: usize, px: usize, a: PairArgs<'_>) {
    #[cfg(target_arch = "x86_64")]
    {
        // 4 blocks by 7 or 8 pixels would need more than the 32 registers; `super` never
        // asks for them (its 4-block tiles are at most 6 wide).
        assert!(
            (blocks == 4 && px <= 6) || (blocks == 2 && px <= 8),
            "nchwc bf16: no tile of {blocks} blocks by {px} pixels"
        );
        // SAFETY: the caller's.
        unsafe {
            match (blocks, px) {
                (4, 6) => tile::<6, 4>(a),
                (4, 5) => tile::<5, 4>(a),
                (4, 4) => tile::<4, 4>(a),
                (4, 3) => tile::<3, 4>(a),
                (4, 2) => tile::<2, 4>(a),
                (4, _) => tile::<1, 4>(a),
                (_, 8) => tile::<8, 2>(a),
                (_, 7) => tile::<7, 2>(a),
                (_, 6) => tile::<6, 2>(a),
                (_, 5) => tile::<5, 2>(a),
                (_, 4) => tile::<4, 2>(a),
                (_, 3) => tile::<3, 2>(a),
                (_, 2) => tile::<2, 2>(a),
                _ => tile::<1, 2>(a),
            }
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (blocks, px, a);
}

/// The body of [`run_tile`]: `V` output blocks (one register each) by `N` pixels.
///
/// No closures or iterator adaptors over vector values here: a closure is compiled without
/// this function's instruction set and left out of line (the Winograd transforms were 3x
/// slower for it).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
// Indexing by pixel and register keeps the accumulators a fixed grid the compiler holds in
// registers once the constant-bound loops are unrolled.
#[allow(clippy::needless_range_loop)]
unsafe fn tile<const N: usize, const V: usize>(a: PairArgs<'_>) {
    let PairArgs {
        t,
        x,
        w,
        bias,
        res,
        out,
        mut pf,
    } = a;
    let at =
        |v: usize, p: usize| v * t.plane_out + p * LANES + if p >= t.wrap { t.skip } else { 0 };
    // SAFETY (every raw access below): within the bounds the caller guarantees.
    // The three starts as three loops, not a branch per accumulator: with the branch inside,
    // the compiler kept a copy of every accumulator on the stack, stored after each product.
    let mut acc = [[_mm512_setzero_ps(); N]; V];
    if t.accumulate {
        for v in 0..V {
            for p in 0..N {
                acc[v][p] = unsafe { _mm512_loadu_ps(out.add(at(v, p))) };
            }
        }
    } else if res.is_null() {
        for v in 0..V {
            let b = unsafe { _mm512_loadu_ps(bias.add(v * LANES)) };
            for p in 0..N {
                acc[v][p] = b;
            }
        }
    } else {
        for v in 0..V {
            let b = unsafe { _mm512_loadu_ps(bias.add(v * LANES)) };
            for p in 0..N {
                acc[v][p] = _mm512_add_ps(b, unsafe { _mm512_loadu_ps(res.add(at(v, p))) });
            }
        }
    }
    let mut wp = w;
    // The input lines two blocks ahead, as in the f32 tile; a 64-byte line is 32 values here.
    let span = (N - 1) * t.px_stride + t.kernel * LANES;
    for b in 0..t.blocks {
        if b + 2 < t.blocks {
            let ahead = x.wrapping_add((b + 2) * t.block_stride);
            for ky in 0..t.kernel {
                let row = ahead.wrapping_add(ky * t.row_stride);
                let mut o = 0;
                while o < span {
                    _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(o).cast());
                    o += 2 * LANES;
                }
            }
        }
        let xb = unsafe { x.add(b * t.block_stride) };
        for ky in 0..t.kernel {
            let xr = unsafe { xb.add(ky * t.row_stride) };
            for kx in 0..t.kernel {
                let xk = unsafe { xr.add(kx * LANES) };
                for _ in 0..t.prefetch_per_tap {
                    _mm_prefetch::<_MM_HINT_T1>(pf.cast());
                    pf = pf.wrapping_add(LANES);
                }
                for q in 0..LANES / 2 {
                    let mut wv = [_mm512_setzero_si512(); V];
                    for v in 0..V {
                        wv[v] = unsafe { _mm512_loadu_si512(wp.add(v * LANES).cast()) };
                    }
                    for p in 0..N {
                        // The pair (channels 2q, 2q + 1) of pixel p: one 32-bit word.
                        let pair = unsafe {
                            xk.add(p * t.px_stride + 2 * q)
                                .cast::<i32>()
                                .read_unaligned()
                        };
                        let xv = _mm512_set1_epi32(pair);
                        for v in 0..V {
                            // SAFETY: __m512i and __m512bh are both 64 bytes of lanes.
                            acc[v][p] = unsafe {
                                _mm512_dpbf16_ps(
                                    acc[v][p],
                                    std::mem::transmute::<__m512i, __m512bh>(wv[v]),
                                    std::mem::transmute::<__m512i, __m512bh>(xv),
                                )
                            };
                        }
                    }
                    wp = unsafe { wp.add(t.w_step) };
                }
            }
        }
    }
    // The activation decided once, not per accumulator (a branch inside the loop, as in the
    // starts, left copies of the accumulators on the stack): a clamp, or none.
    let bounds = match t.act {
        Act::Identity => None,
        Act::Relu => Some((0.0, f32::INFINITY)),
        Act::Relu6 => Some((0.0, 6.0)),
    };
    if let Some((lo, hi)) = bounds {
        let (lo, hi) = (_mm512_set1_ps(lo), _mm512_set1_ps(hi));
        for v in 0..V {
            for p in 0..N {
                acc[v][p] = _mm512_min_ps(_mm512_max_ps(acc[v][p], lo), hi);
            }
        }
    }
    for v in 0..V {
        for p in 0..N {
            unsafe { _mm512_storeu_ps(out.add(at(v, p)), acc[v][p]) };
        }
    }
}

/// `src` in bf16 (rounded to nearest even) into `dst`, on this thread.
///
/// # Panics
/// If the lengths differ.
pub(super) fn to_bf16(src: &[f32], dst: &mut [u16]) {
    assert_eq!(src.len(), dst.len(), "nchwc bf16: conversion lengths");
    #[cfg(target_arch = "x86_64")]
    if crate::kernels::dispatch::avx512_bf16() {
        // SAFETY: the CPU has AVX-512F/BW/BF16 (checked just above).
        return unsafe { to_bf16_wide(src, dst) };
    }
    for (d, &s) in dst.iter_mut().zip(src) {
        *d = bits(s) as u16;
    }
}

/// [`to_bf16`] with `vcvtneps2bf16`, 16 values an instruction (the same rounding).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
fn to_bf16_wide(src: &[f32], dst: &mut [u16]) {
    let whole = src.len() / LANES * LANES;
    for (s, d) in src[..whole]
        .chunks_exact(LANES)
        .zip(dst[..whole].chunks_exact_mut(LANES))
    {
        // SAFETY: both chunks hold exactly 16 values.
        unsafe {
            let h = _mm512_cvtneps_pbh(_mm512_loadu_ps(s.as_ptr()));
            _mm256_storeu_si256(
                d.as_mut_ptr().cast(),
                std::mem::transmute::<__m256bh, __m256i>(h),
            );
        }
    }
    for (d, &s) in dst[whole..].iter_mut().zip(&src[whole..]) {
        *d = bits(s) as u16;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_wide_conversion_rounds_as_the_scalar_one() {
        // Ties, values just either side of a tie, infinities, the largest f32 (which rounds to
        // infinity). Not subnormals: `vcvtneps2bf16` reads them as zero, `bits` keeps them.
        let mut src: Vec<f32> = (0..1000)
            .map(|i| f32::from_bits(0x3F80_0000 + i * 0x4000 + (i % 3) * 0x7FFF))
            .collect();
        src.extend([
            0.0,
            -0.0,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::MAX,
            -1.000_000_1,
        ]);
        let mut got = vec![0u16; src.len()];
        to_bf16(&src, &mut got);
        for (s, g) in src.iter().zip(&got) {
            assert_eq!(*g, bits(*s) as u16, "{s:e}");
        }
    }
}

#[cfg(test)]
mod speed {
    /// The conversion of ResNet50's largest batch-1 input (64 x 56 x 56) on one thread, to
    /// set beside the layers it feeds (`resnet50_layers_alone`): `cargo test --release --lib
    /// conversion_alone -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn conversion_alone() {
        let src = vec![1.5f32; 200_704];
        let mut dst = vec![0u16; src.len()];
        let mut best = f64::MAX;
        for _ in 0..200 {
            let t = std::time::Instant::now();
            super::to_bf16(&src, &mut dst);
            best = best.min(t.elapsed().as_secs_f64());
        }
        println!("one thread: {:.1} us", best * 1e6);
    }
}
