//! The map's views by where they were taken: a k-d tree over the training images' positions, so
//! that the images nearest an estimated pose (position, then viewing direction) are found
//! without a pass over every training pose; it stays cheap at 10^5 images.
//!
//! The distance is [`super::points::pose_distance`] (metres + degrees / 100): because it is
//! never below the positional distance, the k nearest by it are found exactly by widening a
//! positional radius until k views lie within that radius by the full distance.

use nalgebra::{UnitQuaternion, Vector3};

use super::points::pose_distance;
use crate::pose::Pose;

/// A static k-d tree over 3-D points: the points' indices reordered so each subtree is a
/// contiguous run split at its median on the axis of its depth.
#[derive(Debug, Clone)]
struct KdTree {
    points: Vec<[f64; 3]>,
    order: Vec<u32>,
}

impl KdTree {
    fn new(points: Vec<[f64; 3]>) -> Self {
        let mut order: Vec<u32> = (0..points.len() as u32).collect();
        build(&points, &mut order, 0);
        Self { points, order }
    }

    /// Every index within `radius` of `q` (Euclidean), appended to `out`.
    fn within(&self, q: [f64; 3], radius: f64, out: &mut Vec<usize>) {
        self.visit(&self.order, 0, q, radius, out);
    }

    fn visit(&self, run: &[u32], depth: usize, q: [f64; 3], radius: f64, out: &mut Vec<usize>) {
        if run.is_empty() {
            return;
        }
        let mid = run.len() / 2;
        let axis = depth % 3;
        let p = self.points[run[mid] as usize];
        let d2: f64 = (0..3).map(|i| (p[i] - q[i]) * (p[i] - q[i])).sum();
        if d2 <= radius * radius {
            out.push(run[mid] as usize);
        }
        let diff = q[axis] - p[axis];
        if diff <= radius {
            self.visit(&run[..mid], depth + 1, q, radius, out);
        }
        if diff >= -radius {
            self.visit(&run[mid + 1..], depth + 1, q, radius, out);
        }
    }
}

fn build(points: &[[f64; 3]], run: &mut [u32], depth: usize) {
    if run.len() <= 1 {
        return;
    }
    let axis = depth % 3;
    let mid = run.len() / 2;
    run.select_nth_unstable_by(mid, |&a, &b| {
        points[a as usize][axis].total_cmp(&points[b as usize][axis])
    });
    let (left, right) = run.split_at_mut(mid);
    build(points, left, depth + 1);
    build(points, &mut right[1..], depth + 1);
}

/// The training poses' positions in a tree, searchable by pose (the poses themselves stay
/// with the map and are passed to each search).
#[derive(Debug, Clone)]
pub struct ViewIndex {
    tree: KdTree,
}

/// One view found: its training index and its distance (metres + degrees / 100).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// Training image index.
    pub index: usize,
    /// [`pose_distance`] to the pose asked about.
    pub distance: f64,
}

impl ViewIndex {
    /// Indexes `poses` (training order).
    pub fn new(poses: &[Pose]) -> Self {
        Self {
            tree: KdTree::new(poses.iter().map(|p| p.position).collect()),
        }
    }

    /// Number of views.
    pub fn len(&self) -> usize {
        self.tree.points.len()
    }

    /// True without views.
    pub fn is_empty(&self) -> bool {
        self.tree.points.is_empty()
    }

