//! This machine's fp32 arithmetic peak on every vector backend it has: the floor BENCHMARKS.md
//! sets beside the backbones.
//!
//! `cargo run --release --example fma_peak` (`-- --json` for one JSON line per backend)
//!
//! Twelve independent chains of fused multiply-adds per thread (enough to cover the FMA latency
//! on both ports), on one thread and then on every core, for each backend the CPU has (AVX-512:
//! 16 lanes, AVX2: 8), written once over `posegnn::kernels::simd` like the kernels; nothing is
//! read from memory, so this is what no real network can exceed on that backend. ResNet50 at
//! 224x224 is 4.1 GMAC (8.2 GFLOP) per image: its floor in ms is 8200 / the GFLOP/s printed.
//!
//! Where the CPU has AVX512-BF16, the same for its dot product (`vdpbf16ps`: 32 bf16 products
//! summed in pairs into 16 f32 lanes, 64 flops an instruction): what a bf16 path could gain
//! over f32 on this CPU before any memory traffic (issue 29's bf16 study).

use std::time::Instant;

use posegnn::kernels::dispatch;
use posegnn::kernels::simd::{self, Body, Simd, Vector};

/// `iters` rounds of 12 FMA chains; returns their sum so nothing is optimised away.
struct Spin(usize);

impl Body for Spin {
    type Out = f32;

    #[inline(always)]
    unsafe fn run<S: Simd>(self) -> f32 {
        // SAFETY: `simd::run` is only called with a backend the CPU has.
        unsafe {
            let mut acc = [S::zero(); 12];
            let (a, b) = (S::splat(1.000_000_1), S::splat(0.999_999_9));
            for _ in 0..self.0 {
                for r in acc.iter_mut() {
                    *r = S::fma(*r, a, b);
                }
            }
            let sum = acc.into_iter().fold(S::zero(), |s, r| S::add(s, r));
            let mut lanes = [0f32; 16];
            S::store_first(lanes.as_mut_ptr(), sum, S::W);
            lanes.iter().sum()
        }
    }
}

/// `iters` rounds of 12 chains of `vdpbf16ps`, summed so nothing is optimised away.
///
/// # Safety
/// The CPU must have AVX512-BF16 (`dispatch::avx512_bf16`).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn spin_bf16(iters: usize) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_setzero_ps(); 12];
    let a = _mm512_cvtne2ps_pbh(_mm512_set1_ps(1.000_000_1), _mm512_set1_ps(0.999_999_9));
    let b = _mm512_cvtne2ps_pbh(_mm512_set1_ps(0.5), _mm512_set1_ps(0.25));
    for _ in 0..iters {
        for r in acc.iter_mut() {
            *r = _mm512_dpbf16_ps(*r, a, b);
        }
    }
    let sum = acc
        .into_iter()
        .fold(_mm512_setzero_ps(), |s, r| _mm512_add_ps(s, r));
    _mm512_reduce_add_ps(sum)
}

#[cfg(target_arch = "x86_64")]
fn bf16_peak(iters: usize, cores: usize, json: bool) {
    if !dispatch::avx512_bf16() {
        return;
    }
    for threads in [1, cores] {
        let t = Instant::now();
        std::thread::scope(|sc| {
            for _ in 0..threads {
                // SAFETY: the CPU has AVX512-BF16 (checked above).
                sc.spawn(|| std::hint::black_box(unsafe { spin_bf16(iters) }));
            }
        });
        let gflops = (threads * iters * 12 * 64) as f64 / t.elapsed().as_secs_f64() / 1e9;
        if json {
            println!(
                "{{\"isa\": \"avx512-bf16\", \"threads\": {threads}, \"gflops\": {gflops:.1}}}"
            );
        } else {
            println!(
                "avx512-bf16 (vdpbf16ps), {threads} thread(s): {gflops:.0} GFLOP/s; ResNet50 floor {:.1} ms per image",
                8.2e3 / gflops
            );
        }
    }
}

fn main() {
    let json = std::env::args().any(|a| a == "--json");
    let vectors = dispatch::supported_vectors();
    if vectors.is_empty() {
        eprintln!("this CPU has no vector backend (AVX2 + FMA or AVX-512): nothing to measure");
        return;
    }
    let iters = 50_000_000;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    for vector in vectors.into_iter().rev() {
        let name = match vector {
            Vector::Avx512 => "avx512",
            Vector::Avx2 => "avx2",
        };
        for threads in [1, cores] {
            let t = Instant::now();
            std::thread::scope(|sc| {
                for _ in 0..threads {
                    // SAFETY: `vector` is one the CPU has (`supported_vectors`).
                    sc.spawn(|| std::hint::black_box(unsafe { simd::run(vector, Spin(iters)) }));
                }
            });
            let lanes = vector.lanes();
            let gflops =
                (threads * iters * 12 * lanes * 2) as f64 / t.elapsed().as_secs_f64() / 1e9;
            if json {
                println!(
                    "{{\"isa\": \"{name}\", \"threads\": {threads}, \"gflops\": {gflops:.1}}}"
                );
            } else {
                println!(
                    "{name}, {threads} thread(s): {gflops:.0} GFLOP/s fp32; ResNet50 floor {:.1} ms per image",
                    8.2e3 / gflops
                );
            }
        }
    }
    #[cfg(target_arch = "x86_64")]
    bf16_peak(iters, cores, json);
}
