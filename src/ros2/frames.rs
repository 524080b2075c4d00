//! The frame changes between the service's answer and what a ROS 2 stack reads, as pure
//! functions: the map's pose convention -> the image's optical frame (REP 103: x right, y down,
//! z forward) -> `base_link`, the robot's `map` frame, `map -> odom` (REP 105); the covariance
//! carried through each change to first order (rotated with the pose, not copied); the
//! conservative form nav2 accepts; transform look-ups over `/tf_static` and `/tf`.

use std::collections::{BTreeMap, HashMap};

use nalgebra::{Isometry3, Matrix3, Matrix6, Quaternion, Translation3, UnitQuaternion};

/// A rigid transform `T_parent<-child` (maps child coordinates to parent coordinates).
pub type Transform = Isometry3<f64>;

/// A pose (`T_frame<-body`) with its 6x6 covariance in ROS's `PoseWithCovariance` order:
/// position x, y, z, then rotation about the frame's fixed X, Y, Z axes (R = exp(phi) R_hat);
/// m^2 and rad^2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseCov {
    /// `T_frame<-body`.
    pub pose: Transform,
    /// Its covariance, in the order above.
    pub cov: Matrix6<f64>,
}

/// `left * pose * right` with the covariance carried to first order.
///
/// With pose = (R, t), left = (Ra, ta), right = (Rb, tb): the result is
/// (Ra R Rb, Ra (R tb + t) + ta). A perturbation R = exp(phi) R_hat, t = t_hat + dt moves the
/// result's rotation by Ra phi (about the left frame's axes) and its position by
/// Ra dt - Ra [R_hat tb]x phi, so J = [[Ra, -Ra [R_hat tb]x], [0, Ra]] and cov' = J cov J^T.
pub fn change_frames(p: &PoseCov, left: &Transform, right: &Transform) -> PoseCov {
    let ra: Matrix3<f64> = left.rotation.to_rotation_matrix().into_inner();
    let lever = p.pose.rotation * right.translation.vector;
    let mut j = Matrix6::<f64>::zeros();
    j.fixed_view_mut::<3, 3>(0, 0).copy_from(&ra);
    j.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(-ra * lever.cross_matrix()));
    j.fixed_view_mut::<3, 3>(3, 3).copy_from(&ra);
    let cov = j * p.cov * j.transpose();
    PoseCov {
        pose: left * p.pose * right,
        cov: (cov + cov.transpose()) * 0.5,
    }
}

/// The largest value nav2 accepts in a covariance (`nav2_ros_common` validate_messages).
pub const NAV2_MAX_COVARIANCE: f64 = 1e9;

/// A covariance nav2 accepts (every element finite and within [0, 1e9]) that never claims more
/// certainty than `cov`: each negative off-diagonal c_ij is zeroed and |c_ij| added to both
/// c_ii and c_jj. The change is [[|c|, |c|], [|c|, |c|]] on (i, j), positive semi-definite, so
/// the result dominates `cov` in every direction (a wider ellipsoid, never a narrower one).
/// None when `cov` holds a non-finite value.
pub fn nav2_safe(cov: &Matrix6<f64>) -> Option<Matrix6<f64>> {
    if cov.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let mut out = *cov;
    for i in 0..6 {
        for j in (i + 1)..6 {
            let c = 0.5 * (cov[(i, j)] + cov[(j, i)]);
            if c < 0.0 {
                out[(i, j)] = 0.0;
                out[(j, i)] = 0.0;
                out[(i, i)] -= c;
                out[(j, j)] -= c;
            } else {
                out[(i, j)] = c;
                out[(j, i)] = c;
            }
        }
    }
    for v in out.iter_mut() {
        *v = v.clamp(0.0, NAV2_MAX_COVARIANCE);
    }
    Some(out)
}

/// The diagonal of a covariance (what `/initialpose` carries: AMCL reads the variances of x, y
/// and yaw only, and nav2 refuses negative off-diagonal elements).
pub fn diagonal_only(cov: &Matrix6<f64>) -> Matrix6<f64> {
    Matrix6::from_diagonal(&cov.diagonal())
}

