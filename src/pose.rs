//! Camera poses: camera-to-world position and orientation, conversions from the datasets' forms,
//! and the translation / rotation errors every evaluation reports.
//!
//! Convention everywhere in posegnn: a [`Pose`] maps camera coordinates to world (map)
//! coordinates, `x_world = R * x_camera + position`; `position` is the camera centre in metres and
//! `rotation` the unit quaternion (w, x, y, z) of R with w >= 0.

use serde::{Deserialize, Serialize};

/// Why a pose could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PoseError {
    /// A value is NaN or infinite.
    #[error("the pose has a non-finite value")]
    NotFinite,
    /// The rotation part is too far from a rotation to be repaired (or is a reflection).
    #[error("not a rotation matrix: {0}")]
    NotARotation(String),
    /// The quaternion has (almost) zero length.
    #[error("quaternion of zero length")]
    ZeroQuaternion,
}

/// A camera-to-world pose.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    /// Camera centre in world coordinates, metres.
    pub position: [f64; 3],
    /// Camera-to-world rotation as a unit quaternion (w, x, y, z), w >= 0.
    pub rotation: [f64; 4],
}

type Mat3 = [[f64; 3]; 3];

fn det(a: &Mat3) -> f64 {
    a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
        - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
        + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
}

/// Inverse transpose via the cofactor matrix: cof(A) / det(A) = A^{-T}.
fn inverse_transpose(a: &Mat3) -> Option<Mat3> {
    let d = det(a);
    if d.abs() < 1e-12 {
        return None;
    }
    let c =
        |r0: usize, r1: usize, c0: usize, c1: usize| a[r0][c0] * a[r1][c1] - a[r0][c1] * a[r1][c0];
    Some([
        [c(1, 2, 1, 2) / d, -c(1, 2, 0, 2) / d, c(1, 2, 0, 1) / d],
        [-c(0, 2, 1, 2) / d, c(0, 2, 0, 2) / d, -c(0, 2, 0, 1) / d],
        [c(0, 1, 1, 2) / d, -c(0, 1, 0, 2) / d, c(0, 1, 0, 1) / d],
    ])
}

/// The nearest rotation to `m` (polar decomposition by Newton's iteration).
///
/// Dataset rotations are orthonormal only to ~4e-4; a quaternion read straight off such a
/// matrix would not be the closest rotation, so it is repaired first.
pub fn orthonormalize(m: &Mat3) -> Result<Mat3, PoseError> {
    if m.iter().flatten().any(|v| !v.is_finite()) {
        return Err(PoseError::NotFinite);
    }
    if det(m) <= 0.0 {
        return Err(PoseError::NotARotation(format!(
            "determinant {:.3} <= 0",
            det(m)
        )));
    }
    let mut r = *m;
    for _ in 0..20 {
        let it = inverse_transpose(&r).ok_or_else(|| PoseError::NotARotation("singular".into()))?;
        let next: Mat3 =
            std::array::from_fn(|i| std::array::from_fn(|j| 0.5 * (r[i][j] + it[i][j])));
        let delta: f64 = next
            .iter()
            .flatten()
            .zip(r.iter().flatten())
            .map(|(a, b)| (a - b).abs())
            .sum();
        r = next;
        if delta < 1e-15 {
            break;
        }
    }
    // A matrix far from any rotation (a scale, a shear) is an input error, not noise to repair.
    let drift: f64 = r
        .iter()
        .flatten()
        .zip(m.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    if drift > 0.05 {
        return Err(PoseError::NotARotation(format!(
            "{drift:.3} away from the nearest rotation"
        )));
    }
    Ok(r)
}

/// Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix (Shepperd's method).
pub fn quaternion_from_matrix(r: &Mat3) -> [f64; 4] {
    let trace = r[0][0] + r[1][1] + r[2][2];
    let q = if trace > 0.0 {
        let s = (trace + 1.0).sqrt() * 2.0;
        [
            0.25 * s,
            (r[2][1] - r[1][2]) / s,
            (r[0][2] - r[2][0]) / s,
            (r[1][0] - r[0][1]) / s,
        ]
    } else if r[0][0] > r[1][1] && r[0][0] > r[2][2] {
        let s = (1.0 + r[0][0] - r[1][1] - r[2][2]).sqrt() * 2.0;
        [
            (r[2][1] - r[1][2]) / s,
            0.25 * s,
            (r[0][1] + r[1][0]) / s,
            (r[0][2] + r[2][0]) / s,
        ]
    } else if r[1][1] > r[2][2] {
        let s = (1.0 + r[1][1] - r[0][0] - r[2][2]).sqrt() * 2.0;
        [
            (r[0][2] - r[2][0]) / s,
            (r[0][1] + r[1][0]) / s,
            0.25 * s,
            (r[1][2] + r[2][1]) / s,
        ]
    } else {
        let s = (1.0 + r[2][2] - r[0][0] - r[1][1]).sqrt() * 2.0;
        [
            (r[1][0] - r[0][1]) / s,
            (r[0][2] + r[2][0]) / s,
            (r[1][2] + r[2][1]) / s,
            0.25 * s,
        ]
    };
    canonical(q)
}

/// Rotation matrix of a unit quaternion (w, x, y, z).
pub fn matrix_from_quaternion(q: &[f64; 4]) -> Mat3 {
    let [w, x, y, z] = *q;
    [
        [
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y - w * z),
            2.0 * (x * z + w * y),
        ],
        [
            2.0 * (x * y + w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z - w * x),
        ],
        [
            2.0 * (x * z - w * y),
            2.0 * (y * z + w * x),
            1.0 - 2.0 * (x * x + y * y),
        ],
    ]
}

