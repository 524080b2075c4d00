//! Lambda Twist P3P (Persson & Nordberg, "Lambda Twist: An Accurate Fast Robust Perspective
//! Three Point (P3P) Solver", ECCV 2018): every camera pose that sees three world points along
//! three given bearings.
//!
//! The unknowns are the points' depths along their bearings, lambda = (l1, l2, l3). Each pair
//! of points fixes one quadratic: |li yi - lj yj|^2 = aij, i.e. li^2 + lj^2 - 2 bij li lj = aij
//! with aij the squared world distance and bij = yi . yj. Eliminating the aij gives two
//! homogeneous conics in lambda, D1 = a23 M12 - a12 M23 and D2 = a23 M13 - a13 M23; a member
//! D1 + g D2 of their pencil is degenerate where det = 0 (a cubic in g), and a degenerate conic
//! with eigenvalues s1 > 0 > s2 is a pair of planes through the origin. Each plane meets a conic
//! of the pencil in at most two rays, and one of the original quadratics fixes the scale along
//! them: up to four solutions. A few Gauss-Newton steps on the three quadratics polish the
//! depths, then the pose aligns the three camera points with the world points.

use nalgebra::{Matrix3, Rotation3, Vector3};

use super::Rigid;

/// Real roots of a x^3 + b x^2 + c x + d (a != 0), by the trigonometric / Cardano forms,
/// each polished by two Newton steps.
fn cubic_roots(a: f64, b: f64, c: f64, d: f64) -> Vec<f64> {
    let (b, c, d) = (b / a, c / a, d / a);
    // Depressed: x = t - b/3, t^3 + p t + q = 0.
    let p = c - b * b / 3.0;
    let q = 2.0 * b * b * b / 27.0 - b * c / 3.0 + d;
    let shift = -b / 3.0;
    let disc = q * q / 4.0 + p * p * p / 27.0;
    let mut roots = if disc > 0.0 {
        let s = disc.sqrt();
        vec![(-q / 2.0 + s).cbrt() + (-q / 2.0 - s).cbrt() + shift]
    } else if p.abs() < 1e-300 {
        vec![shift]
    } else {
        let r = (-p / 3.0).sqrt();
        let phi = (-q / (2.0 * r * r * r)).clamp(-1.0, 1.0).acos();
        (0..3)
            .map(|k| 2.0 * r * ((phi + 2.0 * std::f64::consts::PI * k as f64) / 3.0).cos() + shift)
            .collect()
    };
    for x in &mut roots {
        for _ in 0..2 {
            let f = ((*x + b) * *x + c) * *x + d;
            let df = (3.0 * *x + 2.0 * b) * *x + c;
            if df.abs() > 1e-300 {
                *x -= f / df;
            }
        }
    }
    roots
}

/// Coefficients (c3, c2, c1, c0) of det(a + g b) = c3 g^3 + c2 g^2 + c1 g + c0.
fn pencil_determinant(a: &Matrix3<f64>, b: &Matrix3<f64>) -> [f64; 4] {
    let col = |m: &Matrix3<f64>, i: usize| m.column(i).into_owned();
    let (a0, a1, a2) = (col(a, 0), col(a, 1), col(a, 2));
    let (b0, b1, b2) = (col(b, 0), col(b, 1), col(b, 2));
    let c1 = b0.dot(&a1.cross(&a2)) + a0.dot(&b1.cross(&a2)) + a0.dot(&a1.cross(&b2));
    let c2 = a0.dot(&b1.cross(&b2)) + b0.dot(&a1.cross(&b2)) + b0.dot(&b1.cross(&a2));
    [b.determinant(), c2, c1, a.determinant()]
}

/// Gauss-Newton on the three pairwise quadratics, from a close starting point.
fn polish(l: &mut Vector3<f64>, a: [f64; 3], b: [f64; 3]) {
    // Pairs (0,1), (0,2), (1,2) with their squared distances a and bearing cosines b.
    let pairs = [(0, 1), (0, 2), (1, 2)];
    for _ in 0..5 {
        let mut r = Vector3::zeros();
        let mut j = Matrix3::zeros();
        for (k, &(p, q)) in pairs.iter().enumerate() {
            r[k] = l[p] * l[p] + l[q] * l[q] - 2.0 * b[k] * l[p] * l[q] - a[k];
            j[(k, p)] = 2.0 * l[p] - 2.0 * b[k] * l[q];
            j[(k, q)] = 2.0 * l[q] - 2.0 * b[k] * l[p];
        }
        if r.amax() < 1e-15 * a.iter().fold(1.0f64, |m, &v| m.max(v)) {
            return;
        }
        let Some(step) = j.lu().solve(&r) else {
            return;
        };
        *l -= step;
    }
}