/// A covariance as ROS's row-major `float64[36]`.
pub fn to_rows(cov: &Matrix6<f64>) -> [[f64; 6]; 6] {
    let mut out = [[0.0; 6]; 6];
    for (i, row) in out.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = cov[(i, j)];
        }
    }
    out
}

/// A row-major 36-value covariance (the service's `pose_covariance`) as a matrix; None unless
/// there are exactly 36 values.
pub fn from_rows(values: &[f64]) -> Option<Matrix6<f64>> {
    (values.len() == 36).then(|| Matrix6::from_row_slice(values))
}

/// A transform from position and quaternion (x, y, z, w order as ROS writes them); None for a
/// non-finite value or a quaternion far from unit length (normalised otherwise).
pub fn transform(t: [f64; 3], q: [f64; 4]) -> Option<Transform> {
    if t.iter().chain(q.iter()).any(|v| !v.is_finite()) {
        return None;
    }
    let quat = Quaternion::new(q[3], q[0], q[1], q[2]);
    let n = quat.norm();
    if (n - 1.0).abs() > 1e-3 {
        return None;
    }
    Some(Isometry3::from_parts(
        Translation3::new(t[0], t[1], t[2]),
        UnitQuaternion::from_quaternion(quat),
    ))
}

/// A transform from a row-major 4x4 matrix (the map's `camera_to_pose`); None unless it is a
/// finite rigid transform.
pub fn from_matrix(m: &[f64]) -> Option<Transform> {
    if m.len() != 16 || m.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let r = Matrix3::new(m[0], m[1], m[2], m[4], m[5], m[6], m[8], m[9], m[10]);
    if ((r.transpose() * r) - Matrix3::identity()).abs().max() > 1e-6 || r.determinant() < 0.0 {
        return None;
    }
    let rotation = UnitQuaternion::from_matrix(&r);
    Some(Isometry3::from_parts(
        Translation3::new(m[3], m[7], m[11]),
        rotation,
    ))
}

/// Parses `"x y z qx qy qz qw"` (the order of tf2's `static_transform_publisher`).
pub fn parse_transform(s: &str) -> Result<Transform, String> {
    let v: Vec<f64> = s
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|p| !p.is_empty())
        .map(|p| p.parse::<f64>().map_err(|e| format!("{p:?}: {e}")))
        .collect::<Result<_, _>>()?;
    if v.len() != 7 {
        return Err(format!(
            "expected 7 numbers \"x y z qx qy qz qw\", got {}",
            v.len()
        ));
    }
    transform([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]])
        .ok_or_else(|| "not a finite transform with a unit quaternion".to_string())
}

/// Interpolates between two transforms (linear in position, slerp in rotation), `s` in [0, 1].
pub fn interpolate(a: &Transform, b: &Transform, s: f64) -> Transform {
    let t = a.translation.vector.lerp(&b.translation.vector, s);
    let r = a.rotation.slerp(&b.rotation, s);
    Isometry3::from_parts(Translation3::from(t), r)
}

/// The static transforms of `/tf_static` as a tree (child -> parent), looked up between any two
/// frames that share an ancestor.
#[derive(Debug, Default, Clone)]
pub struct StaticTree {
    parent: HashMap<String, (String, Transform)>,
}

impl StaticTree {
    /// Records `T_parent<-child` (a later message for the same child replaces it, as in tf2).
    pub fn insert(&mut self, parent: &str, child: &str, t: Transform) {
        self.parent
            .insert(child.to_string(), (parent.to_string(), t));
    }

    /// `T_root<-frame` for every ancestor on the way up, the frame itself first (identity).
    fn chain(&self, frame: &str) -> Vec<(String, Transform)> {
        let mut out = vec![(frame.to_string(), Transform::identity())];
        let mut current = frame.to_string();
        let mut acc = Transform::identity();
        while let Some((p, t)) = self.parent.get(&current) {
            // A loop in the tree (a publisher's mistake) ends the walk instead of spinning.
            if out.iter().any(|(f, _)| f == p) || out.len() > 64 {
                break;
            }
            acc = t * acc;
            out.push((p.clone(), acc));
            current = p.clone();
        }
        out
    }

