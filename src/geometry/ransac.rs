//! LO-RANSAC for the absolute pose: minimal samples of three correspondences through
//! [`p3p::lambda_twist`], scored by MSAC (each correspondence counts its squared pixel error, at
//! most the threshold's square), every new best hypothesis polished on its inliers by a short
//! [`refine::refine_pose`] (the "local optimisation" of Chum et al.), the number of iterations
//! adapted to the best inlier ratio so far for the asked confidence, and the winner refined
//! once more on its final inliers.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng, rngs::StdRng};

use super::refine::{self, RefineOptions};
use super::{Correspondence, GeometryError, Rigid, p3p};

/// How the estimate runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacOptions {
    /// A correspondence is an inlier when its reprojection error is below this, pixels.
    pub threshold_px: f64,
    /// Probability of having drawn at least one all-inlier sample when the loop stops.
    pub confidence: f64,
    /// Iterations at least (the adaptive count can end a clean case sooner than is safe).
    pub min_iterations: usize,
    /// Iterations at most.
    pub max_iterations: usize,
    /// Seed of the sampling: the same inputs give the same pose.
    pub seed: u64,
    /// The local optimisation's and the final refinement's settings.
    pub refine: RefineOptions,
    /// A pose to score before any sample (an earlier pass's estimate): when it is right, its
    /// inlier ratio sets the iteration count from the start.
    pub prior: Option<Rigid>,
}

impl Default for RansacOptions {
    fn default() -> Self {
        Self {
            threshold_px: 8.0,
            confidence: 0.9999,
            min_iterations: 50,
            max_iterations: 10_000,
            seed: 0,
            refine: RefineOptions {
                max_iterations: 25,
                loss_scale_px: 4.0,
            },
            prior: None,
        }
    }
}

/// A verified pose and its evidence.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    /// World-to-camera pose.
    pub pose: Rigid,
    /// Per correspondence, whether it is an inlier of `pose`.
    pub inliers: Vec<bool>,
    /// How many are.
    pub num_inliers: usize,
    /// RMS reprojection error over the inliers, pixels.
    pub rms_px: f64,
    /// Hypotheses drawn.
    pub iterations: usize,
}

/// MSAC score (lower is better) and inlier count of `pose`, abandoned as soon as the partial
/// score reaches `bound` (the best so far; infinite to score in full): every term is
/// non-negative, so such a hypothesis could only lose, and a returned score `>= bound` means
/// just that. A wrong pose stops after about as many correspondences as the best one has
/// outliers, instead of all of them.
fn score(
    pose: &Rigid,
    corr: &[Correspondence],
    focal: [f64; 2],
    t2: f64,
    bound: f64,
) -> (f64, usize) {
    let mut s = 0.0;
    let mut n = 0;
    // Checked once per chunk: the comparison per term would cost about what it saves.
    for chunk in corr.chunks(32) {
        for c in chunk {
            let e = refine::squared_error(pose, c, focal);
            if e < t2 {
                s += e;
                n += 1;
            } else {
                s += t2;
            }
        }
        if s >= bound {
            break;
        }
    }
    (s, n)
}

fn inliers_of(pose: &Rigid, corr: &[Correspondence], focal: [f64; 2], t2: f64) -> Vec<bool> {
    corr.iter()
        .map(|c| refine::squared_error(pose, c, focal) < t2)
        .collect()
}

fn select(corr: &[Correspondence], mask: &[bool]) -> Vec<Correspondence> {
    corr.iter()
        .zip(mask)
        .filter(|(_, m)| **m)
        .map(|(c, _)| *c)
        .collect()
}

/// Samples needed to see an all-inlier triple with probability `confidence` when a share
/// `ratio` of the correspondences are inliers.
fn needed(ratio: f64, confidence: f64) -> f64 {
    let p = ratio.powi(3);
    if p >= 1.0 - 1e-12 {
        return 0.0;
    }
    if p <= 1e-12 {
        return f64::INFINITY;
    }
    (1.0 - confidence).ln() / (1.0 - p).ln()
}

/// The P3P poses of one random minimal sample (three distinct correspondences).
fn sample(rng: &mut StdRng, corr: &[Correspondence]) -> Vec<Rigid> {
    let n = corr.len();
    let i = rng.random_range(0..n);
    let mut j = rng.random_range(0..n - 1);
    if j >= i {
        j += 1;
    }
    let mut k = rng.random_range(0..n - 2);
    for taken in [i.min(j), i.max(j)] {
        if k >= taken {
            k += 1;
        }
    }
    let bearings = [corr[i].bearing, corr[j].bearing, corr[k].bearing];
    let points = [corr[i].point, corr[j].point, corr[k].point];
    p3p::lambda_twist(&bearings, &points)
}