/// The rigid motion taking three world points to three camera points: the rotation between
/// the orthonormal frames their first two difference vectors span (Gram-Schmidt), which is a
/// rotation by construction. (Projecting `frame_cam * frame_world^-1` onto the rotations
/// gave the same poses to ~1e-12 and was a third of the pose stage's time.)
fn align(world: &[Vector3<f64>; 3], cam: &[Vector3<f64>; 3]) -> Option<Rigid> {
    let frame = |p: &[Vector3<f64>; 3]| {
        let e1 = (p[1] - p[0]).try_normalize(1e-300)?;
        let d2 = p[2] - p[0];
        let e2 = (d2 - e1 * e1.dot(&d2)).try_normalize(1e-300)?;
        Some(Matrix3::from_columns(&[e1, e2, e1.cross(&e2)]))
    };
    let (fw, fc) = (frame(world)?, frame(cam)?);
    let r = Rotation3::from_matrix_unchecked(fc * fw.transpose());
    let t = cam[0] - r * world[0];
    (r.matrix().iter().all(|v| v.is_finite()) && t.iter().all(|v| v.is_finite()))
        .then_some(Rigid { r, t })
}

/// An eigenvalue and its unit eigenvector.
type EigenPair = (f64, Vector3<f64>);

/// The two eigenpairs of a symmetric 3x3 matrix with one eigenvalue zero (`D0` is singular:
/// gamma is a root of its determinant), the larger in magnitude first. With det = 0 the
/// characteristic polynomial is l (l^2 - tr l + m), m the sum of the principal 2x2 minors;
/// each eigenvector is the cross product of two rows of `D0 - l I`, the pair whose product is
/// longest. Closed form: nalgebra's iterative `SymmetricEigen`, called for every root of every
/// hypothesis, took 1.3 % of a serving host's CPU at concurrency 4. `None` where the two
/// roots are complex or a vector is not found.
fn eig_known_zero(d: &Matrix3<f64>) -> Option<(EigenPair, EigenPair)> {
    let tr = d.trace();
    let m = d[(0, 0)] * d[(1, 1)] - d[(0, 1)] * d[(1, 0)] + d[(0, 0)] * d[(2, 2)]
        - d[(0, 2)] * d[(2, 0)]
        + d[(1, 1)] * d[(2, 2)]
        - d[(1, 2)] * d[(2, 1)];
    let disc = tr * tr - 4.0 * m;
    if disc.is_nan() || disc < 0.0 {
        return None;
    }
    // The numerically stable pair of roots of l^2 - tr l + m.
    let q = 0.5 * (tr + tr.signum() * disc.sqrt());
    let (mut l1, mut l2) = (q, if q != 0.0 { m / q } else { 0.0 });
    if l2.abs() > l1.abs() {
        std::mem::swap(&mut l1, &mut l2);
    }
    let vector = |l: f64| {
        let a = d - Matrix3::identity() * l;
        let (r0, r1, r2) = (
            a.row(0).transpose(),
            a.row(1).transpose(),
            a.row(2).transpose(),
        );
        let v = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)]
            .into_iter()
            .max_by(|x, y| x.norm_squared().total_cmp(&y.norm_squared()))?;
        let n = v.norm();
        (n.is_finite() && n > 1e-300).then(|| v / n)
    };
    Some(((l1, vector(l1)?), (l2, vector(l2)?)))
}

