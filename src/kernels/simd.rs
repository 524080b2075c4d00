//! The portable vector layer the kernels are written on: one kernel source, generic over the
//! register width, compiled once per instruction set and chosen at run time.
//!
//! A kernel is a [`Body`]: its arguments in a struct and a `run::<S: Simd>` written against
//! [`Simd`]'s operations (splat, load, fused multiply-add, ...) and its lane count `S::W`.
//! [`run`] calls it through a `#[target_feature]` shim per [`Vector`] backend: every method
//! here is `#[inline(always)]`, so the whole body is inlined into the shim and compiled with
//! that shim's instruction set, exactly as a hand-written intrinsics function would be. The
//! blocking a kernel picks (register tiles, vectors per 16-channel block) follows `S::W`.
//!
//! Two backends exist: AVX2 + FMA (8 lanes, 16 registers) and AVX-512 (16 lanes, 32 registers).
//! A NEON one (4 lanes) would be one more `impl Simd`, but nothing here can build or run
//! aarch64, so it is not written: on other CPUs the kernels are not used at all
//! ([`super::dispatch::vector`] is `None`) and the networks run on candle's own path.

use super::base::Act;

/// The vector backends the kernels are compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Vector {
    /// AVX2 with FMA: 8 f32 lanes.
    Avx2,
    /// AVX-512 F (with VL, AVX2 and FMA): 16 f32 lanes.
    Avx512,
}

impl Vector {
    /// f32 lanes per register.
    pub fn lanes(self) -> usize {
        match self {
            Vector::Avx2 => Avx2::W,
            Vector::Avx512 => Avx512::W,
        }
    }
}

/// The operations a kernel may use on registers of `W` f32 lanes.
///
/// # Safety
/// Every method requires the CPU to have the backend's instruction set (the caller is inside
/// [`run`]); the pointer methods read or write `W` values (`n` for the `_first` ones) there.
// One contract for every method (above) rather than the same `# Safety` section fourteen times.
#[allow(clippy::missing_safety_doc)]
pub trait Simd: Copy {
    /// One register of `W` f32 lanes.
    type F: Copy;
    /// Lanes per register.
    const W: usize;
    /// Which backend this is.
    const VECTOR: Vector;
    /// All lanes zero.
    unsafe fn zero() -> Self::F;
    /// All lanes `v`.
    unsafe fn splat(v: f32) -> Self::F;
    /// `W` values from `p` (any alignment).
    unsafe fn load(p: *const f32) -> Self::F;
    /// `W` values to `p` (any alignment).
    unsafe fn store(p: *mut f32, v: Self::F);
    /// The first `n <= W` values from `p`, the other lanes zero; nothing past `n` is read.
    unsafe fn load_first(p: *const f32, n: usize) -> Self::F;
    /// The first `n <= W` lanes of `v` to `p`; nothing past `n` is written.
    unsafe fn store_first(p: *mut f32, v: Self::F, n: usize);
    /// `a * b + c`, one rounding.
    unsafe fn fma(a: Self::F, b: Self::F, c: Self::F) -> Self::F;
    /// `a + b`.
    unsafe fn add(a: Self::F, b: Self::F) -> Self::F;
    /// `a - b`.
    unsafe fn sub(a: Self::F, b: Self::F) -> Self::F;
    /// Lane-wise maximum.
    unsafe fn max(a: Self::F, b: Self::F) -> Self::F;
    /// Lane-wise minimum.
    unsafe fn min(a: Self::F, b: Self::F) -> Self::F;
    /// Fetch the line holding `p` into L1 (never faults, any address). The same SSE
    /// instruction on every x86-64 backend.
    #[inline(always)]
    unsafe fn prefetch_l1(p: *const f32) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: a prefetch never faults; SSE is part of every x86-64 CPU.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(p.cast())
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = p;
    }
    /// Fetch the line holding `p` into L2 (never faults, any address).
    #[inline(always)]
    unsafe fn prefetch_l2(p: *const f32) {
        #[cfg(target_arch = "x86_64")]
        // SAFETY: as for `prefetch_l1`.
        unsafe {
            std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T1 }>(p.cast())
        }
        #[cfg(not(target_arch = "x86_64"))]
        let _ = p;
    }
}