/// The pose of a camera (of focal lengths `focal`, pixels) that sees each correspondence's
/// point along its bearing, robust to outliers.
pub fn estimate_pose(
    corr: &[Correspondence],
    focal: [f64; 2],
    opts: &RansacOptions,
) -> Result<Estimate, GeometryError> {
    if corr.len() < 4 {
        return Err(GeometryError::TooFew {
            got: corr.len(),
            need: 4,
        });
    }
    let finite = |v: &Vector3<f64>| v.iter().all(|x| x.is_finite());
    if let Some(i) = corr
        .iter()
        .position(|c| !finite(&c.bearing) || !finite(&c.point))
    {
        return Err(GeometryError::BadInput(format!(
            "correspondence {i} has a non-finite value"
        )));
    }
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if !positive(opts.threshold_px) || !positive(focal[0]) || !positive(focal[1]) {
        return Err(GeometryError::BadInput(format!(
            "threshold {} px, focal {focal:?}",
            opts.threshold_px
        )));
    }
    let t2 = opts.threshold_px * opts.threshold_px;
    let n = corr.len();
    let mut rng = StdRng::seed_from_u64(opts.seed);
    let mut best: Option<(Rigid, f64, usize)> = None;
    let mut iterations = 0;
    let mut limit = opts.max_iterations as f64;
    let mut prior = opts.prior;
    while (iterations as f64) < limit.max(opts.min_iterations as f64)
        && iterations < opts.max_iterations
    {
        iterations += 1;
        let hypotheses = match prior.take() {
            Some(p) => vec![p],
            None => sample(&mut rng, corr),
        };
        for pose in hypotheses {
            let bound = best.as_ref().map_or(f64::INFINITY, |b| b.1);
            let (s, count) = score(&pose, corr, focal, t2, bound);
            if s >= bound || count < 4 {
                continue;
            }
            // Local optimisation: the new best, refined on its inliers, scored again.
            let mask = inliers_of(&pose, corr, focal, t2);
            let polished = refine::refine_pose(
                &pose,
                &select(corr, &mask),
                focal,
                RefineOptions {
                    max_iterations: opts.refine.max_iterations.min(10),
                    ..opts.refine
                },
            )
            .pose;
            let (ps, pcount) = score(&polished, corr, focal, t2, f64::INFINITY);
            let (pose, s, count) = if ps < s {
                (polished, ps, pcount)
            } else {
                (pose, s, count)
            };
            best = Some((pose, s, count));
            limit = needed(count as f64 / n as f64, opts.confidence);
        }
    }
    let Some((pose, _, _)) = best else {
        return Err(GeometryError::NoModel(n));
    };
    let mask = inliers_of(&pose, corr, focal, t2);
    let refined = refine::refine_pose(&pose, &select(corr, &mask), focal, opts.refine).pose;
    // The refined pose keeps its own inliers (usually the same set, a few more or fewer).
    let inliers = inliers_of(&refined, corr, focal, t2);
    let num_inliers = inliers.iter().filter(|&&m| m).count();
    let (pose, inliers, num_inliers) = if num_inliers >= 4 {
        (refined, inliers, num_inliers)
    } else {
        let count = mask.iter().filter(|&&m| m).count();
        (pose, mask, count)
    };
    let sq: f64 = corr
        .iter()
        .zip(&inliers)
        .filter(|(_, m)| **m)
        .map(|(c, _)| refine::squared_error(&pose, c, focal))
        .sum();
    Ok(Estimate {
        pose,
        rms_px: (sq / num_inliers.max(1) as f64).sqrt(),
        inliers,
        num_inliers,
        iterations,
    })
}

#[cfg(test)]
mod tests {
    use super::super::{Camera, testing};
    use super::*;

    /// A scene of `n` correspondences, a share `outliers` of them pointing at wrong 3-D points,
    /// the rest with uniform pixel noise of up to `noise_px`.
    fn scene(
        seed: u64,
        n: usize,
        outliers: f64,
        noise_px: f64,
    ) -> (Rigid, Vec<Correspondence>, Camera) {
        let mut rng = testing::rng(seed);
        let cam = Camera::pinhole(640, 480, 525.0, 525.0, 320.0, 240.0);
        let pose = testing::pose(&mut rng);
        let corr = (0..n)
            .map(|i| {
                let p = testing::point_in_view(&mut rng, &pose, &cam);
                let px = cam.project(&pose.apply(&p)).unwrap();
                let noisy = [
                    px[0] + rng.random_range(-noise_px..=noise_px),
                    px[1] + rng.random_range(-noise_px..=noise_px),
                ];
                let point = if (i as f64) < outliers * n as f64 {
                    testing::point_in_view(&mut rng, &pose, &cam)
                } else {
                    p
                };
                Correspondence {
                    bearing: cam.bearing(noisy),
                    point,
                }
            })
            .collect();
        (pose, corr, cam)
    }