    /// `T_target<-source`, through their nearest common ancestor.
    pub fn lookup(&self, target: &str, source: &str) -> Option<Transform> {
        let up_source = self.chain(source);
        let up_target = self.chain(target);
        for (frame, ancestor_source) in &up_source {
            if let Some((_, ancestor_target)) = up_target.iter().find(|(f, _)| f == frame) {
                return Some(ancestor_target.inverse() * ancestor_source);
            }
        }
        None
    }
}

/// A short history of one moving transform (e.g. `odom -> base_link` from `/tf`), looked up at a
/// stamp by interpolation, as tf2's buffer does for one edge.
#[derive(Debug, Clone)]
pub struct History {
    samples: BTreeMap<i64, Transform>,
    keep: usize,
}

impl History {
    /// A history of at most `keep` samples (the oldest dropped first).
    pub fn new(keep: usize) -> Self {
        History {
            samples: BTreeMap::new(),
            keep: keep.max(2),
        }
    }

    /// Adds the transform at `stamp_ns`.
    pub fn insert(&mut self, stamp_ns: i64, t: Transform) {
        self.samples.insert(stamp_ns, t);
        while self.samples.len() > self.keep {
            self.samples.pop_first();
        }
    }

    /// The transform at `stamp_ns`: interpolated between the samples around it, or the nearest
    /// sample when it lies outside them by at most `tolerance_ns`; None otherwise.
    pub fn at(&self, stamp_ns: i64, tolerance_ns: i64) -> Option<Transform> {
        let before = self.samples.range(..=stamp_ns).next_back();
        let after = self.samples.range(stamp_ns..).next();
        match (before, after) {
            (Some((&a, ta)), Some((&b, tb))) => {
                if a == b {
                    return Some(*ta);
                }
                let s = (stamp_ns - a) as f64 / (b - a) as f64;
                Some(interpolate(ta, tb, s))
            }
            (Some((&a, ta)), None) if stamp_ns - a <= tolerance_ns => Some(*ta),
            (None, Some((&b, tb))) if b - stamp_ns <= tolerance_ns => Some(*tb),
            _ => None,
        }
    }
}