/// `act(v)` lane-wise.
///
/// # Safety
/// As for every [`Simd`] method.
#[inline(always)]
pub unsafe fn act<S: Simd>(v: S::F, act: Act) -> S::F {
    // SAFETY: the caller is inside `run` for S.
    unsafe {
        match act {
            Act::Identity => v,
            Act::Relu => S::max(v, S::zero()),
            Act::Relu6 => S::min(S::max(v, S::zero()), S::splat(6.0)),
        }
    }
}

/// A kernel written once against [`Simd`]: its arguments are the struct's fields.
pub trait Body {
    /// What the kernel returns.
    type Out;
    /// The kernel on backend `S`. Implementations must be `#[inline(always)]`, so that the
    /// body is compiled inside [`run`]'s shim with the backend's instruction set.
    ///
    /// # Safety
    /// The kernel's own contract (the pointers it is given), and the CPU has `S`'s
    /// instruction set.
    unsafe fn run<S: Simd>(self) -> Self::Out;
}

/// Runs `body` on `vector`'s backend.
///
/// # Safety
/// The CPU has `vector`'s instruction set (as [`super::dispatch::vector`] reports it), and
/// the body's own contract holds.
#[inline]
pub unsafe fn run<B: Body>(vector: Vector, body: B) -> B::Out {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: the caller guarantees the instruction set and the body's contract.
    unsafe {
        match vector {
            Vector::Avx2 => on_avx2(body),
            Vector::Avx512 => on_avx512(body),
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        // `dispatch::vector` is `None` off x86-64, so no `Vector` reaches here.
        let _ = (vector, body);
        unreachable!("no vector backend on this architecture")
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn on_avx2<B: Body>(body: B) -> B::Out {
    // SAFETY: forwarded from `run`.
    unsafe { body.run::<Avx2>() }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512vl,avx2,fma")]
unsafe fn on_avx512<B: Body>(body: B) -> B::Out {
    // SAFETY: forwarded from `run`.
    unsafe { body.run::<Avx512>() }
}

/// AVX2 + FMA: 8 lanes.
#[derive(Debug, Clone, Copy)]
pub struct Avx2;

/// AVX-512: 16 lanes.
#[derive(Debug, Clone, Copy)]
pub struct Avx512;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::{Avx2, Avx512, Simd, Vector};

    // SAFETY (every method): the `Simd` contract — the CPU has the instruction set and the
    // pointers are valid for the lanes they touch.
    impl Simd for Avx2 {
        type F = __m256;
        const W: usize = 8;
        const VECTOR: Vector = Vector::Avx2;
        #[inline(always)]
        unsafe fn zero() -> __m256 {
            unsafe { _mm256_setzero_ps() }
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> __m256 {
            unsafe { _mm256_set1_ps(v) }
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m256 {
            unsafe { _mm256_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m256) {
            unsafe { _mm256_storeu_ps(p, v) }
        }
        #[inline(always)]
        unsafe fn load_first(p: *const f32, n: usize) -> __m256 {
            unsafe { _mm256_maskload_ps(p, first_lanes(n)) }
        }
        #[inline(always)]
        unsafe fn store_first(p: *mut f32, v: __m256, n: usize) {
            unsafe { _mm256_maskstore_ps(p, first_lanes(n), v) }
        }
        #[inline(always)]
        unsafe fn fma(a: __m256, b: __m256, c: __m256) -> __m256 {
            unsafe { _mm256_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        unsafe fn add(a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_add_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn sub(a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_sub_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn max(a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_max_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn min(a: __m256, b: __m256) -> __m256 {
            unsafe { _mm256_min_ps(a, b) }
        }
    }

    /// The AVX2 mask whose lanes below `n` are set (`maskload` / `maskstore` test the sign
    /// bit): lane i holds i, compared against n.
    #[inline(always)]
    unsafe fn first_lanes(n: usize) -> __m256i {
        unsafe {
            let iota = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
            _mm256_cmpgt_epi32(_mm256_set1_epi32(n.min(8) as i32), iota)
        }
    }

    impl Simd for Avx512 {
        type F = __m512;
        const W: usize = 16;
        const VECTOR: Vector = Vector::Avx512;
        #[inline(always)]
        unsafe fn zero() -> __m512 {
            unsafe { _mm512_setzero_ps() }
        }
        #[inline(always)]
        unsafe fn splat(v: f32) -> __m512 {
            unsafe { _mm512_set1_ps(v) }
        }
        #[inline(always)]
        unsafe fn load(p: *const f32) -> __m512 {
            unsafe { _mm512_loadu_ps(p) }
        }
        #[inline(always)]
        unsafe fn store(p: *mut f32, v: __m512) {
            unsafe { _mm512_storeu_ps(p, v) }
        }
        #[inline(always)]
        unsafe fn load_first(p: *const f32, n: usize) -> __m512 {
            unsafe { _mm512_maskz_loadu_ps(first_lanes16(n), p) }
        }
        #[inline(always)]
        unsafe fn store_first(p: *mut f32, v: __m512, n: usize) {
            unsafe { _mm512_mask_storeu_ps(p, first_lanes16(n), v) }
        }
        #[inline(always)]
        unsafe fn fma(a: __m512, b: __m512, c: __m512) -> __m512 {
            unsafe { _mm512_fmadd_ps(a, b, c) }
        }
        #[inline(always)]
        unsafe fn add(a: __m512, b: __m512) -> __m512 {
            unsafe { _mm512_add_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn sub(a: __m512, b: __m512) -> __m512 {
            unsafe { _mm512_sub_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn max(a: __m512, b: __m512) -> __m512 {
            unsafe { _mm512_max_ps(a, b) }
        }
        #[inline(always)]
        unsafe fn min(a: __m512, b: __m512) -> __m512 {
            unsafe { _mm512_min_ps(a, b) }
        }
    }

    #[inline(always)]
    fn first_lanes16(n: usize) -> __mmask16 {
        ((1u32 << n.min(16)) - 1) as __mmask16
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernels::dispatch;

    /// A body exercising every operation on a ragged tail: the same answers on every
    /// backend this CPU has.
    struct Ops<'a> {
        a: &'a [f32],
        b: &'a [f32],
        out: &'a mut [f32],
    }

    impl Body for Ops<'_> {
        type Out = ();
        #[inline(always)]
        unsafe fn run<S: Simd>(self) {
            let n = self.a.len();
            assert!(self.b.len() == n && self.out.len() == n);
            let mut i = 0;
            while i < n {
                let m = S::W.min(n - i);
                // SAFETY: lanes i..i + m of all three slices.
                unsafe {
                    let (a, b) = (
                        S::load_first(self.a.as_ptr().add(i), m),
                        S::load_first(self.b.as_ptr().add(i), m),
                    );
                    let v = S::fma(a, b, S::sub(S::add(a, S::splat(1.0)), b));
                    let v = act::<S>(
                        S::min(S::max(v, S::splat(-4.0)), S::splat(40.0)),
                        Act::Relu6,
                    );
                    S::store_first(self.out.as_mut_ptr().add(i), v, m);
                }
                i += m;
            }
        }
    }

    #[test]
    fn every_backend_computes_the_same_lanes() {
        let a: Vec<f32> = (0..37).map(|i| (i as f32 - 18.0) * 0.37).collect();
        let b: Vec<f32> = (0..37).map(|i| (i as f32 * 0.61).sin() * 3.0).collect();
        let want: Vec<f32> = a
            .iter()
            .zip(&b)
            .map(|(&a, &b)| a.mul_add(b, a + 1.0 - b).clamp(-4.0, 40.0).clamp(0.0, 6.0))
            .collect();
        for vector in dispatch::supported_vectors() {
            // One value past the end stays untouched by the masked tail store.
            let mut out = [f32::NAN; 38];
            let (body, guard) = out.split_at_mut(37);
            let ops = Ops {
                a: &a,
                b: &b,
                out: body,
            };
            // SAFETY: the CPU has `vector` (from `supported_vectors`).
            unsafe { run(vector, ops) };
            assert!(guard[0].is_nan(), "{vector:?} wrote past the tail");
            assert_eq!(&out[..37], &want[..], "{vector:?}");
        }
    }
}
