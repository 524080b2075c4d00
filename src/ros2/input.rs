//! What the node sends the service for one frame: `sensor_msgs` images and camera info turned
//! into the request's image and intrinsics, or refused with a reason the status topic shows.

use super::msg::{CameraInfo, CompressedImage, Image};
use crate::service::proto;

/// Why a frame or its camera info cannot be sent.
// Each variant is documented by its message; the fields are the values it names.
#[allow(missing_docs)]
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum InputError {
    #[error("image encoding {0:?} is not supported (rgb8, bgr8, rgba8, bgra8, mono8)")]
    Encoding(String),
    #[error("image is empty ({width}x{height})")]
    Empty { width: u32, height: u32 },
    #[error("image step {step} is below width {width} x {channels} bytes")]
    Step {
        step: u32,
        width: u32,
        channels: u32,
    },
    #[error("image data has {got} bytes, {need} needed for {height} rows of step {step}")]
    ShortData {
        got: usize,
        need: usize,
        height: u32,
        step: u32,
    },
    #[error("compressed image format {0:?} is a depth image, not a camera image")]
    CompressedDepth(String),
    #[error("compressed image has no data")]
    CompressedEmpty,
    #[error("camera_info is for {info_w}x{info_h} but the image is {image_w}x{image_h}")]
    CameraSize {
        info_w: u32,
        info_h: u32,
        image_w: u32,
        image_h: u32,
    },
    #[error("camera_info uses binning {0}x{1}, which the node does not apply")]
    Binning(u32, u32),
    #[error("camera_info has a region of interest, which the node does not apply")]
    Roi,
    #[error("camera_info has a skewed camera matrix (k[1] = {0})")]
    Skew(f64),
    #[error("camera_info has a non-finite or non-positive focal length")]
    Focal,
    #[error(
        "camera_info distortion {model:?} {d:?} cannot be represented: the service models radial \
         k1, k2 only; use the rectified image (image_rect, `--rectified`) or a k1, k2 calibration"
    )]
    Distortion { model: String, d: Vec<f64> },
}

/// Coefficients below this are taken as absent (calibrators write 0.0, not 1e-17).
const NEGLIGIBLE: f64 = 1e-12;

/// The request's raw image from a `sensor_msgs/Image`: rows unpadded, channels as R, G, B.
pub fn raw_rgb8(img: &Image) -> Result<proto::RawImage, InputError> {
    let (channels, order): (u32, [usize; 3]) = match img.encoding.as_str() {
        "rgb8" => (3, [0, 1, 2]),
        "bgr8" => (3, [2, 1, 0]),
        "rgba8" => (4, [0, 1, 2]),
        "bgra8" => (4, [2, 1, 0]),
        "mono8" | "8UC1" => (1, [0, 0, 0]),
        other => return Err(InputError::Encoding(other.to_string())),
    };
    let (w, h) = (img.width, img.height);
    if w == 0 || h == 0 {
        return Err(InputError::Empty {
            width: w,
            height: h,
        });
    }
    let row = w as u64 * channels as u64;
    if (img.step as u64) < row {
        return Err(InputError::Step {
            step: img.step,
            width: w,
            channels,
        });
    }
    // The last row needs only its pixels, not its padding.
    let need = (img.step as u64 * (h as u64 - 1) + row) as usize;
    if img.data.len() < need {
        return Err(InputError::ShortData {
            got: img.data.len(),
            need,
            height: h,
            step: img.step,
        });
    }
    let mut out = Vec::with_capacity(w as usize * h as usize * 3);
    for y in 0..h as usize {
        let start = y * img.step as usize;
        let line = &img.data[start..start + row as usize];
        if channels == 3 && order == [0, 1, 2] {
            out.extend_from_slice(line);
            continue;
        }
        for px in line.chunks_exact(channels as usize) {
            out.extend_from_slice(&[px[order[0]], px[order[1]], px[order[2]]]);
        }
    }
    Ok(proto::RawImage {
        width: w,
        height: h,
        rgb8: out,
    })
}

/// The request's encoded image from a `sensor_msgs/CompressedImage`. The server recognises
/// JPEG and PNG by their bytes, so `format` only has to not name a depth image (an empty or
/// unknown format is sent as it is, which for a camera is JPEG).
pub fn encoded(img: &CompressedImage) -> Result<Vec<u8>, InputError> {
    if img.format.contains("compressedDepth") {
        return Err(InputError::CompressedDepth(img.format.clone()));
    }
    if img.data.is_empty() {
        return Err(InputError::CompressedEmpty);
    }
    Ok(img.data.clone())
}

