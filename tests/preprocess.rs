//! Image decoding limits and error paths, and the preprocessing of a real 640x480 frame.

mod common;

use std::io::Cursor;

use image::{DynamicImage, ImageFormat, RgbImage};
use posegnn::backbone::BackboneKind;
use posegnn::image::{self as pre, DecodeLimits, ImageError, Preprocess, ResizePolicy};

const FRAME: &str = "data/fixtures/redkitchen-40/seq-01/frame-000000.color.jpg";

fn encode(img: DynamicImage, format: ImageFormat) -> Vec<u8> {
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, format).unwrap();
    out.into_inner()
}

fn gradient(w: u32, h: u32) -> RgbImage {
    RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([(x * 255 / w) as u8, (y * 255 / h) as u8, 128])
    })
}

#[test]
fn real_frame_becomes_a_normalised_batch_tensor() {
    let Some(path) = common::file(FRAME) else {
        return;
    };
    let bytes = std::fs::read(path).unwrap();
    let img = pre::decode(&bytes, DecodeLimits::default()).unwrap();
    assert_eq!(img.dimensions(), (640, 480));
    for kind in BackboneKind::ALL {
        let p = kind.preprocess();
        let t = p.batch(&[img.clone(), img.clone()]).unwrap();
        assert_eq!(t.dims(), &[2, 3, 224, 224], "{kind}");
        assert_eq!(t.dtype(), candle_core::DType::F32);
        // Every value lies within what the normalisation maps [0, 255] to, per channel.
        for c in 0..3 {
            let ch = t.narrow(1, c, 1).unwrap();
            let lo = ch.min_all().unwrap().to_scalar::<f32>().unwrap();
            let hi = ch.max_all().unwrap().to_scalar::<f32>().unwrap();
            let (min, max) = (-p.mean[c] / p.std[c], (1.0 - p.mean[c]) / p.std[c]);
            assert!(
                lo >= min - 1e-5 && hi <= max + 1e-5,
                "{kind} channel {c}: [{lo}, {hi}]"
            );
            assert!(
                hi - lo > 0.5 * (max - min),
                "{kind} channel {c} lost its contrast"
            );
        }
    }
}

#[test]
fn resize_policies_keep_or_crop_the_field_of_view() {
    // Left third red, rest blue: a stretch keeps all 213 red columns (74.6 at 224), a centre
    // crop to 480x480 drops the 80 leftmost (133 of 480 -> 62 at 224).
    let img = RgbImage::from_fn(640, 480, |x, _| {
        if x < 213 {
            image::Rgb([255, 0, 0])
        } else {
            image::Rgb([0, 0, 255])
        }
    });
    let stretch = Preprocess::imagenet(224);
    let crop = Preprocess {
        resize: ResizePolicy::CenterCrop,
        ..stretch
    };
    let red_columns = |p: &Preprocess| {
        let r = p.resize(&img).unwrap();
        (0..224).filter(|&x| r.get_pixel(x, 112)[0] > 128).count()
    };
    assert!(
        (72..=76).contains(&red_columns(&stretch)),
        "{}",
        red_columns(&stretch)
    );
    assert!(
        (60..=64).contains(&red_columns(&crop)),
        "{}",
        red_columns(&crop)
    );
}

#[test]
fn png_grey_rgba_and_16_bit_decode_to_rgb8() {
    let rgb = gradient(64, 48);
    let inputs = [
        DynamicImage::ImageRgb8(rgb.clone()),
        DynamicImage::ImageRgba8(DynamicImage::ImageRgb8(rgb.clone()).to_rgba8()),
        DynamicImage::ImageLuma8(DynamicImage::ImageRgb8(rgb.clone()).to_luma8()),
        DynamicImage::ImageRgb16(DynamicImage::ImageRgb8(rgb.clone()).to_rgb16()),
    ];
    for (i, img) in inputs.into_iter().enumerate() {
        let grey = matches!(img, DynamicImage::ImageLuma8(_));
        let out = pre::decode(&encode(img, ImageFormat::Png), DecodeLimits::default()).unwrap();
        assert_eq!(out.dimensions(), (64, 48), "input {i}");
        let px = out.get_pixel(40, 30);
        if grey {
            assert!(px[0] == px[1] && px[1] == px[2], "grey stays grey");
        } else {
            assert_eq!(px, rgb.get_pixel(40, 30), "input {i}");
        }
    }
    let jpeg = encode(DynamicImage::ImageRgb8(rgb), ImageFormat::Jpeg);
    assert_eq!(
        pre::decode(&jpeg, DecodeLimits::default())
            .unwrap()
            .dimensions(),
        (64, 48)
    );
}

