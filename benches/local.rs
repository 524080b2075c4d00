//! `cargo bench --bench local`: XFeat's planar layers alone (block1 and block2's shapes), XFeat
//! detect-and-compute on a real 640x480 frame (NMS, scores, top-k and descriptor sampling
//! included), and the mutual match of two frames' 4096 descriptors (f32, and int8 against a
//! map image's 1536 stored rows on each backend). Needs the shared folder
//! (`POSEGNN_SHARED_DIR`, default `../shared`).

use std::path::PathBuf;
use std::time::Duration;

use candle_core::{Device, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use posegnn::image::{DecodeLimits, decode};
use posegnn::kernels::base::Act;
use posegnn::kernels::planar::{Geometry, PlanarConv};
use posegnn::local::matching::int8::{self, Backend, Int8Rows};
use posegnn::local::{DetectOptions, Extractor, mutual_nearest};

fn shared(relative: &str) -> Option<PathBuf> {
    let dir = std::env::var_os("POSEGNN_SHARED_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared"));
    let path = dir.join(relative);
    if path.exists() {
        Some(path)
    } else {
        eprintln!("skipping: {} not found", path.display());
        None
    }
}

fn frame(i: usize) -> Option<image::RgbImage> {
    let path = shared(&format!(
        "data/7scenes/redkitchen/seq-01/frame-{i:06}.color.jpg"
    ))?;
    Some(decode(&std::fs::read(path).ok()?, DecodeLimits::default()).expect("a JPEG"))
}

/// XFeat's layers that run on `kernels::planar` on AVX2 (block1 and block2 at 640x480), each
/// alone on random weights and input, with ReLU.
fn planar(c: &mut Criterion) {
    // As the binaries run (`cli::check_kernels`): freed blocks kept, no page faults per pass.
    posegnn::kernels::base::retain_freed_memory();
    let mut group = c.benchmark_group("planar");
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(2));
    for (c_in, c_out, stride, h, w) in [
        (1, 4, 1, 480, 640),
        (4, 8, 2, 480, 640),
        (8, 8, 1, 240, 320),
        (8, 24, 2, 240, 320),
        (24, 24, 1, 120, 160),
    ] {
        let g = Geometry {
            c_in,
            c_out,
            kernel: 3,
            stride,
            pad: 1,
        };
        let dev = Device::Cpu;
        let weight = Tensor::rand(-1f32, 1., c_out * c_in * 9, &dev).unwrap();
        let conv = PlanarConv::new(g, &weight.to_vec1::<f32>().unwrap(), vec![0.1; c_out])
            .expect("a planar layer");
        let x = Tensor::rand(0f32, 1., (1, c_in, h, w), &dev).unwrap();
        group.bench_function(format!("{c_in}->{c_out} s{stride} {w}x{h}"), |b| {
            b.iter(|| conv.forward(&x, Act::Relu).expect("planar"))
        });
    }
    group.finish();
}

fn local(c: &mut Criterion) {
    let (Some(weights), Some(a), Some(b)) =
        (shared("weights/xfeat.safetensors"), frame(100), frame(110))
    else {
        return;
    };
    let x = Extractor::load(&weights, DetectOptions::default()).expect("weights load");
    let mut group = c.benchmark_group("xfeat");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(8));
    group.bench_function("640x480", |bench| {
        bench.iter(|| x.extract(std::slice::from_ref(&a)).expect("extract"))
    });
    group.finish();
    let fa = x.extract(std::slice::from_ref(&a)).unwrap().remove(0);
    let fb = x.extract(std::slice::from_ref(&b)).unwrap().remove(0);
    assert_eq!((fa.len(), fb.len()), (4096, 4096));
    let mut group = c.benchmark_group("match");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_secs(2))
        .measurement_time(Duration::from_secs(8));
    group.bench_function("4096x4096", |bench| {
        bench.iter(|| mutual_nearest(&fa.descriptors, &fb.descriptors, 64, None).expect("match"))
    });
    // The service's path: the query quantized once, a map image's stored int8 rows (1536 of
    // them, as a default map keeps per image; round(127 x), as an int8 map writes them), on
    // every backend this CPU runs.
    let qa = Int8Rows::quantize(&fa.descriptors);
    let qb = Int8Rows::from_i8(
        fb.descriptors[..1536 * 64]
            .iter()
            .map(|&x| int8::quantize(x))
            .collect(),
    );
    group.bench_function("f32 4096x1536", |bench| {
        bench.iter(|| {
            mutual_nearest(&fa.descriptors, &fb.descriptors[..1536 * 64], 64, None).expect("match")
        })
    });
    for backend in Backend::supported() {
        group.bench_function(format!("int8 {} 4096x1536", backend.name()), |bench| {
            bench.iter(|| int8::mutual_nearest_with(backend, &qa, &qb, None))
        });
    }
    group.bench_function("quantize 4096", |bench| {
        bench.iter(|| Int8Rows::quantize(&fa.descriptors))
    });
    group.finish();
}

criterion_group!(benches, planar, local);
criterion_main!(benches);