/// The request's intrinsics from `camera_info` for an image of `width` x `height`: `k` and the
/// distortion for a raw image, `p` (distortion already removed) for a rectified one. None for
/// an uncalibrated camera (`k[0] == 0`, as ROS drivers publish it): the map's camera is used.
/// Refused: distortion beyond radial k1, k2, binning, a region of interest, skew, a size that
/// differs from the image's.
pub fn intrinsics(
    info: &CameraInfo,
    rectified: bool,
    width: u32,
    height: u32,
) -> Result<Option<proto::CameraIntrinsics>, InputError> {
    if info.width != 0
        && info.height != 0
        && (width != 0 && height != 0)
        && (info.width != width || info.height != height)
    {
        return Err(InputError::CameraSize {
            info_w: info.width,
            info_h: info.height,
            image_w: width,
            image_h: height,
        });
    }
    if info.binning_x > 1 || info.binning_y > 1 {
        return Err(InputError::Binning(info.binning_x, info.binning_y));
    }
    let roi = &info.roi;
    let full = roi.width == 0
        || roi.height == 0
        || (roi.x_offset == 0 && roi.y_offset == 0 && roi.width == width && roi.height == height);
    if !full {
        return Err(InputError::Roi);
    }
    let (fx, fy, cx, cy, skew) = if rectified {
        (info.p[0], info.p[5], info.p[2], info.p[6], info.p[1])
    } else {
        (info.k[0], info.k[4], info.k[2], info.k[5], info.k[1])
    };
    if fx == 0.0 && fy == 0.0 {
        return Ok(None);
    }
    if !(fx.is_finite() && fy.is_finite() && fx > 0.0 && fy > 0.0) {
        return Err(InputError::Focal);
    }
    if skew.abs() > NEGLIGIBLE {
        return Err(InputError::Skew(skew));
    }
    let (k1, k2) = if rectified {
        (0.0, 0.0)
    } else {
        radial(&info.distortion_model, &info.d)?
    };
    Ok(Some(proto::CameraIntrinsics {
        fx,
        fy,
        cx,
        cy,
        k1,
        k2,
    }))
}