#[test]
fn empty_and_unknown_bytes_are_refused() {
    let limits = DecodeLimits::default();
    assert!(matches!(pre::decode(&[], limits), Err(ImageError::Empty)));
    for junk in [&b"hello world"[..], b"GIF89a......", &[0u8; 100]] {
        assert!(matches!(
            pre::decode(junk, limits),
            Err(ImageError::UnsupportedFormat)
        ));
    }
}

#[test]
fn corrupt_and_truncated_images_give_decode_errors() {
    let limits = DecodeLimits::default();
    let png = encode(DynamicImage::ImageRgb8(gradient(64, 48)), ImageFormat::Png);
    let jpeg = encode(DynamicImage::ImageRgb8(gradient(64, 48)), ImageFormat::Jpeg);
    for (name, bytes) in [("png", &png), ("jpeg", &jpeg)] {
        // Truncated: the header survives, the pixel data does not.
        for cut in [12, 40, bytes.len() / 2] {
            let r = pre::decode(&bytes[..cut], limits);
            assert!(
                matches!(r, Err(ImageError::Decode { .. })),
                "{name} cut at {cut}: {r:?}"
            );
        }
    }
    // A camera-sized JPEG cut late: the decoder alone would fill the rest with grey.
    let big = encode(
        DynamicImage::ImageRgb8(gradient(640, 480)),
        ImageFormat::Jpeg,
    );
    for cut in [big.len() / 4, big.len() * 3 / 4, big.len() - 2] {
        let r = pre::decode(&big[..cut], limits);
        assert!(
            matches!(r, Err(ImageError::Decode { .. })),
            "640x480 jpeg cut at {cut} of {}: {r:?}",
            big.len()
        );
    }
    assert!(pre::decode(&big, limits).is_ok());
    // Corrupt: PNG chunks carry CRCs; flipping a byte inside the image data breaks one.
    let mut bad = png.clone();
    let n = bad.len();
    bad[n - 20] ^= 0xff;
    let r = pre::decode(&bad, limits);
    assert!(matches!(r, Err(ImageError::Decode { .. })), "{r:?}");
}

/// Rewrites the dimensions in a PNG's IHDR chunk (and its CRC) without touching the data.
fn png_declaring(width: u32, height: u32) -> Vec<u8> {
    let mut png = encode(DynamicImage::ImageRgb8(gradient(8, 8)), ImageFormat::Png);
    // Signature (8) + length (4) + "IHDR" (4), then width and height.
    png[16..20].copy_from_slice(&width.to_be_bytes());
    png[20..24].copy_from_slice(&height.to_be_bytes());
    let crc = crc32fast::hash(&png[12..29]);
    png[29..33].copy_from_slice(&crc.to_be_bytes());
    png
}

/// Rewrites the dimensions in a JPEG's baseline start-of-frame segment.
fn jpeg_declaring(width: u16, height: u16) -> Vec<u8> {
    let mut jpeg = encode(DynamicImage::ImageRgb8(gradient(8, 8)), ImageFormat::Jpeg);
    let sof = jpeg
        .windows(2)
        .position(|w| w == [0xff, 0xc0])
        .expect("baseline JPEG");
    jpeg[sof + 5..sof + 7].copy_from_slice(&height.to_be_bytes());
    jpeg[sof + 7..sof + 9].copy_from_slice(&width.to_be_bytes());
    jpeg
}

