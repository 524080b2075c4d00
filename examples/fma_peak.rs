//! This machine's fp32 arithmetic peak: the floor BENCHMARKS.md sets beside the backbones.
//!
//! `cargo run --release --example fma_peak`
//!
//! Twelve independent chains of 16-lane fused multiply-adds per thread (enough to cover the
//! FMA latency on both ports), on one thread and then on every core; nothing is read from
//! memory, so this is what no real network can exceed. ResNet50 at 224x224 is 4.1 GMAC
//! (8.2 GFLOP) per image: its floor in ms is 8200 / the GFLOP/s printed here.

use std::time::Instant;

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn spin(iters: usize) -> f32 {
    use std::arch::x86_64::*;
    let mut acc = [_mm512_set1_ps(0.0); 12];
    let (a, b) = (_mm512_set1_ps(1.000_000_1), _mm512_set1_ps(0.999_999_9));
    for _ in 0..iters {
        for r in acc.iter_mut() {
            *r = _mm512_fmadd_ps(*r, a, b);
        }
    }
    _mm512_reduce_add_ps(
        acc.into_iter()
            .fold(_mm512_setzero_ps(), |s, r| _mm512_add_ps(s, r)),
    )
}

fn main() {
    #[cfg(target_arch = "x86_64")]
    {
        if !std::arch::is_x86_feature_detected!("avx512f") {
            eprintln!("this CPU has no AVX-512: nothing to measure here");
            return;
        }
        let iters = 50_000_000;
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        for threads in [1, cores] {
            let t = Instant::now();
            std::thread::scope(|sc| {
                for _ in 0..threads {
                    // SAFETY: AVX-512F was detected above.
                    sc.spawn(|| std::hint::black_box(unsafe { spin(iters) }));
                }
            });
            let gflops = (threads * iters * 12 * 16 * 2) as f64 / t.elapsed().as_secs_f64() / 1e9;
            println!(
                "{threads} thread(s): {gflops:.0} GFLOP/s fp32; ResNet50 floor {:.1} ms per image",
                8.2e3 / gflops
            );
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    eprintln!("x86-64 only");
}
