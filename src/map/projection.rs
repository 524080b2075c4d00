//! Matching by projection (the relocalization step of ORB-SLAM, hloc's covisibility search):
//! with a pose already estimated, each 3-D point of a chosen map image is projected into the
//! query, and matched to the query keypoint within a few pixels of it whose descriptor is most
//! similar. The search shrinks from every keypoint pair to a handful per point, and it finds
//! the correspondences a global nearest-neighbour match misses when the views differ.

use nalgebra::Vector3;

use super::points::ImagePoints;
use crate::geometry::{Camera, Correspondence, Rigid};
use crate::local::{LocalFeatures, XFeat};

/// The query's keypoints bucketed by pixel, for radius look-ups.
#[derive(Debug, Clone)]
pub struct KeypointGrid {
    cell: f32,
    cols: usize,
    rows: usize,
    /// Cell c's keypoints are `items[starts[c]..starts[c + 1]]`.
    starts: Vec<u32>,
    items: Vec<u32>,
    keypoints: Vec<[f32; 2]>,
}

impl KeypointGrid {
    /// Buckets `keypoints` of an image of `size` (width, height) into cells of `cell` pixels.
    pub fn new(keypoints: &[[f32; 2]], size: (u32, u32), cell: f32) -> Self {
        let cell = cell.max(1.0);
        let cols = ((size.0 as f32 / cell).ceil() as usize).max(1);
        let rows = ((size.1 as f32 / cell).ceil() as usize).max(1);
        let bucket = |k: &[f32; 2]| {
            let c = ((k[0] / cell).floor().max(0.0) as usize).min(cols - 1);
            let r = ((k[1] / cell).floor().max(0.0) as usize).min(rows - 1);
            r * cols + c
        };
        let mut starts = vec![0u32; cols * rows + 1];
        for k in keypoints {
            starts[bucket(k) + 1] += 1;
        }
        for i in 1..starts.len() {
            starts[i] += starts[i - 1];
        }
        let mut fill = starts.clone();
        let mut items = vec![0u32; keypoints.len()];
        for (i, k) in keypoints.iter().enumerate() {
            let b = bucket(k);
            items[fill[b] as usize] = i as u32;
            fill[b] += 1;
        }
        Self {
            cell,
            cols,
            rows,
            starts,
            items,
            keypoints: keypoints.to_vec(),
        }
    }

    /// Calls `f` with every keypoint within `radius` pixels of `px`.
    pub fn around(&self, px: [f64; 2], radius: f64, mut f: impl FnMut(usize)) {
        let (x, y, r) = (px[0] as f32, px[1] as f32, radius as f32);
        let span = |v: f32, n: usize| {
            let lo = ((v - r) / self.cell).floor().max(0.0) as usize;
            let hi = (((v + r) / self.cell).floor().max(0.0) as usize).min(n - 1);
            (lo.min(n - 1), hi)
        };
        let (c0, c1) = span(x, self.cols);
        let (r0, r1) = span(y, self.rows);
        for row in r0..=r1 {
            for col in c0..=c1 {
                let b = row * self.cols + col;
                for &i in &self.items[self.starts[b] as usize..self.starts[b + 1] as usize] {
                    let k = self.keypoints[i as usize];
                    let (dx, dy) = (k[0] - x, k[1] - y);
                    if dx * dx + dy * dy <= r * r {
                        f(i as usize);
                    }
                }
            }
        }
    }
}

/// How points are matched by projection.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProjectionOptions {
    /// Search radius around the projection, pixels of the query.
    pub radius_px: f64,
    /// The best keypoint's cosine similarity must reach this.
    pub min_similarity: f32,
}

/// The best map point found so far for each query keypoint.
#[derive(Debug, Clone)]
pub struct ProjectionMatches {
    best: Vec<Option<(f32, [f32; 3])>>,
}

impl ProjectionMatches {
    /// No match yet for any of `n` query keypoints.
    pub fn new(n: usize) -> Self {
        Self {
            best: vec![None; n],
        }
    }

    /// Projects `image`'s points into the query seen from `camera_pose` (world-to-camera) and
    /// keeps, per query keypoint, the most similar point projected within the radius. Returns
    /// the image's points that found a keypoint.
    pub fn add_image(
        &mut self,
        query: &LocalFeatures,
        grid: &KeypointGrid,
        camera: &Camera,
        camera_pose: &Rigid,
        image: &ImagePoints<'_>,
        opts: ProjectionOptions,
    ) -> usize {
        let d = XFeat::DIM;
        let mut found = 0;
        for (j, p) in image.points.iter().enumerate() {
            let xw = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
            let Some(px) = camera.project(&camera_pose.apply(&xw)) else {
                continue;
            };
            if !camera.contains(px) {
                continue;
            }
            let desc = &image.descriptors[j * d..(j + 1) * d];
            let mut best: Option<(f32, usize)> = None;
            grid.around(px, opts.radius_px, |i| {
                let s = dot(query.descriptor(i), desc);
                if best.is_none_or(|(b, bi)| s > b || (s == b && i < bi)) {
                    best = Some((s, i));
                }
            });
            let Some((s, i)) = best.filter(|(s, _)| *s >= opts.min_similarity) else {
                continue;
            };
            found += 1;
            if self.best[i].is_none_or(|(b, _)| s > b) {
                self.best[i] = Some((s, *p));
            }
        }
        found
    }

    /// The correspondences: one per matched query keypoint, its bearing from `bearings`.
    pub fn correspondences(&self, bearings: &[Vector3<f64>]) -> Vec<Correspondence> {
        self.best
            .iter()
            .zip(bearings)
            .filter_map(|(b, bearing)| {
                let (_, p) = (*b)?;
                Some(Correspondence {
                    bearing: *bearing,
                    point: Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64),
                })
            })
            .collect()
    }
}

