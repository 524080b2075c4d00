//! XFeat on images as users send them: sizes that are not multiples of 32, grayscale PNGs,
//! images too small for the network, batches of several images.

mod common;

use image::{GrayImage, RgbImage};
use posegnn::image::{DecodeLimits, decode};
use posegnn::local::{DetectOptions, Extractor, LocalError};

fn extractor() -> Option<Extractor> {
    let weights = common::file("weights/xfeat.safetensors")?;
    Some(Extractor::load(&weights, DetectOptions::default()).expect("weights load"))
}

fn frame(i: usize) -> Option<RgbImage> {
    let path = common::file(&format!(
        "data/7scenes/redkitchen/seq-01/frame-{i:06}.color.jpg"
    ))?;
    Some(decode(&std::fs::read(path).unwrap(), DecodeLimits::default()).unwrap())
}

#[test]
fn a_size_that_is_not_a_multiple_of_32_is_resized_and_its_keypoints_scaled_back() {
    let (Some(x), Some(img)) = (extractor(), frame(100)) else {
        return;
    };
    // 650x490 -> the network sees 640x480; keypoints come back in 650x490 pixels.
    let big = image::imageops::resize(&img, 650, 490, image::imageops::FilterType::Triangle);
    let f = x.extract(std::slice::from_ref(&big)).unwrap().remove(0);
    assert_eq!(f.image_size, (650, 490));
    assert!(f.len() > 1000, "{} keypoints", f.len());
    let (sx, sy) = (650.0 / 640.0, 490.0 / 480.0);
    for p in &f.keypoints {
        assert!(
            p[0] >= 0.0 && p[0] < 650.0 && p[1] >= 0.0 && p[1] < 490.0,
            "{p:?}"
        );
        // A pixel of the 640x480 grid, scaled.
        let (gx, gy) = (p[0] / sx, p[1] / sy);
        assert!(
            (gx - gx.round()).abs() < 1e-3 && (gy - gy.round()).abs() < 1e-3,
            "{p:?}"
        );
    }
    // Some keypoints reach the right and bottom thirds: the scale is applied, not clipped.
    assert!(f.keypoints.iter().any(|p| p[0] > 600.0) && f.keypoints.iter().any(|p| p[1] > 450.0));
}

#[test]
fn a_grayscale_png_gives_the_keypoints_of_its_rgb_copy() {
    let (Some(x), Some(img)) = (extractor(), frame(110)) else {
        return;
    };
    let gray: GrayImage = image::imageops::grayscale(&img);
    let mut png = Vec::new();
    image::DynamicImage::ImageLuma8(gray.clone())
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let decoded = decode(&png, DecodeLimits::default()).unwrap();
    let as_rgb = image::DynamicImage::ImageLuma8(gray).to_rgb8();
    assert_eq!(decoded, as_rgb, "a gray PNG decodes to equal channels");
    let a = x.extract(std::slice::from_ref(&decoded)).unwrap().remove(0);
    // The same image as a one-channel tensor: the channel mean of three equal channels is it.
    let (w, h) = (as_rgb.width() as usize, as_rgb.height() as usize);
    let one: Vec<f32> = as_rgb
        .as_raw()
        .iter()
        .step_by(3)
        .map(|&v| v as f32 / 255.0)
        .collect();
    let t = candle_core::Tensor::from_vec(one, (1, 1, h, w), &candle_core::Device::Cpu).unwrap();
    let b = x.extract_tensor(&t).unwrap().remove(0);
    assert!(a.len() > 1000);
    // The three-channel mean rounds differently from the one channel, which may swap
    // near-tied keypoints at the top-k cut: the same keypoints all but a few, with the same
    // descriptors.
    let at: std::collections::HashMap<(u32, u32), usize> = b
        .keypoints
        .iter()
        .enumerate()
        .map(|(i, p)| ((p[0] as u32, p[1] as u32), i))
        .collect();
    let mut shared = 0;
    let mut worst = 1f32;
    for (i, p) in a.keypoints.iter().enumerate() {
        if let Some(&j) = at.get(&(p[0] as u32, p[1] as u32)) {
            shared += 1;
            let cos: f32 = a
                .descriptor(i)
                .iter()
                .zip(b.descriptor(j))
                .map(|(p, q)| p * q)
                .sum();
            worst = worst.min(cos);
        }
    }
    assert!(
        shared as f64 >= 0.995 * a.len() as f64,
        "{shared} of {} shared",
        a.len()
    );
    assert!(worst > 0.9999, "descriptor cosine {worst}");
}

#[test]
fn images_below_32_pixels_are_refused_and_batches_keep_their_order() {
    let (Some(x), Some(img)) = (extractor(), frame(100)) else {
        return;
    };
    for (w, h) in [(31, 480), (640, 16), (1, 1)] {
        let small = RgbImage::new(w, h);
        match x.extract(&[small]) {
            Err(LocalError::TooSmall { width, height, min }) => {
                assert_eq!((width, height, min), (w, h, 32));
            }
            other => panic!("{w}x{h}: {other:?}"),
        }
    }
    let other = frame(110).unwrap();
    let both = x.extract(&[img.clone(), other.clone()]).unwrap();
    let alone = x.extract(std::slice::from_ref(&other)).unwrap().remove(0);
    assert_eq!(both.len(), 2);
    assert!(
        both[1].keypoints == alone.keypoints,
        "batched differs from alone"
    );
    let mixed = x.extract(&[img, RgbImage::new(320, 240)]);
    assert!(
        matches!(mixed, Err(LocalError::MixedSizes { .. })),
        "{mixed:?}"
    );
    // A blank image has no keypoints, and that is an answer, not an error.
    let blank = x.extract(&[RgbImage::new(64, 64)]).unwrap().remove(0);
    assert!(blank.is_empty());
}

#[test]
fn posegnn_match_prints_counts_and_draws_the_matches() {
    let (Some(weights), Some(a), Some(b)) = (
        common::file("weights/xfeat.safetensors"),
        common::file("data/fixtures/redkitchen-40/seq-01/frame-000100.color.jpg"),
        common::file("data/fixtures/redkitchen-40/seq-01/frame-000120.color.jpg"),
    ) else {
        return;
    };
    let out = common::scratch("posegnn-match").join("m.png");
    let run = std::process::Command::new(env!("CARGO_BIN_EXE_posegnn-match"))
        .arg(&a)
        .arg(&b)
        .arg("--out")
        .arg(&out)
        .arg("--weights")
        .arg(&weights)
        .args(["--top-k", "1024"])
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    assert!(stdout.contains("1024 keypoints"), "{stdout}");
    let matches: usize = stdout
        .lines()
        .find_map(|l| {
            l.split(" mutual matches")
                .next()
                .filter(|_| l.contains("mutual"))
        })
        .and_then(|n| n.trim().parse().ok())
        .expect("a match count");
    assert!(matches > 100, "{stdout}");
    let img = image::open(&out).unwrap();
    assert_eq!((img.width(), img.height()), (1280, 480));
    // A missing image is an error naming it, not a panic.
    let missing = std::process::Command::new(env!("CARGO_BIN_EXE_posegnn-match"))
        .arg("/nonexistent.jpg")
        .arg(&b)
        .arg("--weights")
        .arg(&weights)
        .output()
        .unwrap();
    assert!(!missing.status.success());
    assert!(String::from_utf8_lossy(&missing.stderr).contains("/nonexistent.jpg"));
}
