//! Depth images and the cameras of a scene: 16-bit depth PNGs, and `calibration.json` (the
//! colour camera, the depth camera and the transform between them). In 7-Scenes the two are
//! separate cameras of the Kinect, not registered (colour fx 525, depth fx 585), and the poses
//! are the depth camera's; a depth measurement is carried into the colour image through the
//! calibration before a colour keypoint can use it.

use std::path::Path;

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::{DatasetError, read_text};
use crate::geometry::{Camera, Rigid};

/// A depth image in metres, row-major; 0 where there is no measurement.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthImage {
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Metres per pixel; 0 = none.
    pub metres: Vec<f32>,
}

impl DepthImage {
    /// The depth at pixel (x, y), or `None` outside the image or where there is none.
    pub fn at(&self, x: i64, y: i64) -> Option<f32> {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return None;
        }
        let d = self.metres[y as usize * self.width as usize + x as usize];
        (d > 0.0).then_some(d)
    }
}

/// Reads a 16-bit PNG of millimetres (`invalid` values, and 0, mean no measurement).
pub fn read_depth_png(path: &Path, invalid: &[u16]) -> Result<DepthImage, DatasetError> {
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode_depth_png(&bytes, invalid, path)
}

/// [`read_depth_png`] on a file's bytes (`origin` names them in errors).
pub fn decode_depth_png(
    bytes: &[u8],
    invalid: &[u16],
    origin: &Path,
) -> Result<DepthImage, DatasetError> {
    let path = origin;
    let bad = |message: String| DatasetError::Parse {
        path: path.to_path_buf(),
        line: 1,
        message,
    };
    let img = image::load_from_memory_with_format(bytes, image::ImageFormat::Png)
        .map_err(|e| bad(format!("not a PNG: {e}")))?;
    let image::DynamicImage::ImageLuma16(img) = img else {
        return Err(bad(format!(
            "a depth image must be 16-bit grayscale, got {:?}",
            img.color()
        )));
    };
    let (width, height) = img.dimensions();
    let metres = img
        .into_raw()
        .into_iter()
        .map(|mm| {
            if mm == 0 || invalid.contains(&mm) {
                0.0
            } else {
                mm as f32 / 1000.0
            }
        })
        .collect();
    Ok(DepthImage {
        width,
        height,
        metres,
    })
}

/// Which camera a scene's poses are the poses of.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PosesOf {
    /// The colour camera (the images' own).
    Color,
    /// The depth camera (7-Scenes).
    Depth,
}

/// The cameras of a scene.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Calibration {
    /// The colour camera, whose images the map is built from.
    pub color: Camera,
    /// The depth camera.
    pub depth: Camera,
    /// Depth-camera coordinates to colour-camera coordinates: x_color = depth_to_color(x_depth).
    pub depth_to_color: Rigid,
    /// Whose poses the pose files hold.
    pub poses_are: PosesOf,
    /// True metres per metre the depth images read (1 unless the file says otherwise).
    pub depth_scale: f64,
}

impl Calibration {
    /// Depth registered with colour: one camera for both.
    pub fn registered(camera: Camera) -> Self {
        Self {
            color: camera,
            depth: camera,
            depth_to_color: Rigid::identity(),
            poses_are: PosesOf::Color,
            depth_scale: 1.0,
        }
    }

    /// The transform from colour-camera coordinates to those of the camera the poses refer to:
    /// a colour camera's camera-to-world is pose * inverse(this); the pose is the colour
    /// camera-to-world * this.
    pub fn color_to_pose_frame(&self) -> Rigid {
        match self.poses_are {
            PosesOf::Color => Rigid::identity(),
            PosesOf::Depth => self.depth_to_color.inverse(),
        }
    }

    /// Reads `calibration.json` (the layout of the shared 7-Scenes folder).
    pub fn read(path: &Path) -> Result<Self, DatasetError> {
        #[derive(Deserialize)]
        struct Cam {
            width: u32,
            height: u32,
            fx: f64,
            fy: f64,
            cx: f64,
            cy: f64,
        }
        #[derive(Deserialize)]
        struct File {
            color: Cam,
            depth: Cam,
            depth_to_color: [[f64; 4]; 4],
            poses_are: PosesOf,
            #[serde(default = "one")]
            depth_scale: f64,
        }
        fn one() -> f64 {
            1.0
        }
        let text = read_text(path)?;
        let f: File = serde_json::from_str(&text).map_err(|e| DatasetError::Parse {
            path: path.to_path_buf(),
            line: e.line(),
            message: e.to_string(),
        })?;
        let cam = |c: &Cam| Camera::pinhole(c.width, c.height, c.fx, c.fy, c.cx, c.cy);
        let m = f.depth_to_color;
        let r = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
        let bad = |message: String| DatasetError::Parse {
            path: path.to_path_buf(),
            line: 1,
            message,
        };
        if m.iter().flatten().any(|v| !v.is_finite())
            || (r * r.transpose() - nalgebra::Matrix3::identity()).amax() > 1e-3
        {
            return Err(bad("depth_to_color is not a rigid transform".into()));
        }
        if !(f.depth_scale.is_finite() && f.depth_scale > 0.0) {
            return Err(bad(format!(
                "depth_scale {} is not a positive number",
                f.depth_scale
            )));
        }
        let (color, depth) = (cam(&f.color), cam(&f.depth));
        for c in [color, depth] {
            c.validate().map_err(|e| bad(e.to_string()))?;
        }
        Ok(Self {
            color,
            depth,
            depth_to_color: Rigid {
                r: nalgebra::Rotation3::from_matrix(&r),
                t: Vector3::new(m[0][3], m[1][3], m[2][3]),
            },
            poses_are: f.poses_are,
            depth_scale: f.depth_scale,
        })
    }
}