    #[test]
    fn a_right_prior_ends_the_search_early_and_a_wrong_one_is_outscored() {
        // 60 % inliers: without a prior the adaptive count needs ~40 samples for 0.9999, with
        // the true pose scored first the count is set from the start (min_iterations rules).
        let (truth, corr, cam) = scene(4, 300, 0.4, 0.5);
        let focal = [cam.fx, cam.fy];
        let base = RansacOptions {
            threshold_px: 4.0,
            min_iterations: 5,
            ..Default::default()
        };
        let with = estimate_pose(
            &corr,
            focal,
            &RansacOptions {
                prior: Some(truth),
                ..base
            },
        )
        .unwrap();
        let (dt, dr) = with.pose.errors(&truth);
        assert!(dt < 0.01 && dr < 0.1, "{dt} {dr}");
        let without = estimate_pose(&corr, focal, &base).unwrap();
        assert!(
            with.iterations <= without.iterations,
            "{} vs {}",
            with.iterations,
            without.iterations
        );
        // A prior far off finds no support; the samples still find the pose.
        let wrong = Rigid {
            r: truth.r,
            t: truth.t + Vector3::new(0.5, -0.3, 0.2),
        };
        let e = estimate_pose(
            &corr,
            focal,
            &RansacOptions {
                prior: Some(wrong),
                ..base
            },
        )
        .unwrap();
        let (dt, dr) = e.pose.errors(&truth);
        assert!(dt < 0.01 && dr < 0.1, "{dt} {dr}");
    }

    #[test]
    fn half_outliers_and_one_pixel_of_noise_within_a_centimetre_and_a_tenth_of_a_degree() {
        for seed in 0..20 {
            let (truth, corr, cam) = scene(seed, 400, 0.5, 1.0);
            let opts = RansacOptions {
                threshold_px: 4.0,
                seed,
                ..Default::default()
            };
            let est = estimate_pose(&corr, [cam.fx, cam.fy], &opts).unwrap();
            let (dt, dr) = est.pose.errors(&truth);
            assert!(dt < 0.01 && dr < 0.1, "seed {seed}: {dt} m, {dr} deg");
            // The inliers are the good half (an outlier may land within the threshold by luck).
            let good = est.inliers[200..].iter().filter(|&&m| m).count();
            let bad = est.inliers[..200].iter().filter(|&&m| m).count();
            assert!(
                good >= 195 && bad <= 10,
                "seed {seed}: {good} good, {bad} bad"
            );
            assert!(est.rms_px < 1.5, "seed {seed}: rms {}", est.rms_px);
        }
    }

    #[test]
    fn noise_free_inliers_give_the_exact_pose_in_few_iterations() {
        let (truth, corr, cam) = scene(42, 100, 0.0, 0.0);
        let est = estimate_pose(&corr, [cam.fx, cam.fy], &RansacOptions::default()).unwrap();
        let (dt, dr) = est.pose.errors(&truth);
        assert!(dt < 1e-8 && dr < 1e-6, "{dt} {dr}");
        assert_eq!(est.num_inliers, 100);
        assert!(est.iterations <= RansacOptions::default().min_iterations);
        // Deterministic for a seed.
        let again = estimate_pose(&corr, [cam.fx, cam.fy], &RansacOptions::default()).unwrap();
        assert_eq!(est, again);
    }

    #[test]
    fn degenerate_inputs_are_typed_errors_not_panics() {
        let (_, corr, cam) = scene(1, 50, 0.0, 0.0);
        let focal = [cam.fx, cam.fy];
        let opts = RansacOptions::default();
        assert!(matches!(
            estimate_pose(&corr[..3], focal, &opts),
            Err(GeometryError::TooFew { got: 3, need: 4 })
        ));
        // All points on one line: no pose.
        let line: Vec<Correspondence> = (0..30)
            .map(|i| {
                let p = Vector3::new(i as f64 * 0.1, 0.0, 3.0);
                Correspondence {
                    bearing: p.normalize(),
                    point: p,
                }
            })
            .collect();
        assert!(matches!(
            estimate_pose(&line, focal, &opts),
            Err(GeometryError::NoModel(30))
        ));
        // Every point behind the camera that sees them.
        let behind: Vec<Correspondence> = corr
            .iter()
            .map(|c| Correspondence {
                bearing: -c.bearing,
                ..*c
            })
            .collect();
        match estimate_pose(&behind, focal, &opts) {
            Err(GeometryError::NoModel(_)) => {}
            // A pose may exist that puts them in front of a turned camera; then it explains
            // them and is no error.
            Ok(e) => assert!(e.num_inliers >= 4),
            Err(e) => panic!("{e}"),
        }
        let mut nan = corr.clone();
        nan[3].point.x = f64::NAN;
        assert!(matches!(
            estimate_pose(&nan, focal, &opts),
            Err(GeometryError::BadInput(_))
        ));
        assert!(estimate_pose(&corr, [0.0, 1.0], &opts).is_err());
    }
}