    /// Among `poses` (the ones indexed, in the same order), the `k` views nearest `pose` by
    /// [`pose_distance`] whose viewing directions (the pose frame's `axis`, e.g. the camera's
    /// optical axis in that frame) are within `max_angle_deg` of the pose's own: a view looking
    /// elsewhere shares little of the query's frustum. Nearest first, ties by index.
    pub fn nearest(
        &self,
        poses: &[Pose],
        pose: &Pose,
        axis: Vector3<f64>,
        k: usize,
        max_angle_deg: f64,
    ) -> Vec<View> {
        if k == 0 || self.is_empty() {
            return Vec::new();
        }
        let direction = |p: &Pose| {
            let [w, x, y, z] = p.rotation;
            UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)) * axis
        };
        let own = direction(pose);
        let cos_max = max_angle_deg.to_radians().cos();
        let mut radius = 0.25;
        let mut found = Vec::new();
        loop {
            found.clear();
            self.tree.within(pose.position, radius, &mut found);
            let mut views: Vec<View> = found
                .iter()
                .filter(|&&i| {
                    let d = direction(&poses[i]);
                    d.dot(&own) >= cos_max * d.norm() * own.norm()
                })
                .map(|&i| View {
                    index: i,
                    distance: pose_distance(pose, &poses[i]),
                })
                .collect();
            views.sort_by(|a, b| {
                a.distance
                    .total_cmp(&b.distance)
                    .then(a.index.cmp(&b.index))
            });
            // Views beyond `radius` are at least that far by pose distance too.
            let settled = views.iter().filter(|v| v.distance <= radius).count();
            if settled >= k || found.len() == self.len() {
                views.truncate(k);
                return views;
            }
            radius *= 2.0;
        }
    }

    /// As [`Self::nearest`], but spread out: taken nearest first, a view is skipped when it
    /// lies within `min_spacing_m` (positions) of one already taken. Consecutive frames of a
    /// trajectory crowd the nearest few onto one stretch of it, all seeing the query from one
    /// side; spread views pull a pose from several sides. 0 gives `nearest`'s views.
    pub fn nearest_spaced(
        &self,
        poses: &[Pose],
        pose: &Pose,
        axis: Vector3<f64>,
        k: usize,
        max_angle_deg: f64,
        min_spacing_m: f64,
    ) -> Vec<View> {
        // NaN, like 0 or below, asks for no spacing.
        if min_spacing_m.is_nan() || min_spacing_m <= 0.0 {
            return self.nearest(poses, pose, axis, k, max_angle_deg);
        }
        // The greedy choice over a prefix of the nearest-first order equals the choice over
        // all of it once k are taken, so widen the prefix until they are (or it is all).
        let mut ask = k.saturating_mul(4);
        loop {
            let views = self.nearest(poses, pose, axis, ask, max_angle_deg);
            let mut taken: Vec<View> = Vec::with_capacity(k);
            for v in &views {
                let p = poses[v.index].position;
                let crowded = taken.iter().any(|t| {
                    let q = poses[t.index].position;
                    let d2: f64 = (0..3).map(|i| (p[i] - q[i]) * (p[i] - q[i])).sum();
                    d2 < min_spacing_m * min_spacing_m
                });
                if !crowded {
                    taken.push(*v);
                    if taken.len() == k {
                        return taken;
                    }
                }
            }
            if views.len() < ask || ask >= self.len() {
                return taken;
            }
            ask = ask.saturating_mul(2);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_nearest_views_equal_a_full_sort() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let poses: Vec<Pose> = (0..2000)
            .map(|_| {
                let q = [
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                ];
                let p = [
                    rng.random_range(-5.0..5.0),
                    rng.random_range(-5.0..5.0),
                    rng.random_range(-1.0..1.0),
                ];
                Pose::new(p, q).unwrap()
            })
            .collect();
        let index = ViewIndex::new(&poses);
        let axis = Vector3::z();
        for (q, query) in poses.iter().take(50).enumerate() {
            for max_angle in [180.0, 60.0] {
                let got = index.nearest(&poses, query, axis, 7, max_angle);
                let own = optical_axis(query);
                let mut all: Vec<(f64, usize)> = poses
                    .iter()
                    .enumerate()
                    .filter(|(_, p)| {
                        optical_axis(p).dot(&own) >= max_angle.to_radians().cos() - 1e-12
                    })
                    .map(|(i, p)| (pose_distance(query, p), i))
                    .collect();
                all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                let want: Vec<usize> = all.iter().take(7).map(|x| x.1).collect();
                let got: Vec<usize> = got.iter().map(|v| v.index).collect();
                assert_eq!(got, want, "query {q}, {max_angle} deg");
                assert_eq!(got[0], q, "a view is nearest itself");
            }
        }
    }

    #[test]
    fn spaced_views_equal_a_greedy_pass_over_a_full_sort() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(9);
        // A trajectory: consecutive frames 2 cm apart, so the nearest views crowd together.
        let poses: Vec<Pose> = (0..1500)
            .map(|i| {
                let t = i as f64 * 0.02;
                let q = [1.0, 0.0, rng.random_range(-0.2..0.2), 0.0];
                Pose::new([t.sin() * 3.0, t.cos() * 3.0, 0.001 * i as f64], q).unwrap()
            })
            .collect();
        let index = ViewIndex::new(&poses);
        for (q, query) in poses.iter().enumerate().step_by(37) {
            for spacing in [0.05, 0.2, 1.0] {
                let got = index.nearest_spaced(&poses, query, Vector3::z(), 5, 60.0, spacing);
                let own = optical_axis(query);
                let mut all: Vec<(f64, usize)> = poses
                    .iter()
                    .enumerate()
                    .filter(|(_, p)| optical_axis(p).dot(&own) >= 60f64.to_radians().cos() - 1e-12)
                    .map(|(i, p)| (pose_distance(query, p), i))
                    .collect();
                all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                let mut want: Vec<usize> = Vec::new();
                for &(_, i) in &all {
                    let far = want.iter().all(|&j| {
                        let (a, b) = (poses[i].position, poses[j].position);
                        (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>() >= spacing * spacing
                    });
                    if far && want.len() < 5 {
                        want.push(i);
                    }
                }
                let got: Vec<usize> = got.iter().map(|v| v.index).collect();
                assert_eq!(got, want, "query {q}, spacing {spacing}");
                assert_eq!(got.len(), 5);
                for (a, &i) in got.iter().enumerate() {
                    for &j in &got[..a] {
                        let (p, r) = (poses[i].position, poses[j].position);
                        let d = (0..3).map(|k| (p[k] - r[k]).powi(2)).sum::<f64>().sqrt();
                        assert!(d >= spacing, "{i} and {j} {d} m apart");
                    }
                }
            }
            let plain = index.nearest(&poses, query, Vector3::z(), 5, 60.0);
            assert_eq!(
                index.nearest_spaced(&poses, query, Vector3::z(), 5, 60.0, 0.0),
                plain
            );
        }
    }

    fn optical_axis(p: &Pose) -> Vector3<f64> {
        let [w, x, y, z] = p.rotation;
        UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(w, x, y, z)) * Vector3::z()
    }
}