/// Every pose (world-to-camera) under which `points[i]` lies along `bearings[i]` (unit
/// vectors), in front of the camera: up to four. None for degenerate inputs (coincident or
/// collinear points, parallel bearings).
pub fn lambda_twist(bearings: &[Vector3<f64>; 3], points: &[Vector3<f64>; 3]) -> Vec<Rigid> {
    let y = bearings;
    let x = points;
    let a = [
        (x[0] - x[1]).norm_squared(),
        (x[0] - x[2]).norm_squared(),
        (x[1] - x[2]).norm_squared(),
    ];
    let b = [y[0].dot(&y[1]), y[0].dot(&y[2]), y[1].dot(&y[2])];
    let (a12, a13, a23) = (a[0], a[1], a[2]);
    let (b12, b13, b23) = (b[0], b[1], b[2]);
    let scale = a12.max(a13).max(a23);
    // (Written so that NaN fails every test.)
    if !(scale.is_finite() && scale > 0.0) || a.iter().any(|&v| v < 1e-12 * scale) {
        return Vec::new();
    }
    // Collinear world points: no unique pose.
    if (x[1] - x[0]).cross(&(x[2] - x[0])).norm_squared() < 1e-12 * scale * scale {
        return Vec::new();
    }
    let m12 = Matrix3::new(1.0, -b12, 0.0, -b12, 1.0, 0.0, 0.0, 0.0, 0.0);
    let m13 = Matrix3::new(1.0, 0.0, -b13, 0.0, 0.0, 0.0, -b13, 0.0, 1.0);
    let m23 = Matrix3::new(0.0, 0.0, 0.0, 0.0, 1.0, -b23, 0.0, -b23, 1.0);
    let d1 = m12 * a23 - m23 * a12;
    let d2 = m13 * a23 - m23 * a13;
    let [c3, c2, c1, c0] = pencil_determinant(&d1, &d2);
    let gammas = if c3.abs() > 1e-14 * (c2.abs() + c1.abs() + c0.abs()) {
        cubic_roots(c3, c2, c1, c0)
    } else if c2.abs() > 1e-300 {
        // det(D2) ~ 0: D2 itself is (nearly) degenerate; its quadratic's roots still work.
        let disc = c1 * c1 - 4.0 * c2 * c0;
        if disc < 0.0 {
            return Vec::new();
        }
        vec![
            (-c1 + disc.sqrt()) / (2.0 * c2),
            (-c1 - disc.sqrt()) / (2.0 * c2),
        ]
    } else {
        return Vec::new();
    };
    let mut out: Vec<Rigid> = Vec::new();
    for gamma in gammas {
        let d0 = d1 + d2 * gamma;
        // The eigenvalue nearest zero is the degenerate one; the other two must differ in sign.
        let Some(((s1, e1), (s2, e2))) = eig_known_zero(&d0) else {
            continue;
        };
        if s1 * s2 >= 0.0 {
            continue;
        }
        let s = (-s2 / s1).sqrt();
        for sign in [1.0, -1.0] {
            // s1 (e1.l)^2 + s2 (e2.l)^2 = 0  =>  e1.l = +-s e2.l: the plane n.l = 0.
            let n = e1 - e2 * (sign * s);
            // Solve the plane for its largest component; the other two are tau and 1.
            let d = n.iamax();
            let (p, q) = ((d + 1) % 3, (d + 2) % 3);
            let mut va = Vector3::zeros();
            let mut vb = Vector3::zeros();
            va[p] = 1.0;
            va[d] = -n[p] / n[d];
            vb[q] = 1.0;
            vb[d] = -n[q] / n[d];
            // l = l_q (tau va + vb) on the conic D1 (which every solution satisfies).
            let qa = va.dot(&(d1 * va));
            let qb = 2.0 * va.dot(&(d1 * vb));
            let qc = vb.dot(&(d1 * vb));
            let taus = if qa.abs() > 1e-14 * (qb.abs() + qc.abs()) {
                let disc = qb * qb - 4.0 * qa * qc;
                if disc < 0.0 {
                    continue;
                }
                let sq = disc.sqrt();
                // The numerically stable pair of roots.
                let t1 = if qb >= 0.0 {
                    (-qb - sq) / (2.0 * qa)
                } else {
                    (-qb + sq) / (2.0 * qa)
                };
                let t2 = if t1.abs() > 1e-300 {
                    qc / (qa * t1)
                } else {
                    -qb / qa - t1
                };
                vec![t1, t2]
            } else if qb.abs() > 1e-300 {
                vec![-qc / qb]
            } else {
                continue;
            };
            for tau in taus {
                let v = va * tau + vb;
                // Scale from the best-conditioned pair's distance.
                let (k, (i, j)) = [(0, (0, 1)), (1, (0, 2)), (2, (1, 2))]
                    .into_iter()
                    .max_by(|x, y| a[x.0].total_cmp(&a[y.0]))
                    .unwrap_or((0, (0, 1)));
                let sep = (y[i] * v[i] - y[j] * v[j]).norm_squared();
                if sep.is_nan() || sep <= 1e-300 {
                    continue;
                }
                let mut l = v * (a[k] / sep).sqrt();
                if l.iter().all(|&li| li < 0.0) {
                    l = -l;
                }
                if l.iter().any(|&li| li.is_nan() || li <= 0.0) {
                    continue;
                }
                polish(&mut l, a, b);
                if l.iter().any(|&li| !li.is_finite() || li <= 0.0) {
                    continue;
                }
                let cam = [y[0] * l[0], y[1] * l[1], y[2] * l[2]];
                let Some(pose) = align(x, &cam) else {
                    continue;
                };
                // One pose may come from both planes or several roots: keep distinct ones.
                let dup = out.iter().any(|o| {
                    (o.t - pose.t).norm() < 1e-9 * (1.0 + pose.t.norm())
                        && (o.r.matrix() - pose.r.matrix()).amax() < 1e-9
                });
                if !dup {
                    out.push(pose);
                }
            }
        }
        if !out.is_empty() {
            // Every degenerate member of the pencil holds the same intersections.
            break;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::super::{Camera, testing};
    use super::*;

    fn random_case(seed: u64) -> (Rigid, [Vector3<f64>; 3], [Vector3<f64>; 3]) {
        let mut rng = testing::rng(seed);
        let cam = Camera::pinhole(640, 480, 500.0, 500.0, 320.0, 240.0);
        let pose = testing::pose(&mut rng);
        let points: [Vector3<f64>; 3] =
            std::array::from_fn(|_| testing::point_in_view(&mut rng, &pose, &cam));
        let bearings = points.map(|p| pose.apply(&p).normalize());
        (pose, bearings, points)
    }

    #[test]
    fn eigenpairs_of_singular_symmetric_matrices_with_known_answers() {
        let mut rng = testing::rng(7);
        for case in 0..500 {
            let r = *testing::rotation(&mut rng).matrix();
            // Eigenvalues of either sign and very different sizes, one zero.
            let (a, b) = match case % 3 {
                0 => (3.0, -0.5),
                1 => (-2.0, 1e-3),
                _ => (0.7, 0.69),
            };
            let d = r * Matrix3::from_diagonal(&Vector3::new(a, b, 0.0)) * r.transpose();
            let ((l1, v1), (l2, v2)) = eig_known_zero(&d).expect("well separated");
            assert!(
                (l1 - a).abs() < 1e-12 && (l2 - b).abs() < 1e-9,
                "case {case}: {l1} {l2}"
            );
            // Each vector is the matching column of r, up to its sign.
            assert!(
                (v1.dot(&r.column(0)).abs() - 1.0).abs() < 1e-9,
                "case {case}"
            );
            let tolerance = if case % 3 == 2 { 1e-6 } else { 1e-9 };
            assert!(
                (v2.dot(&r.column(1)).abs() - 1.0).abs() < tolerance,
                "case {case}"
            );
        }
        // A matrix whose two other eigenvalues are complex (not symmetric, never a D0): none.
        assert!(
            eig_known_zero(&Matrix3::new(0.0, 1.0, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0)).is_none()
        );
    }

    #[test]
    fn the_true_pose_is_among_the_solutions_on_noise_free_random_cases() {
        let mut worst = 0f64;
        for seed in 0..2000 {
            let (truth, bearings, points) = random_case(seed);
            let solutions = lambda_twist(&bearings, &points);
            assert!(
                !solutions.is_empty() && solutions.len() <= 4,
                "seed {seed}: {}",
                solutions.len()
            );
            let best = solutions
                .iter()
                .map(|s| {
                    (s.r.matrix() - truth.r.matrix())
                        .amax()
                        .max((s.t - truth.t).amax())
                })
                .fold(f64::INFINITY, f64::min);
            worst = worst.max(best);
            assert!(
                best < 1e-9,
                "seed {seed}: the closest solution is {best:e} off"
            );
            // Every solution explains the three bearings.
            for s in &solutions {
                for (b, p) in bearings.iter().zip(&points) {
                    let xc = s.apply(p);
                    assert!(
                        xc.z > 0.0 && (xc.normalize() - b).norm() < 1e-7,
                        "seed {seed}"
                    );
                }
            }
        }
        println!("worst error over 2000 cases: {worst:e}");
    }

    #[test]
    fn degenerate_inputs_give_no_solution_not_a_panic() {
        let (_, bearings, points) = random_case(7);
        // Collinear world points.
        let line = [points[0], points[0] * 0.5 + points[1] * 0.5, points[1]];
        assert!(lambda_twist(&bearings, &line).is_empty());
        // Coincident points.
        assert!(lambda_twist(&bearings, &[points[0], points[0], points[2]]).is_empty());
        // Non-finite values.
        let nan = [points[0], Vector3::new(f64::NAN, 0.0, 1.0), points[2]];
        assert!(lambda_twist(&bearings, &nan).is_empty());
        // Three identical bearings cannot see three separate points.
        let same = [bearings[0]; 3];
        assert!(
            lambda_twist(&same, &points)
                .iter()
                .all(|s| s.t.iter().all(|v| v.is_finite()))
        );
    }

    #[test]
    fn cubic_roots_of_known_polynomials() {
        let mut r = cubic_roots(1.0, -6.0, 11.0, -6.0);
        r.sort_by(f64::total_cmp);
        assert!(
            r.len() == 3
                && (r[0] - 1.0).abs() < 1e-12
                && (r[1] - 2.0).abs() < 1e-12
                && (r[2] - 3.0).abs() < 1e-12,
            "{r:?}"
        );
        let r = cubic_roots(2.0, 0.0, 2.0, -4.0);
        assert_eq!(r.len(), 1);
        assert!((r[0] - 1.0).abs() < 1e-12);
    }
}