/// q and -q are the same rotation: keep the one with w >= 0.
fn canonical(q: [f64; 4]) -> [f64; 4] {
    if q[0] < 0.0 { q.map(|v| -v) } else { q }
}

/// Normalises a quaternion to unit length with w >= 0.
pub fn normalize_quaternion(q: [f64; 4]) -> Result<[f64; 4], PoseError> {
    if q.iter().any(|v| !v.is_finite()) {
        return Err(PoseError::NotFinite);
    }
    let n = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if n < 1e-12 {
        return Err(PoseError::ZeroQuaternion);
    }
    Ok(canonical(q.map(|v| v / n)))
}

impl Pose {
    /// A pose from a position and any non-zero quaternion (normalised here).
    pub fn new(position: [f64; 3], rotation: [f64; 4]) -> Result<Self, PoseError> {
        if position.iter().any(|v| !v.is_finite()) {
            return Err(PoseError::NotFinite);
        }
        Ok(Self {
            position,
            rotation: normalize_quaternion(rotation)?,
        })
    }

    /// From a 4x4 camera-to-world matrix (7-Scenes' form), repairing the rotation.
    pub fn from_matrix(m: &[[f64; 4]; 4]) -> Result<Self, PoseError> {
        let r: Mat3 = std::array::from_fn(|i| std::array::from_fn(|j| m[i][j]));
        let r = orthonormalize(&r)?;
        Self::new([m[0][3], m[1][3], m[2][3]], quaternion_from_matrix(&r))
    }