#[test]
fn decompression_bombs_are_refused_before_allocation() {
    let limits = DecodeLimits::default();
    // 60000 x 60000 = 3.6 gigapixels declared in a file of a few hundred bytes.
    for bomb in [
        png_declaring(60_000, 60_000),
        jpeg_declaring(60_000, 60_000),
    ] {
        match pre::decode(&bomb, limits) {
            Err(ImageError::TooLarge {
                pixels, max_pixels, ..
            }) => {
                assert_eq!(pixels, 3_600_000_000);
                assert_eq!(max_pixels, 40_000_000);
            }
            other => panic!("expected TooLarge, got {other:?}"),
        }
    }
    // The limit is configurable: a 64x48 image is refused under a 1000-pixel budget.
    let small = encode(DynamicImage::ImageRgb8(gradient(64, 48)), ImageFormat::Png);
    let tight = DecodeLimits { max_pixels: 1000 };
    assert!(matches!(
        pre::decode(&small, tight),
        Err(ImageError::TooLarge { .. })
    ));
    assert!(matches!(
        pre::decode(&png_declaring(0, 10), limits),
        Err(ImageError::ZeroSize { .. } | ImageError::Decode { .. })
    ));
}

#[test]
fn raw_rgb8_is_checked_against_its_dimensions() {
    let limits = DecodeLimits::default();
    let ok = pre::from_raw_rgb8(vec![7; 4 * 3 * 3], 4, 3, limits).unwrap();
    assert_eq!(ok.dimensions(), (4, 3));
    assert!(matches!(
        pre::from_raw_rgb8(vec![0; 10], 4, 3, limits),
        Err(ImageError::BadRawLength {
            expected: 36,
            actual: 10,
            ..
        })
    ));
    assert!(matches!(
        pre::from_raw_rgb8(vec![], 0, 3, limits),
        Err(ImageError::ZeroSize { .. })
    ));
    assert!(matches!(
        pre::from_raw_rgb8(vec![], 100_000, 100_000, limits),
        Err(ImageError::TooLarge { .. })
    ));
}

/// The golden inputs are 7-Scenes redkitchen frames 0, 200, 399 and 620 decoded and resized by
/// PIL (bilinear, antialiased) and normalised; ours must produce the same tensors. Measured: fed
/// PIL's decoded pixels our resize is within 1 level (rounding); from the JPEG the two decoders
/// (zune-jpeg here, libjpeg-turbo in PIL) add up to one more, so 2 levels at most, 0.25 on average.
#[test]
fn preprocessing_reproduces_the_golden_inputs() {
    let Some(golden) = common::file("golden/efficientnet_lite0_reference.safetensors") else {
        return;
    };
    let reference = candle_core::safetensors::load(golden, &candle_core::Device::Cpu).unwrap();
    // Stored NHWC under an NCHW shape (see tests/backbone_golden.rs).
    let expected = reference["input"]
        .reshape((4, 224, 224, 3))
        .and_then(|t| t.permute((0, 3, 1, 2)))
        .unwrap();
    let mut frames = Vec::new();
    for n in [0, 200, 399, 620] {
        let rel = format!("data/7scenes/redkitchen/seq-01/frame-{n:06}.color.jpg");
        let Some(path) = common::file(&rel) else {
            return;
        };
        frames.push(pre::decode(&std::fs::read(path).unwrap(), DecodeLimits::default()).unwrap());
    }
    let p = BackboneKind::EfficientNetLite0.preprocess();
    let ours = p.batch(&frames).unwrap();
    // One 8-bit level is 1 / (255 * std) in normalised units: 1/128 for this backbone.
    let levels = ((&ours - &expected).unwrap().abs().unwrap() * 128.0).unwrap();
    let max = levels.max_all().unwrap().to_scalar::<f32>().unwrap();
    let mean = levels.mean_all().unwrap().to_scalar::<f32>().unwrap();
    println!("golden input: max {max:.3} levels, mean {mean:.4} levels");
    assert!(max <= 2.0 + 1e-3, "max difference {max} levels");
    assert!(mean < 0.3, "mean difference {mean} levels");
}
