//! A pinhole camera with optional two-term radial distortion: pixels to bearings and back.
//!
//! Pixel coordinates follow OpenCV: the centre of pixel (u, v) is at (u, v), so a 640x480
//! camera's principal point is typically (320, 240) and a keypoint at integer pixel (x, y)
//! means the centre of that pixel.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::GeometryError;

/// Intrinsics of an image of `width` x `height` pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Radial distortion, r^2 term (0 for none).
    #[serde(default)]
    pub k1: f64,
    /// Radial distortion, r^4 term.
    #[serde(default)]
    pub k2: f64,
}

impl Camera {
    /// An undistorted pinhole camera.
    pub fn pinhole(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            k1: 0.0,
            k2: 0.0,
        }
    }

    /// Refuses what no camera can be: non-finite values, a focal length that is not positive,
    /// a principal point outside the image, an empty image.
    pub fn validate(&self) -> Result<(), GeometryError> {
        let bad = |m: String| Err(GeometryError::BadInput(m));
        let values = [self.fx, self.fy, self.cx, self.cy, self.k1, self.k2];
        if values.iter().any(|v| !v.is_finite()) {
            return bad(format!("camera values must be finite: {self:?}"));
        }
        if self.width == 0 || self.height == 0 {
            return bad(format!("image of {}x{}", self.width, self.height));
        }
        if self.fx <= 0.0 || self.fy <= 0.0 {
            return bad(format!(
                "focal lengths must be positive: fx {} fy {}",
                self.fx, self.fy
            ));
        }
        if !(0.0..=self.width as f64).contains(&self.cx)
            || !(0.0..=self.height as f64).contains(&self.cy)
        {
            return bad(format!(
                "principal point ({}, {}) outside the {}x{} image",
                self.cx, self.cy, self.width, self.height
            ));
        }
        Ok(())
    }

    /// The same camera for the image resized to `width` x `height` (focal lengths and
    /// principal point scaled per axis).
    pub fn scaled(&self, width: u32, height: u32) -> Self {
        let (sx, sy) = (
            width as f64 / self.width as f64,
            height as f64 / self.height as f64,
        );
        Self {
            width,
            height,
            fx: self.fx * sx,
            fy: self.fy * sy,
            cx: self.cx * sx,
            cy: self.cy * sy,
            ..*self
        }
    }

    fn has_distortion(&self) -> bool {
        self.k1 != 0.0 || self.k2 != 0.0
    }

    /// The pixel of a point in camera coordinates, or `None` for a point not in front.
    pub fn project(&self, xc: &Vector3<f64>) -> Option<[f64; 2]> {
        if xc.z <= 1e-12 {
            return None;
        }
        let (x, y) = (xc.x / xc.z, xc.y / xc.z);
        let d = if self.has_distortion() {
            let r2 = x * x + y * y;
            1.0 + r2 * (self.k1 + r2 * self.k2)
        } else {
            1.0
        };
        Some([self.fx * x * d + self.cx, self.fy * y * d + self.cy])
    }

    /// Undistorted normalised coordinates (x/z, y/z) of a pixel's ray.
    pub fn normalized(&self, px: [f64; 2]) -> [f64; 2] {
        let (xd, yd) = ((px[0] - self.cx) / self.fx, (px[1] - self.cy) / self.fy);
        if !self.has_distortion() {
            return [xd, yd];
        }
        // Fixed point of x = xd / d(|x|^2): converges for the mild distortion of real lenses.
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let r2 = x * x + y * y;
            let d = 1.0 + r2 * (self.k1 + r2 * self.k2);
            let (nx, ny) = (xd / d, yd / d);
            let done = (nx - x).abs() + (ny - y).abs() < 1e-14;
            (x, y) = (nx, ny);
            if done {
                break;
            }
        }
        [x, y]
    }

    /// The unit direction, in camera coordinates, of a pixel's ray.
    pub fn bearing(&self, px: [f64; 2]) -> Vector3<f64> {
        let [x, y] = self.normalized(px);
        Vector3::new(x, y, 1.0).normalize()
    }

    /// Whether a pixel lies inside the image.
    pub fn contains(&self, px: [f64; 2]) -> bool {
        px[0] >= -0.5
            && px[1] >= -0.5
            && px[0] < self.width as f64 - 0.5
            && px[1] < self.height as f64 - 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn project_and_bearing_invert_each_other_with_and_without_distortion() {
        for (k1, k2) in [(0.0, 0.0), (-0.12, 0.03), (0.08, -0.01)] {
            let cam = Camera {
                k1,
                k2,
                ..Camera::pinhole(640, 480, 525.0, 530.0, 319.5, 241.0)
            };
            for px in [[0.0, 0.0], [320.0, 240.0], [639.0, 479.0], [100.5, 400.25]] {
                let b = cam.bearing(px);
                assert!((b.norm() - 1.0).abs() < 1e-12);
                let back = cam.project(&(b * 3.7)).unwrap();
                assert!(
                    (back[0] - px[0]).abs() < 1e-8 && (back[1] - px[1]).abs() < 1e-8,
                    "{k1} {px:?} {back:?}"
                );
            }
        }
        let cam = Camera::pinhole(640, 480, 500.0, 500.0, 320.0, 240.0);
        assert!(cam.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        assert_eq!(
            cam.project(&Vector3::new(0.0, 0.0, 2.0)),
            Some([320.0, 240.0])
        );
    }

    #[test]
    fn scaling_follows_the_image_and_nonsense_is_refused() {
        let cam = Camera::pinhole(640, 480, 525.0, 525.0, 320.0, 240.0);
        let half = cam.scaled(320, 240);
        assert_eq!((half.fx, half.cx, half.cy), (262.5, 160.0, 120.0));
        assert!(cam.validate().is_ok());
        for bad in [
            Camera { fx: 0.0, ..cam },
            Camera { fy: -3.0, ..cam },
            Camera { cx: 700.0, ..cam },
            Camera {
                cy: f64::NAN,
                ..cam
            },
            Camera { width: 0, ..cam },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