/// A descriptor dot product in eight running sums, added pairwise at the end: one sum in turn
/// is a chain of 64 dependent additions, which the compiler may not reorder (`posegnn-eval`'s
/// matching per query 9.0-9.2 -> 7.7-8.0 ms on Zen 3, the same answers). The same order on
/// every CPU, so replicas agree.
#[inline]
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    for (a, b) in a.chunks_exact(8).zip(b.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] += a[l] * b[l];
        }
    }
    let mut tail = 0f32;
    for (a, b) in a
        .chunks_exact(8)
        .remainder()
        .iter()
        .zip(b.chunks_exact(8).remainder())
    {
        tail += a * b;
    }
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7])) + tail
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::testing;

    #[test]
    fn the_dot_product_is_the_products_sum() {
        let mut rng = testing::rng(5);
        use rand::Rng;
        for len in [0, 3, 8, 64, 67] {
            let a: Vec<f32> = (0..len).map(|_| rng.random_range(-1.0..1.0)).collect();
            let b: Vec<f32> = (0..len).map(|_| rng.random_range(-1.0..1.0)).collect();
            let exact: f64 = a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum();
            let got = dot(&a, &b) as f64;
            assert!((got - exact).abs() <= 1e-5, "{len}: {got} against {exact}");
        }
    }

    #[test]
    fn the_grid_finds_exactly_the_keypoints_in_the_radius() {
        let mut rng = testing::rng(3);
        use rand::Rng;
        let kps: Vec<[f32; 2]> = (0..3000)
            .map(|_| [rng.random_range(0.0..640.0), rng.random_range(0.0..480.0)])
            .collect();
        let grid = KeypointGrid::new(&kps, (640, 480), 8.0);
        for _ in 0..200 {
            let q = [
                rng.random_range(-10.0..650.0),
                rng.random_range(-10.0..490.0),
            ];
            let r = rng.random_range(0.5..20.0);
            let mut got = Vec::new();
            grid.around(q, r, |i| got.push(i));
            got.sort();
            let want: Vec<usize> = (0..kps.len())
                .filter(|&i| {
                    let (dx, dy) = (kps[i][0] - q[0] as f32, kps[i][1] - q[1] as f32);
                    dx * dx + dy * dy <= (r * r) as f32
                })
                .collect();
            assert_eq!(got, want);
        }
    }

    #[test]
    fn points_project_onto_their_own_keypoints() {
        // A query that sees 300 points; its descriptors are random unit vectors and the map
        // image holds the same descriptors for the same points, shuffled, plus 100 points
        // whose descriptors match nothing. With the true pose every real point finds its
        // keypoint; the decoys find none above the similarity floor.
        use rand::Rng;
        let cam = Camera::pinhole(640, 480, 525.0, 525.0, 320.0, 240.0);
        let mut rng = testing::rng(8);
        let pose = testing::pose(&mut rng);
        let unit = |rng: &mut rand::rngs::StdRng| {
            let v: Vec<f32> = (0..64).map(|_| rng.random_range(-1.0..1.0)).collect();
            let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            v.into_iter().map(|x| x / n).collect::<Vec<f32>>()
        };
        // Points whose keypoints lie well inside the image (a projection on the border may fall
        // outside it).
        let mut world: Vec<Vector3<f64>> = Vec::new();
        while world.len() < 300 {
            let p = testing::point_in_view(&mut rng, &pose, &cam);
            let px = cam.project(&pose.apply(&p)).unwrap();
            if (5.0..635.0).contains(&px[0]) && (5.0..475.0).contains(&px[1]) {
                world.push(p);
            }
        }
        let mut query = LocalFeatures {
            image_size: (640, 480),
            ..LocalFeatures::default()
        };
        for p in &world {
            let px = cam.project(&pose.apply(p)).unwrap();
            query
                .keypoints
                .push([px[0] as f32 + 0.7, px[1] as f32 - 0.4]);
            query.scores.push(1.0);
            query.descriptors.extend(unit(&mut rng));
        }
        let mut points = Vec::new();
        let mut descriptors = Vec::new();
        let mut keypoints = Vec::new();
        for i in (0..300).rev() {
            let p = world[i];
            points.push([p.x as f32, p.y as f32, p.z as f32]);
            descriptors.extend_from_slice(query.descriptor(i));
            keypoints.push([0.0f32, 0.0]);
        }
        for _ in 0..100 {
            let p = testing::point_in_view(&mut rng, &pose, &cam);
            points.push([p.x as f32, p.y as f32, p.z as f32]);
            descriptors.extend(unit(&mut rng));
            keypoints.push([0.0, 0.0]);
        }
        let image = ImagePoints {
            keypoints: &keypoints,
            points: &points,
            descriptors: &descriptors,
        };
        let grid = KeypointGrid::new(&query.keypoints, (640, 480), 8.0);
        let mut m = ProjectionMatches::new(query.len());
        let opts = ProjectionOptions {
            radius_px: 4.0,
            min_similarity: 0.8,
        };
        let found = m.add_image(&query, &grid, &cam, &pose, &image, opts);
        assert_eq!(found, 300);
        let bearings: Vec<Vector3<f64>> = query
            .keypoints
            .iter()
            .map(|k| cam.bearing([k[0] as f64, k[1] as f64]))
            .collect();
        let corr = m.correspondences(&bearings);
        assert_eq!(corr.len(), 300);
        for (c, p) in corr.iter().zip(&world) {
            assert!((c.point - p).norm() < 1e-5);
        }
    }
}