/// k1, k2 of a distortion the service can represent: `plumb_bob` / `rational_polynomial`
/// (k1, k2, t1, t2, k3, k4, k5, k6) with everything past k2 zero, or any model with no
/// coefficient at all.
fn radial(model: &str, d: &[f64]) -> Result<(f64, f64), InputError> {
    let refuse = || InputError::Distortion {
        model: model.to_string(),
        d: d.to_vec(),
    };
    if d.iter().any(|v| !v.is_finite()) {
        return Err(refuse());
    }
    if d.iter().all(|v| v.abs() <= NEGLIGIBLE) {
        return Ok((0.0, 0.0));
    }
    match model {
        "plumb_bob" | "rational_polynomial" => {
            if d.iter().skip(2).any(|v| v.abs() > NEGLIGIBLE) {
                return Err(refuse());
            }
            Ok((
                d.first().copied().unwrap_or(0.0),
                d.get(1).copied().unwrap_or(0.0),
            ))
        }
        _ => Err(refuse()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ros2::msg::{Header, RegionOfInterest};

    fn image(encoding: &str, w: u32, h: u32, step: u32, data: Vec<u8>) -> Image {
        Image {
            header: Header::default(),
            height: h,
            width: w,
            encoding: encoding.into(),
            is_bigendian: 0,
            step,
            data,
        }
    }

    #[test]
    fn encodings_become_rgb8_without_row_padding() {
        // 2x2 with one padding byte per row.
        let rgb = image(
            "rgb8",
            2,
            2,
            7,
            vec![1, 2, 3, 4, 5, 6, 99, 7, 8, 9, 10, 11, 12, 99],
        );
        assert_eq!(
            raw_rgb8(&rgb).unwrap().rgb8,
            vec![1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12]
        );
        let bgr = image("bgr8", 1, 1, 3, vec![1, 2, 3]);
        assert_eq!(raw_rgb8(&bgr).unwrap().rgb8, vec![3, 2, 1]);
        let mono = image("mono8", 2, 1, 2, vec![7, 9]);
        assert_eq!(raw_rgb8(&mono).unwrap().rgb8, vec![7, 7, 7, 9, 9, 9]);
        let bgra = image("bgra8", 1, 1, 4, vec![1, 2, 3, 4]);
        assert_eq!(raw_rgb8(&bgra).unwrap().rgb8, vec![3, 2, 1]);
        // The last row needs no padding.
        let tight = image("rgb8", 1, 2, 4, vec![1, 2, 3, 0, 4, 5, 6]);
        assert_eq!(raw_rgb8(&tight).unwrap().rgb8, vec![1, 2, 3, 4, 5, 6]);
    }

    #[test]
    fn malformed_images_are_refused_with_the_reason() {
        assert!(matches!(
            raw_rgb8(&image("yuv422", 2, 2, 4, vec![0; 8])),
            Err(InputError::Encoding(e)) if e == "yuv422"
        ));
        assert!(matches!(
            raw_rgb8(&image("rgb8", 2, 2, 6, vec![0; 11])),
            Err(InputError::ShortData {
                got: 11,
                need: 12,
                ..
            })
        ));
        assert!(matches!(
            raw_rgb8(&image("rgb8", 2, 2, 5, vec![0; 12])),
            Err(InputError::Step { .. })
        ));
        assert!(matches!(
            raw_rgb8(&image("rgb8", 0, 2, 0, vec![])),
            Err(InputError::Empty { .. })
        ));
        let depth = CompressedImage {
            format: "16UC1; compressedDepth".into(),
            data: vec![1],
            ..Default::default()
        };
        assert!(matches!(
            encoded(&depth),
            Err(InputError::CompressedDepth(_))
        ));
        let empty = CompressedImage::default();
        assert_eq!(encoded(&empty), Err(InputError::CompressedEmpty));
    }

    fn info(d: Vec<f64>) -> CameraInfo {
        CameraInfo {
            height: 480,
            width: 640,
            distortion_model: "plumb_bob".into(),
            d,
            k: [525.0, 0.0, 320.0, 0.0, 526.0, 240.0, 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                500.0, 0.0, 321.0, 0.0, 0.0, 501.0, 241.0, 0.0, 0.0, 0.0, 1.0, 0.0,
            ],
            ..Default::default()
        }
    }

    #[test]
    fn camera_info_gives_k_for_raw_and_p_for_rectified_images() {
        let c = intrinsics(&info(vec![0.1, -0.02, 0.0, 0.0, 0.0]), false, 640, 480)
            .unwrap()
            .unwrap();
        assert_eq!(
            (c.fx, c.fy, c.cx, c.cy, c.k1, c.k2),
            (525.0, 526.0, 320.0, 240.0, 0.1, -0.02)
        );
        let r = intrinsics(&info(vec![0.1, -0.02, 0.001, 0.0, 0.3]), true, 640, 480)
            .unwrap()
            .unwrap();
        assert_eq!(
            (r.fx, r.fy, r.cx, r.cy, r.k1, r.k2),
            (500.0, 501.0, 321.0, 241.0, 0.0, 0.0)
        );
        let mut uncalibrated = info(vec![]);
        uncalibrated.k = [0.0; 9];
        assert_eq!(intrinsics(&uncalibrated, false, 640, 480), Ok(None));
    }

    #[test]
    fn camera_info_the_service_cannot_represent_is_refused() {
        for d in [
            vec![0.1, 0.0, 0.001, 0.0, 0.0],
            vec![0.1, 0.0, 0.0, 0.0, 0.1],
        ] {
            assert!(matches!(
                intrinsics(&info(d), false, 640, 480),
                Err(InputError::Distortion { .. })
            ));
        }
        let mut fisheye = info(vec![0.1, 0.0, 0.0, 0.0]);
        fisheye.distortion_model = "equidistant".into();
        assert!(matches!(
            intrinsics(&fisheye, false, 640, 480),
            Err(InputError::Distortion { .. })
        ));
        assert!(matches!(
            intrinsics(&info(vec![]), false, 320, 240),
            Err(InputError::CameraSize { .. })
        ));
        let mut binned = info(vec![]);
        binned.binning_x = 2;
        assert_eq!(
            intrinsics(&binned, false, 640, 480),
            Err(InputError::Binning(2, 0))
        );
        let mut roi = info(vec![]);
        roi.roi = RegionOfInterest {
            x_offset: 10,
            y_offset: 0,
            height: 100,
            width: 100,
            do_rectify: false,
        };
        assert_eq!(intrinsics(&roi, false, 640, 480), Err(InputError::Roi));
        let mut nan = info(vec![]);
        nan.k[0] = f64::NAN;
        assert_eq!(intrinsics(&nan, false, 640, 480), Err(InputError::Focal));
    }
}
