//! `cargo bench --bench backbone`: backbone forward passes, EfficientNet-Lite0's depthwise
//! layers alone and JPEG preprocessing.
//!
//! Needs the shared folder (`POSEGNN_SHARED_DIR`, default `../shared`): ResNet50 runs on the
//! golden seeded weights (same arithmetic as ImageNet weights), EfficientNet-Lite0 and
//! MobileNetV2 on their real weights, preprocessing on a real 640x480 7-Scenes frame.

use std::path::PathBuf;
use std::time::Duration;

use candle_core::{Device, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use posegnn::backbone::{self, BackboneKind};
use posegnn::image::{self as pre, DecodeLimits};
use posegnn::kernels::base::{Act, Padding};
use posegnn::kernels::depthwise::DepthwiseConv2d;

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

fn backbones(c: &mut Criterion) {
    let cases = [
        (
            "resnet50",
            BackboneKind::ResNet50,
            "golden/resnet50_random_f16.safetensors",
        ),
        (
            "efficientnet_lite0",
            BackboneKind::EfficientNetLite0,
            "weights/efficientnet_lite0.safetensors",
        ),
        (
            "mobilenetv2",
            BackboneKind::MobileNetV2,
            "weights/mobilenetv2_imagenet_nohead.safetensors",
        ),
    ];
    for (id, kind, weights) in cases {
        let Some(weights) = shared(weights) else {
            continue;
        };
        let net = backbone::load(kind, &weights).expect("weights load");
        let mut group = c.benchmark_group(id);
        group.sample_size(10).warm_up_time(Duration::from_secs(2));
        for batch in [1usize, 8] {
            let x = Tensor::randn(0f32, 1., (batch, 3, 224, 224), &Device::Cpu).unwrap();
            group.measurement_time(Duration::from_secs(if batch == 1 { 8 } else { 20 }));
            group.bench_function(format!("batch{batch}"), |b| {
                b.iter(|| net.forward(&x).expect("forward"))
            });
        }
        group.finish();
    }
}

/// EfficientNet-Lite0's depthwise layers of each shape at batch 1 (channels, input side,
/// kernel, stride), with its bias and ReLU6, on random inputs.
fn depthwise(c: &mut Criterion) {
    // As the binaries run (`cli::check_kernels`): freed blocks kept, no page faults per pass.
    posegnn::kernels::base::retain_freed_memory();
    let mut group = c.benchmark_group("depthwise");
    group.warm_up_time(Duration::from_secs(1));
    group.measurement_time(Duration::from_secs(2));
    for (ch, side, k, stride) in [
        (32, 112, 3, 1),
        (96, 112, 3, 2),
        (144, 56, 5, 2),
        (240, 28, 3, 2),
        (480, 14, 3, 1),
        (672, 14, 5, 1),
        (1152, 7, 5, 1),
    ] {
        let dev = Device::Cpu;
        let x = Tensor::rand(0f32, 1., (1, ch, side, side), &dev).unwrap();
        let w = Tensor::rand(-1f32, 1., (ch, 1, k, k), &dev).unwrap();
        let bias = Tensor::rand(-1f32, 1., ch, &dev).unwrap();
        let op = DepthwiseConv2d {
            stride,
            padding: Padding::TfSame,
            act: Act::Relu6,
        };
        group.bench_function(format!("c{ch} {side}x{side} k{k} s{stride}"), |b| {
            b.iter(|| x.apply_op3_no_bwd(&w, &bias, &op).expect("depthwise"))
        });
    }
    group.finish();
}

fn preprocess(c: &mut Criterion) {
    let Some(path) = shared("data/fixtures/redkitchen-40/seq-01/frame-000000.color.jpg") else {
        return;
    };
    let bytes = std::fs::read(path).unwrap();
    let p = BackboneKind::ResNet50.preprocess();
    let mut group = c.benchmark_group("preprocess");
    group.bench_function("jpeg640x480", |b| {
        b.iter(|| {
            let img = pre::decode(&bytes, DecodeLimits::default()).unwrap();
            p.batch(std::slice::from_ref(&img)).unwrap()
        })
    });
    group.finish();
}

criterion_group!(benches, backbones, depthwise, preprocess);
criterion_main!(benches);
