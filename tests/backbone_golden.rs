//! The backbones against reference outputs computed by torchvision (ResNet50, seeded random
//! weights) and by an independent numpy implementation (EfficientNet-Lite0, real weights).

mod common;

use candle_core::{DType, Device, Tensor};
use posegnn::backbone::{self, EfficientNetLite0, ResNet50};

/// Tolerance on max |ours - reference| / max |reference|, per output.
const TOLERANCE: f32 = 1e-3;
/// The same under `POSEGNN_KERNELS=bf16` (where the CPU has a bf16 engine), whose products
/// round inputs and weights to 8 significant bits, twice the largest error measured (AMD EPYC
/// Zen 5): the pooled features 1.0e-2 (ResNet50) and 2.1e-2 (EfficientNet-Lite0), single
/// values of the feature maps and logits up to 6.0e-2. A broken kernel is off by O(1).
const BF16_TOLERANCE: f32 = 1.2e-1;

fn tolerance() -> f32 {
    use posegnn::kernels::dispatch::{Kernels, kernels};
    if kernels() == Kernels::Bf16 {
        BF16_TOLERANCE
    } else {
        TOLERANCE
    }
}

fn load_reference(relative: &str) -> Option<std::collections::HashMap<String, Tensor>> {
    let path = common::file(relative)?;
    Some(candle_core::safetensors::load(&path, &Device::Cpu).expect("reference file loads"))
}

/// Mean |x[.., w+1] - x[.., w]| of an (N, C, H, W) tensor: small for a real picture.
fn roughness(x: &Tensor) -> f32 {
    let w = x.dim(3).unwrap();
    let d = (x.narrow(3, 1, w - 1).unwrap() - x.narrow(3, 0, w - 1).unwrap()).unwrap();
    d.abs()
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// The reference `input` is declared (N, 3, H, W) but its memory holds (N, H, W, 3) pixels, and
/// the reference outputs were computed from that NHWC reading (torchvision reproduces them
/// exactly only so). Reinterpret it, after checking that the NHWC reading is the one that is a
/// picture: neighbouring pixels of a photograph differ far less than scrambled values do.
fn reference_input(reference: &std::collections::HashMap<String, Tensor>) -> Tensor {
    let declared = &reference["input"];
    let nchw = as_nhwc(declared);
    let (as_declared, as_nhwc) = (roughness(declared), roughness(&nchw));
    assert!(
        as_nhwc * 2.0 < as_declared,
        "the golden input's layout changed: roughness {as_declared} as declared vs {as_nhwc} as NHWC"
    );
    nchw
}

/// max |a - b| / max |b|: scale-free, and robust where individual reference values are ~0.
fn relative_error(ours: &Tensor, reference: &Tensor) -> f32 {
    assert_eq!(ours.dims(), reference.dims(), "shape mismatch");
    let ours = ours.to_dtype(DType::F32).unwrap();
    let diff = (&ours - reference)
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap();
    let scale = reference.abs().unwrap().max_all().unwrap();
    diff.to_scalar::<f32>().unwrap() / scale.to_scalar::<f32>().unwrap()
}

/// Reads an (N, D, h, w) reference tensor whose memory may hold (N, h, w, D) values.
fn as_nhwc(declared: &Tensor) -> Tensor {
    let (n, c, h, w) = declared.dims4().unwrap();
    declared
        .reshape((n, h, w, c))
        .and_then(|t| t.permute((0, 3, 1, 2)))
        .and_then(|t| t.contiguous())
        .unwrap()
}

/// The reference `feature_map`, read in whichever layout makes its spatial mean the reference
/// `pooled` (the ResNet50 file stores it NHWC under an NCHW shape, the EfficientNet file NCHW).
fn reference_map(reference: &std::collections::HashMap<String, Tensor>) -> Tensor {
    let declared = &reference["feature_map"];
    let pooled = &reference["pooled"];
    [declared.clone(), as_nhwc(declared)]
        .into_iter()
        .find(|map| relative_error(&map.mean((2, 3)).unwrap(), pooled) < 1e-5)
        .expect("neither reading of the reference feature map averages to the reference pooled")
}

fn check(name: &str, ours: &Tensor, reference: &Tensor) {
    let (err, tolerance) = (relative_error(ours, reference), tolerance());
    println!("{name}: max relative error {err:.3e}");
    assert!(
        err < tolerance,
        "{name}: relative error {err:e} over {tolerance:e}"
    );
}

#[test]
fn resnet50_matches_torchvision() {
    let (Some(reference), Some(weights)) = (
        load_reference("golden/resnet50_random_reference.safetensors"),
        common::file("golden/resnet50_random_f16.safetensors"),
    ) else {
        return;
    };
    let net = ResNet50::new(backbone::var_builder(&weights).unwrap()).unwrap();
    let features = net.forward(&reference_input(&reference)).unwrap();
    check("resnet50 pooled", &features.pooled, &reference["pooled"]);
    check(
        "resnet50 feature_map",
        &features.map,
        &reference_map(&reference),
    );
    let logits = net
        .logits(&features.pooled)
        .unwrap()
        .expect("golden weights carry fc");
    check("resnet50 logits", &logits, &reference["logits"]);

    // The blocked path keeps its buffers from pass to pass: a larger batch led by another
    // image, then the reference alone again, must not see an earlier pass's values.
    let input = reference_input(&reference);
    let n = input.dim(0).unwrap();
    let other = input.affine(-1.0, 0.5).unwrap();
    let both = Tensor::cat(&[&other, &input], 0).unwrap();
    let pooled = net.forward(&both).unwrap().pooled;
    check(
        "resnet50 pooled, second in a batch",
        &pooled.narrow(0, n, n).unwrap(),
        &reference["pooled"],
    );
    let again = net.forward(&input).unwrap();
    check(
        "resnet50 pooled, again",
        &again.pooled,
        &reference["pooled"],
    );
    check(
        "resnet50 feature_map, again",
        &again.map,
        &reference_map(&reference),
    );
}

#[test]
fn efficientnet_lite0_matches_reference() {
    let (Some(reference), Some(weights)) = (
        load_reference("golden/efficientnet_lite0_reference.safetensors"),
        common::file("weights/efficientnet_lite0.safetensors"),
    ) else {
        return;
    };
    let net = EfficientNetLite0::new(backbone::var_builder(&weights).unwrap()).unwrap();
    let features = net.forward(&reference_input(&reference)).unwrap();
    check(
        "efficientnet-lite0 pooled",
        &features.pooled,
        &reference["pooled"],
    );
    check(
        "efficientnet-lite0 feature_map",
        &features.map,
        &reference_map(&reference),
    );
    let logits = net
        .logits(&features.pooled)
        .unwrap()
        .expect("real weights carry _fc");
    check("efficientnet-lite0 logits", &logits, &reference["logits"]);
}