/// How a colour keypoint gets its depth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthModel {
    /// Through the calibration: every depth pixel back-projected with the depth camera,
    /// carried into the colour camera and projected there (nearest surface wins).
    Calibrated,
    /// As if depth were registered with colour: the depth at the keypoint's own pixel, with the
    /// depth camera's intrinsics for both, and the poses taken as the image camera's.
    Registered,
}

/// The depth of every colour pixel the depth camera saw, in colour-camera coordinates (z):
/// the calibrated model's colour-aligned depth map. Each depth pixel lands on its nearest
/// colour pixel; where several land, the nearest surface wins.
pub fn depth_in_color(depth: &DepthImage, calib: &Calibration) -> DepthImage {
    let c = &calib.color;
    let mut out = vec![0f32; c.width as usize * c.height as usize];
    for y in 0..depth.height {
        for x in 0..depth.width {
            let Some(z) = depth.at(x as i64, y as i64) else {
                continue;
            };
            let b = calib.depth.normalized([x as f64, y as f64]);
            let xd = Vector3::new(b[0], b[1], 1.0) * (z as f64 * calib.depth_scale);
            let xc = calib.depth_to_color.apply(&xd);
            let Some(px) = c.project(&xc) else {
                continue;
            };
            let (u, v) = (px[0].round(), px[1].round());
            if u < 0.0 || v < 0.0 || u >= c.width as f64 || v >= c.height as f64 {
                continue;
            }
            let at = v as usize * c.width as usize + u as usize;
            let zc = xc.z as f32;
            if out[at] == 0.0 || zc < out[at] {
                out[at] = zc;
            }
        }
    }
    DepthImage {
        width: c.width,
        height: c.height,
        metres: out,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_registered_calibration_maps_every_depth_pixel_to_itself() {
        let cam = Camera::pinhole(8, 6, 5.0, 5.0, 4.0, 3.0);
        let depth = DepthImage {
            width: 8,
            height: 6,
            metres: (0..48)
                .map(|i| {
                    if i % 7 == 0 {
                        0.0
                    } else {
                        1.0 + i as f32 * 0.01
                    }
                })
                .collect(),
        };
        let aligned = depth_in_color(&depth, &Calibration::registered(cam));
        assert_eq!(aligned, depth);
    }

    #[test]
    fn a_shifted_depth_camera_moves_the_depth_and_the_nearest_surface_wins() {
        let cam = Camera::pinhole(64, 48, 40.0, 40.0, 32.0, 24.0);
        // The depth camera sits 10 cm to the colour camera's left: x_color = x_depth - 0.1.
        let calib = Calibration {
            depth_to_color: Rigid {
                r: nalgebra::Rotation3::identity(),
                t: Vector3::new(-0.1, 0.0, 0.0),
            },
            poses_are: PosesOf::Depth,
            ..Calibration::registered(cam)
        };
        let mut metres = vec![2.0f32; 64 * 48];
        // A near object at depth pixel (40, 24), 1 m away.
        metres[24 * 64 + 40] = 1.0;
        let aligned = depth_in_color(
            &DepthImage {
                width: 64,
                height: 48,
                metres,
            },
            &calib,
        );
        // At 2 m the shift is 40 * 0.1 / 2 = 2 px to the left; at 1 m, 4 px.
        assert_eq!(aligned.at(36, 24), Some(1.0));
        assert_eq!(aligned.at(20, 10), Some(2.0));
        // The colour pixels right of the depth image's coverage see nothing.
        assert_eq!(aligned.at(63, 10), None);
        // The pose frame is the depth camera's: colour -> depth adds the 10 cm back.
        let back = calib.color_to_pose_frame().apply(&Vector3::zeros());
        assert!((back - Vector3::new(0.1, 0.0, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn a_depth_scale_scales_every_depth_and_the_file_may_give_one() {
        let cam = Camera::pinhole(8, 6, 5.0, 5.0, 4.0, 3.0);
        let depth = DepthImage {
            width: 8,
            height: 6,
            metres: (0..48).map(|i| 1.0 + i as f32 * 0.01).collect(),
        };
        let calib = Calibration {
            depth_scale: 1.25,
            ..Calibration::registered(cam)
        };
        let aligned = depth_in_color(&depth, &calib);
        for (a, d) in aligned.metres.iter().zip(&depth.metres) {
            assert!((a - d * 1.25).abs() < 1e-5, "{a} against {d}");
        }

        let dir = std::env::temp_dir().join(format!("posegnn-calib-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = |extra: &str| {
            let path = dir.join("calibration.json");
            let cam =
                r#"{"width": 640, "height": 480, "fx": 525, "fy": 525, "cx": 320, "cy": 240}"#;
            std::fs::write(
                &path,
                format!(
                    r#"{{"color": {cam}, "depth": {cam}, "poses_are": "depth", {extra}
                    "depth_to_color": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}}"#
                ),
            )
            .unwrap();
            Calibration::read(&path)
        };
        assert_eq!(file("").unwrap().depth_scale, 1.0);
        assert_eq!(file(r#""depth_scale": 1.02,"#).unwrap().depth_scale, 1.02);
        assert!(file(r#""depth_scale": 0,"#).is_err());
        assert!(file(r#""depth_scale": -1,"#).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