/// Resolves a ROS name against the node's namespace and name: `/x` stays absolute, `~/x` is
/// `/<namespace>/<node>/x`, `x` is `/<namespace>/x`. Returns the absolute name.
pub fn resolve_name(name: &str, namespace: &str, node: &str) -> String {
    let ns = namespace.trim_matches('/');
    let join = |a: &str, b: &str| {
        let a = a.trim_matches('/');
        let b = b.trim_matches('/');
        match (a.is_empty(), b.is_empty()) {
            (true, _) => format!("/{b}"),
            (false, true) => format!("/{a}"),
            (false, false) => format!("/{a}/{b}"),
        }
    };
    if let Some(rest) = name.strip_prefix("~/") {
        join(&join(ns, node), rest)
    } else if name.starts_with('/') {
        join("", name)
    } else {
        join(ns, name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    fn vector(p: [f64; 3]) -> Vector3<f64> {
        Vector3::new(p[0], p[1], p[2])
    }

    fn rot(axis: [f64; 3], angle: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(vector(axis)), angle)
    }

    fn iso(t: [f64; 3], axis: [f64; 3], angle: f64) -> Transform {
        Isometry3::from_parts(Translation3::new(t[0], t[1], t[2]), rot(axis, angle))
    }

    /// The (position, world rotation vector) difference of two poses, as the covariance's axes.
    fn delta(a: &Transform, b: &Transform) -> nalgebra::Vector6<f64> {
        let dt = a.translation.vector - b.translation.vector;
        let dr = (a.rotation * b.rotation.inverse()).scaled_axis();
        nalgebra::Vector6::new(dt.x, dt.y, dt.z, dr.x, dr.y, dr.z)
    }

    fn perturb(p: &Transform, e: &nalgebra::Vector6<f64>) -> Transform {
        let r = UnitQuaternion::from_scaled_axis(Vector3::new(e[3], e[4], e[5])) * p.rotation;
        let t = p.translation.vector + Vector3::new(e[0], e[1], e[2]);
        Isometry3::from_parts(Translation3::from(t), r)
    }

    #[test]
    fn change_frames_carries_the_covariance_like_finite_differences() {
        let pose = iso([0.3, -1.2, 0.8], [0.2, 1.0, -0.4], 0.9);
        let left = iso([5.0, 1.0, -2.0], [1.0, 0.1, 0.3], -1.3);
        let right = iso([0.1, 0.25, -0.6], [0.0, 0.3, 1.0], 2.1);
        let out = left * pose * right;
        // The Jacobian column by column from central differences of the composed pose.
        let h = 1e-6;
        let mut j = Matrix6::<f64>::zeros();
        for k in 0..6 {
            let mut e = nalgebra::Vector6::zeros();
            e[k] = h;
            let plus = left * perturb(&pose, &e) * right;
            let minus = left * perturb(&pose, &-e) * right;
            let col = (delta(&plus, &out) - delta(&minus, &out)) / (2.0 * h);
            j.set_column(k, &col);
        }
        let a = nalgebra::Matrix6::<f64>::from_fn(|i, k| ((i * 7 + k * 3) % 5) as f64 * 0.01);
        let cov = a * a.transpose() + Matrix6::identity() * 1e-4;
        let got = change_frames(&PoseCov { pose, cov }, &left, &right);
        let want = j * cov * j.transpose();
        assert!((got.cov - want).abs().max() < 1e-8, "{}", got.cov - want);
        assert!(
            (got.pose.to_homogeneous() - out.to_homogeneous())
                .abs()
                .max()
                < 1e-12
        );
    }

    #[test]
    fn identity_changes_keep_the_covariance() {
        let pose = iso([1.0, 2.0, 3.0], [0.0, 0.0, 1.0], 0.5);
        let cov = Matrix6::from_diagonal(&nalgebra::Vector6::new(1.0, 2.0, 3.0, 4.0, 5.0, 6.0));
        let id = Transform::identity();
        let got = change_frames(&PoseCov { pose, cov }, &id, &id);
        assert_eq!(got.cov, cov);
    }

    #[test]
    fn nav2_safe_has_no_negative_element_and_dominates() {
        let a = Matrix6::<f64>::from_fn(|i, k| (((i * 5 + k * 11) % 7) as f64 - 3.0) * 0.02);
        let cov = a * a.transpose();
        assert!(
            cov.iter().any(|v| *v < 0.0),
            "the case must have negative entries"
        );
        let safe = nav2_safe(&cov).unwrap();
        assert!(safe.iter().all(|v| (0.0..=NAV2_MAX_COVARIANCE).contains(v)));
        assert_eq!(safe, safe.transpose());
        // safe - cov is positive semi-definite: the ellipsoid only grows.
        let diff = (safe - cov).symmetric_eigenvalues();
        assert!(diff.iter().all(|l| *l > -1e-12), "{diff}");
        // Positive entries are kept.
        for i in 0..6 {
            for k in 0..6 {
                if i != k && cov[(i, k)] >= 0.0 {
                    assert_eq!(safe[(i, k)], cov[(i, k)]);
                }
            }
        }
        let mut bad = cov;
        bad[(2, 3)] = f64::NAN;
        assert!(nav2_safe(&bad).is_none());
    }

    #[test]
    fn transforms_parse_and_refuse() {
        let t = parse_transform("1 2 3 0 0 0 1").unwrap();
        assert_eq!(t.translation.vector, Vector3::new(1.0, 2.0, 3.0));
        assert!(parse_transform("1 2 3").is_err());
        assert!(parse_transform("1 2 3 0 0 0 2").is_err());
        assert!(parse_transform("1 2 x 0 0 0 1").is_err());
        let m = iso([0.5, -0.1, 0.2], [1.0, 2.0, 3.0], 0.7).to_homogeneous();
        let rows: Vec<f64> = (0..16).map(|i| m[(i / 4, i % 4)]).collect();
        let back = from_matrix(&rows).unwrap().to_homogeneous();
        assert!((back - m).abs().max() < 1e-12);
        let mut scaled = rows.clone();
        scaled[0] *= 2.0;
        assert!(from_matrix(&scaled).is_none());
    }

    #[test]
    fn static_tree_composes_through_a_common_ancestor() {
        let mut tree = StaticTree::default();
        let base_link = iso([0.2, 0.0, 0.5], [0.0, 0.0, 1.0], 0.1);
        let link_optical = iso([0.0, 0.0, 0.0], [1.0, -1.0, 1.0], 2.0943951023931957);
        let base_lidar = iso([0.0, 0.1, 0.9], [0.0, 1.0, 0.0], 0.3);
        tree.insert("base_link", "camera_link", base_link);
        tree.insert("camera_link", "camera_optical", link_optical);
        tree.insert("base_link", "lidar", base_lidar);
        let got = tree.lookup("base_link", "camera_optical").unwrap();
        let want = base_link * link_optical;
        assert!((got.to_homogeneous() - want.to_homogeneous()).abs().max() < 1e-12);
        let back = tree.lookup("camera_optical", "base_link").unwrap();
        assert!(
            (back.to_homogeneous() - want.inverse().to_homogeneous())
                .abs()
                .max()
                < 1e-12
        );
        let across = tree.lookup("lidar", "camera_optical").unwrap();
        let want = base_lidar.inverse() * base_link * link_optical;
        assert!(
            (across.to_homogeneous() - want.to_homogeneous())
                .abs()
                .max()
                < 1e-12
        );
        assert!(tree.lookup("base_link", "elsewhere").is_none());
        // A loop ends the walk.
        tree.insert("camera_optical", "base_link", base_link);
        let _ = tree.lookup("base_link", "nowhere");
    }

    #[test]
    fn history_interpolates_and_bounds() {
        let mut h = History::new(3);
        h.insert(1_000, iso([0.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.0));
        h.insert(2_000, iso([1.0, 0.0, 0.0], [0.0, 0.0, 1.0], 0.4));
        let mid = h.at(1_500, 0).unwrap();
        assert!((mid.translation.x - 0.5).abs() < 1e-12);
        assert!((mid.rotation.angle() - 0.2).abs() < 1e-12);
        assert!(h.at(2_100, 50).is_none());
        assert!(h.at(2_040, 50).is_some());
        assert!(h.at(900, 50).is_none());
        h.insert(3_000, Transform::identity());
        h.insert(4_000, Transform::identity());
        assert!(h.at(1_000, 0).is_none(), "the oldest sample was dropped");
    }

    #[test]
    fn names_resolve_like_ros() {
        assert_eq!(resolve_name("image", "/", "posegnn"), "/image");
        assert_eq!(resolve_name("image", "/robot1", "posegnn"), "/robot1/image");
        assert_eq!(resolve_name("~/pose", "/", "posegnn"), "/posegnn/pose");
        assert_eq!(
            resolve_name("~/pose", "/r1/", "posegnn"),
            "/r1/posegnn/pose"
        );
        assert_eq!(
            resolve_name("/initialpose", "/r1", "posegnn"),
            "/initialpose"
        );
        assert_eq!(
            resolve_name("image/compressed", "", "n"),
            "/image/compressed"
        );
    }

    #[test]
    fn stamps_round_trip() {
        let t = crate::ros2::msg::Time {
            sec: 1000,
            nanosec: 250_000_000,
        };
        assert_eq!(crate::ros2::msg::Time::from_nanos(t.nanos()), t);
    }
}