    /// The 4x4 camera-to-world matrix.
    pub fn to_matrix(&self) -> [[f64; 4]; 4] {
        let r = matrix_from_quaternion(&self.rotation);
        let p = self.position;
        [
            [r[0][0], r[0][1], r[0][2], p[0]],
            [r[1][0], r[1][1], r[1][2], p[1]],
            [r[2][0], r[2][1], r[2][2], p[2]],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }

    /// From Cambridge Landmarks' form: camera centre and world-to-camera rotation quaternion.
    pub fn from_cambridge(
        centre: [f64; 3],
        q_world_to_camera: [f64; 4],
    ) -> Result<Self, PoseError> {
        let q = normalize_quaternion(q_world_to_camera)?;
        // The inverse of a unit quaternion is its conjugate.
        Self::new(centre, [q[0], -q[1], -q[2], -q[3]])
    }

    /// To Cambridge Landmarks' form: (camera centre, world-to-camera quaternion, w >= 0).
    pub fn to_cambridge(&self) -> ([f64; 3], [f64; 4]) {
        let q = self.rotation;
        (self.position, canonical([q[0], -q[1], -q[2], -q[3]]))
    }

    /// Distance between the camera centres, metres.
    pub fn translation_error(&self, other: &Pose) -> f64 {
        self.position
            .iter()
            .zip(&other.position)
            .map(|(a, b)| (a - b) * (a - b))
            .sum::<f64>()
            .sqrt()
    }

    /// Angle of the relative rotation, degrees: 2 atan2(|v|, |w|) of q1* q2, exact near zero
    /// (2 acos(|<q1, q2>|) turns a dot product that rounds to 1 - 1e-16 into 1.7e-6 degrees,
    /// and is flat there, so it cannot resolve small angles either).
    pub fn rotation_error_deg(&self, other: &Pose) -> f64 {
        let [aw, ax, ay, az] = self.rotation;
        let [bw, bx, by, bz] = other.rotation;
        // The conjugate of a times b, each vector term a difference of two products that
        // cancels exactly when a = b.
        let w = aw * bw + ax * bx + ay * by + az * bz;
        let x = (aw * bx - ax * bw) + (az * by - ay * bz);
        let y = (aw * by - ay * bw) + (ax * bz - az * bx);
        let z = (aw * bz - az * bw) + (ay * bx - ax * by);
        let v = (x * x + y * y + z * z).sqrt();
        2.0 * v.atan2(w.abs()).to_degrees()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn mat_mul(a: &Mat3, b: &Mat3) -> Mat3 {
        std::array::from_fn(|i| std::array::from_fn(|j| (0..3).map(|k| a[i][k] * b[k][j]).sum()))
    }

    fn transpose(a: &Mat3) -> Mat3 {
        std::array::from_fn(|i| std::array::from_fn(|j| a[j][i]))
    }

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    /// 90 degrees about z: camera x axis points along world y.
    const RZ90: [[f64; 4]; 4] = [
        [0.0, -1.0, 0.0, 1.0],
        [1.0, 0.0, 0.0, 2.0],
        [0.0, 0.0, 1.0, 3.0],
        [0.0, 0.0, 0.0, 1.0],
    ];

    #[test]
    fn matrix_to_quaternion_on_a_hand_made_rotation() {
        let p = Pose::from_matrix(&RZ90).unwrap();
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert_eq!(p.position, [1.0, 2.0, 3.0]);
        for (a, b) in p.rotation.iter().zip([h, 0.0, 0.0, h]) {
            assert!(close(*a, b, 1e-12), "{:?}", p.rotation);
        }
        let back = p.to_matrix();
        for i in 0..4 {
            for j in 0..4 {
                assert!(close(back[i][j], RZ90[i][j], 1e-12));
            }
        }
    }

    #[test]
    fn every_branch_of_shepperd_round_trips_with_positive_w() {
        // Rotations by ~180 degrees about each axis exercise the non-trace branches.
        for axis in [
            [1.0, 0.0, 0.0],
            [0.0, 1.0, 0.0],
            [0.0, 0.0, 1.0],
            [0.6, 0.0, 0.8],
        ] {
            for angle in [0.3f64, 2.0, 3.1, std::f64::consts::PI - 1e-5] {
                let (s, c) = ((angle / 2.0).sin(), (angle / 2.0).cos());
                let q = [c, axis[0] * s, axis[1] * s, axis[2] * s];
                let back = quaternion_from_matrix(&matrix_from_quaternion(&q));
                assert!(back[0] >= 0.0);
                let dot: f64 = q.iter().zip(&back).map(|(a, b)| a * b).sum();
                assert!(close(dot.abs(), 1.0, 1e-9), "{q:?} vs {back:?}");
            }
        }
    }

    #[test]
    fn slightly_skewed_rotations_are_repaired_and_bad_ones_refused() {
        let mut m = RZ90;
        m[0][0] += 4e-4;
        m[1][2] -= 3e-4;
        let p = Pose::from_matrix(&m).unwrap();
        assert!(p.rotation_error_deg(&Pose::from_matrix(&RZ90).unwrap()) < 0.05);
        let r = matrix_from_quaternion(&p.rotation);
        let rrt = mat_mul(&r, &transpose(&r));
        for (i, row) in rrt.iter().enumerate() {
            for (j, v) in row.iter().enumerate() {
                assert!(close(*v, if i == j { 1.0 } else { 0.0 }, 1e-12));
            }
        }
        let mut scaled = RZ90;
        scaled[0][1] = -2.0;
        assert!(matches!(
            Pose::from_matrix(&scaled),
            Err(PoseError::NotARotation(_))
        ));
        let mut mirror = RZ90;
        mirror[2][2] = -1.0;
        assert!(matches!(
            Pose::from_matrix(&mirror),
            Err(PoseError::NotARotation(_))
        ));
        let mut nan = RZ90;
        nan[1][1] = f64::NAN;
        assert_eq!(Pose::from_matrix(&nan), Err(PoseError::NotFinite));
    }

    #[test]
    fn cambridge_conversion_both_ways_on_a_hand_made_pose() {
        // A camera at (10, 0, 5) turned 90 degrees about world z. Camera-to-world rotation is
        // Rz(90), so the world-to-camera quaternion Cambridge stores is Rz(-90) = (h, 0, 0, -h),
        // written here with the opposite sign to check the canonical w >= 0.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        let p = Pose::from_cambridge([10.0, 0.0, 5.0], [-h, 0.0, 0.0, h]).unwrap();
        let expected = Pose::from_matrix(&[
            [0.0, -1.0, 0.0, 10.0],
            [1.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 5.0],
            [0.0, 0.0, 0.0, 1.0],
        ])
        .unwrap();
        assert!(p.rotation_error_deg(&expected) < 1e-9);
        assert!(p.translation_error(&expected) < 1e-12);
        let (c, q) = p.to_cambridge();
        assert_eq!(c, [10.0, 0.0, 5.0]);
        for (a, b) in q.iter().zip([h, 0.0, 0.0, -h]) {
            assert!(close(*a, b, 1e-12), "{q:?}");
        }
        // A world point straight ahead of the camera (camera +z) lies at centre + R * (0,0,1).
        let r = matrix_from_quaternion(&p.rotation);
        assert!(close(r[2][2], 1.0, 1e-12));
    }

    #[test]
    fn errors_on_hand_computed_cases() {
        let a = Pose::new([0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]).unwrap();
        let (s, c) = (20f64.to_radians().sin(), 20f64.to_radians().cos());
        let b = Pose::new([3.0, 4.0, 0.0], [c, s, 0.0, 0.0]).unwrap();
        assert!(close(a.translation_error(&b), 5.0, 1e-12));
        assert!(close(a.rotation_error_deg(&b), 40.0, 1e-9));
        // q and -q are the same rotation: zero error.
        let neg = Pose {
            rotation: [-c, -s, 0.0, 0.0],
            ..b
        };
        assert!(close(b.rotation_error_deg(&neg), 0.0, 1e-12));
        assert_eq!(
            Pose::new([0.0; 3], [0.0; 4]),
            Err(PoseError::ZeroQuaternion)
        );
    }

    #[test]
    fn the_rotation_error_is_exact_near_zero() {
        // A unit quaternion whose squared norm rounds below 1: identical poses must give 0,
        // whatever the CPU's rounding (2 acos gave 1.7e-6 degrees here).
        let q = [0.36, 0.48, -0.64, 0.48];
        let a = Pose {
            position: [0.0; 3],
            rotation: q,
        };
        assert_eq!(a.rotation_error_deg(&a), 0.0);
        // A nanoradian about z is resolved to 1e-6 of itself.
        let h = 0.5e-9f64;
        let b = Pose::new([0.0; 3], [h.cos(), 0.0, 0.0, h.sin()]).unwrap();
        let one = Pose::new([0.0; 3], [1.0, 0.0, 0.0, 0.0]).unwrap();
        let got = one.rotation_error_deg(&b).to_radians();
        assert!((got - 1e-9).abs() < 1e-15, "{got}");
    }
}
