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
use crate::kernels::units;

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

/// The correspondences laid out for scoring: the world points and each bearing's normalised
/// image coordinates (x/z, y/z, divided once instead of per hypothesis) in separate arrays, so
/// one hypothesis scores four correspondences per AVX2 instruction. Every hypothesis of
/// [`estimate_pose`] is scored here, its inliers chosen here and its RMS measured here: one
/// arithmetic for all three.
struct Table {
    x: Vec<f64>,
    y: Vec<f64>,
    z: Vec<f64>,
    /// bearing.x / bearing.z; NaN for a bearing not in front (so never an inlier).
    u: Vec<f64>,
    v: Vec<f64>,
    focal: [f64; 2],
    /// The squared threshold, px^2.
    t2: f64,
    /// Whether this CPU runs [`Table::terms_avx2`].
    avx2: bool,
}

/// Correspondences scored between two checks of the bound: a check per term would cost
/// about what it saves.
const CHUNK: usize = 32;

/// Correspondences scored side by side (one AVX2 register of f64).
const LANES: usize = 4;

impl Table {
    fn new(corr: &[Correspondence], focal: [f64; 2], t2: f64) -> Self {
        let column = |f: fn(&Correspondence) -> f64| corr.iter().map(f).collect::<Vec<f64>>();
        Self {
            x: column(|c| c.point.x),
            y: column(|c| c.point.y),
            z: column(|c| c.point.z),
            u: column(|c| {
                if c.bearing.z > 1e-12 {
                    c.bearing.x / c.bearing.z
                } else {
                    f64::NAN
                }
            }),
            v: column(|c| {
                if c.bearing.z > 1e-12 {
                    c.bearing.y / c.bearing.z
                } else {
                    f64::NAN
                }
            }),
            focal,
            t2,
            avx2: crate::kernels::dispatch::isa() >= crate::kernels::dispatch::Isa::Avx2,
        }
    }

    fn len(&self) -> usize {
        self.x.len()
    }

    /// Adds the squared errors of the inliers among correspondences `range` under `pose` to
    /// `sum` and their number to `count`, writing each one's inlier flag to `mask` when given.
    fn terms(
        &self,
        pose: &Rigid,
        range: std::ops::Range<usize>,
        sum: &mut f64,
        count: &mut usize,
        mask: Option<&mut [bool]>,
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: `avx2` is set only where the dispatcher saw the CPU report AVX2 and FMA.
            unsafe { self.terms_avx2(pose, range, sum, count, mask) };
            return;
        }
        self.terms_plain(pose, range, sum, count, mask);
    }

    /// The columns x, y, z, u, v of correspondences `range`.
    fn columns(&self, range: std::ops::Range<usize>) -> [&[f64]; 5] {
        [&self.x, &self.y, &self.z, &self.u, &self.v].map(|c| &c[range.clone()])
    }

    /// [`Table::terms_plain`] four lanes to a register: the same IEEE operations in the same
    /// order per lane (no fused multiply-add), so both return the same bits.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn terms_avx2(
        &self,
        pose: &Rigid,
        range: std::ops::Range<usize>,
        sum: &mut f64,
        count: &mut usize,
        mut mask: Option<&mut [bool]>,
    ) {
        use std::arch::x86_64::*;
        let m = pose.r.matrix();
        let t = pose.t;
        let cols = self.columns(range);
        let [x, y, z, u, v] = cols;
        let k = |value: f64| _mm256_set1_pd(value);
        let r = [0, 1, 2].map(|i| [k(m[(i, 0)]), k(m[(i, 1)]), k(m[(i, 2)])]);
        let (tx, ty, tz) = (k(t.x), k(t.y), k(t.z));
        let (vfx, vfy, vt2, near) = (k(self.focal[0]), k(self.focal[1]), k(self.t2), k(1e-9));
        let mut lanes = _mm256_setzero_pd();
        let mut n = 0usize;
        let mut i = 0;
        while i + LANES <= x.len() {
            // SAFETY: i + LANES <= len of every column (they are all the same length).
            let load = |c: &[f64]| unsafe { _mm256_loadu_pd(c.as_ptr().add(i)) };
            let (px, py, pz) = (load(x), load(y), load(z));
            let row = |w: &[__m256d; 3], t: __m256d| {
                let a = _mm256_add_pd(_mm256_mul_pd(w[0], px), _mm256_mul_pd(w[1], py));
                _mm256_add_pd(_mm256_add_pd(a, _mm256_mul_pd(w[2], pz)), t)
            };
            let (cx, cy, cz) = (row(&r[0], tx), row(&r[1], ty), row(&r[2], tz));
            let ex = _mm256_mul_pd(vfx, _mm256_sub_pd(_mm256_div_pd(cx, cz), load(u)));
            let ey = _mm256_mul_pd(vfy, _mm256_sub_pd(_mm256_div_pd(cy, cz), load(v)));
            let e = _mm256_add_pd(_mm256_mul_pd(ex, ex), _mm256_mul_pd(ey, ey));
            let inlier = _mm256_and_pd(
                _mm256_cmp_pd::<_CMP_GT_OQ>(cz, near),
                _mm256_cmp_pd::<_CMP_LT_OQ>(e, vt2),
            );
            lanes = _mm256_add_pd(lanes, _mm256_and_pd(inlier, e));
            let bits = _mm256_movemask_pd(inlier) as u32;
            n += bits.count_ones() as usize;
            if let Some(mask) = mask.as_deref_mut() {
                for l in 0..LANES {
                    mask[i + l] = bits & (1 << l) != 0;
                }
            }
            i += LANES;
        }
        let mut sums = [0.0f64; LANES];
        // SAFETY: `sums` holds exactly one register of f64.
        unsafe { _mm256_storeu_pd(sums.as_mut_ptr(), lanes) };
        self.finish(pose, cols, i, sums, n, mask, (sum, count));
    }

    #[inline(always)]
    fn terms_plain(
        &self,
        pose: &Rigid,
        range: std::ops::Range<usize>,
        sum: &mut f64,
        count: &mut usize,
        mut mask: Option<&mut [bool]>,
    ) {
        let cols = self.columns(range);
        // Four running sums, one per lane, added up in a fixed order at the end: a single sum
        // would chain every addition to the one before and keep the loop scalar.
        let mut lanes = [0.0f64; LANES];
        let mut n = 0usize;
        let mut i = 0;
        while i + LANES <= cols[0].len() {
            for (l, lane) in lanes.iter_mut().enumerate() {
                let (e, inlier) = self.term(pose, cols, i + l);
                *lane += if inlier { e } else { 0.0 };
                n += usize::from(inlier);
                if let Some(mask) = mask.as_deref_mut() {
                    mask[i + l] = inlier;
                }
            }
            i += LANES;
        }
        self.finish(pose, cols, i, lanes, n, mask, (sum, count));
    }

    /// The correspondences from `start` on (fewer than [`LANES`]) one by one, each into the
    /// lane it would have had, then the lanes summed in a fixed order into `sum` and the
    /// inliers into `count`: the end both loops above share.
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn finish(
        &self,
        pose: &Rigid,
        cols: [&[f64]; 5],
        start: usize,
        mut lanes: [f64; LANES],
        mut n: usize,
        mut mask: Option<&mut [bool]>,
        (sum, count): (&mut f64, &mut usize),
    ) {
        for j in start..cols[0].len() {
            let (e, inlier) = self.term(pose, cols, j);
            lanes[j - start] += if inlier { e } else { 0.0 };
            n += usize::from(inlier);
            if let Some(mask) = mask.as_deref_mut() {
                mask[j] = inlier;
            }
        }
        *sum += (lanes[0] + lanes[1]) + (lanes[2] + lanes[3]);
        *count += n;
    }

    /// Correspondence `j` of `cols`: its squared pixel error under `pose` and whether it is
    /// an inlier (in front of the camera, error below the threshold). Branch-free, so the
    /// loop above vectorises.
    #[inline(always)]
    fn term(&self, pose: &Rigid, [x, y, z, u, v]: [&[f64]; 5], j: usize) -> (f64, bool) {
        let (m, t) = (pose.r.matrix(), pose.t);
        let (x, y, z) = (x[j], y[j], z[j]);
        let cx = m[(0, 0)] * x + m[(0, 1)] * y + m[(0, 2)] * z + t.x;
        let cy = m[(1, 0)] * x + m[(1, 1)] * y + m[(1, 2)] * z + t.y;
        let cz = m[(2, 0)] * x + m[(2, 1)] * y + m[(2, 2)] * z + t.z;
        let ex = self.focal[0] * (cx / cz - u[j]);
        let ey = self.focal[1] * (cy / cz - v[j]);
        let e = ex * ex + ey * ey;
        (e, cz > 1e-9 && e < self.t2)
    }

    /// MSAC score (lower is better) and inlier count of `pose`, abandoned as soon as the
    /// partial score reaches `bound` (the best so far; infinite to score in full): every term
    /// is non-negative, so such a hypothesis could only lose, and a returned score `>= bound`
    /// means just that. A wrong pose stops after about as many correspondences as the best one
    /// has outliers, instead of all of them.
    fn score(&self, pose: &Rigid, bound: f64) -> (f64, usize) {
        let (mut inlying, mut n) = (0.0, 0);
        let mut start = 0;
        while start < self.len() {
            let end = (start + CHUNK).min(self.len());
            self.terms(pose, start..end, &mut inlying, &mut n, None);
            // Each outlier so far counts the threshold's square.
            let s = inlying + (end - n) as f64 * self.t2;
            if s >= bound || end == self.len() {
                return (s, n);
            }
            start = end;
        }
        (0.0, 0)
    }

    /// Each correspondence's inlier flag under `pose`, their count and the sum of the
    /// inliers' squared errors.
    fn inliers(&self, pose: &Rigid) -> (Vec<bool>, usize, f64) {
        let mut mask = vec![false; self.len()];
        let (mut s, mut n) = (0.0, 0);
        self.terms(pose, 0..self.len(), &mut s, &mut n, Some(&mut mask));
        (mask, n, s)
    }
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

/// One random minimal sample: three distinct correspondences.
fn draw(rng: &mut StdRng, n: usize) -> [usize; 3] {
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
    [i, j, k]
}

/// The P3P poses of a minimal sample.
fn solve(corr: &[Correspondence], [i, j, k]: [usize; 3]) -> Vec<Rigid> {
    let bearings = [corr[i].bearing, corr[j].bearing, corr[k].bearing];
    let points = [corr[i].point, corr[j].point, corr[k].point];
    p3p::lambda_twist(&bearings, &points)
}

/// Samples drawn, solved and scored side by side before their results are taken in order:
/// enough to share between two threads, few enough that an early stop wastes little.
const STEP: usize = 8;

/// The pose of a camera (of focal lengths `focal`, pixels) that sees each correspondence's
/// point along its bearing, robust to outliers.
pub fn estimate_pose(
    corr: &[Correspondence],
    focal: [f64; 2],
    opts: &RansacOptions,
) -> Result<Estimate, GeometryError> {
    estimate_in_steps(corr, focal, opts, STEP)
}

/// [`estimate_pose`] drawing `step` samples at a time (1: one after the other, the loop as
/// written in the papers, against which the tests hold the steps).
fn estimate_in_steps(
    corr: &[Correspondence],
    focal: [f64; 2],
    opts: &RansacOptions,
    step: usize,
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
    let table = Table::new(corr, focal, t2);
    let mut rng = StdRng::seed_from_u64(opts.seed);
    let mut best: Option<(Rigid, f64, usize)> = None;
    let mut iterations = 0;
    let mut limit = opts.max_iterations as f64;
    // Whether one more hypothesis is drawn: the loop's condition, read again after every
    // iteration, since a new best lowers `limit`.
    let more = |iterations: usize, limit: f64| {
        (iterations as f64) < limit.max(opts.min_iterations as f64)
            && iterations < opts.max_iterations
    };
    // A new best, polished: the local optimisation refines it on its inliers and keeps the
    // better of the two.
    let take = |pose: Rigid, s: f64, count: usize, best: &mut Option<(Rigid, f64, usize)>| {
        let (mask, _, _) = table.inliers(&pose);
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
        let (ps, pcount) = table.score(&polished, f64::INFINITY);
        let (pose, s, count) = if ps < s {
            (polished, ps, pcount)
        } else {
            (pose, s, count)
        };
        *best = Some((pose, s, count));
        count
    };
    let bound = |best: &Option<(Rigid, f64, usize)>| best.as_ref().map_or(f64::INFINITY, |b| b.1);
    if let Some(pose) = opts.prior.filter(|_| more(0, limit)) {
        iterations += 1;
        let (s, count) = table.score(&pose, f64::INFINITY);
        if count >= 4 {
            let count = take(pose, s, count, &mut best);
            limit = needed(count as f64 / n as f64, opts.confidence);
        }
    }
    // Inside the pool the samples of a step are solved and scored on its threads; elsewhere
    // (a caller off the pool would wake it at every step) on this one. Either way they are
    // drawn in the same order and taken in that order, so the pose is the same bit for bit:
    // a hypothesis scored against the bound at the step's start (never below the bound it
    // would have met in turn) is abandoned only where it would have lost, and otherwise
    // scored in full, as in turn.
    let parallel = rayon::current_thread_index().is_some() && rayon::current_num_threads() > 1;
    let mut scored: Vec<Vec<(Rigid, f64, usize)>> = Vec::with_capacity(step);
    while more(iterations, limit) {
        let room = limit
            .max(opts.min_iterations as f64)
            .min(opts.max_iterations as f64)
            .ceil() as usize
            - iterations;
        let samples: Vec<[usize; 3]> = (0..room.clamp(1, step))
            .map(|_| draw(&mut rng, n))
            .collect();
        let at_start = bound(&best);
        let hypotheses = |sample: [usize; 3]| -> Vec<(Rigid, f64, usize)> {
            solve(corr, sample)
                .into_iter()
                .map(|pose| {
                    let (s, count) = table.score(&pose, at_start);
                    (pose, s, count)
                })
                .collect()
        };
        scored.clear();
        if parallel {
            scored.resize(samples.len(), Vec::new());
            units::for_chunks_mut(
                &mut scored,
                1,
                || (),
                |_, i, out| {
                    out[0] = hypotheses(samples[i]);
                },
            );
        } else {
            scored.extend(samples.iter().map(|&sample| hypotheses(sample)));
        }
        for solutions in scored.drain(..) {
            if !more(iterations, limit) {
                break;
            }
            iterations += 1;
            for (pose, s, count) in solutions {
                if s >= bound(&best) || count < 4 {
                    continue;
                }
                let count = take(pose, s, count, &mut best);
                limit = needed(count as f64 / n as f64, opts.confidence);
            }
        }
    }
    let Some((pose, _, _)) = best else {
        return Err(GeometryError::NoModel(n));
    };
    let first = table.inliers(&pose);
    let refined = refine::refine_pose(&pose, &select(corr, &first.0), focal, opts.refine).pose;
    // The refined pose keeps its own inliers (usually the same set, a few more or fewer).
    let second = table.inliers(&refined);
    let (pose, (inliers, num_inliers, sq)) = if second.1 >= 4 {
        (refined, second)
    } else {
        (pose, first)
    };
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
    fn the_table_scores_as_the_refinement_measures_and_alike_on_every_backend() {
        let (truth, mut corr, cam) = scene(9, 203, 0.3, 2.0);
        // One point behind the camera and one bearing pointing backwards: never inliers.
        corr[0].point = truth.inverse().apply(&Vector3::new(0.1, 0.1, -2.0));
        corr[1].bearing = Vector3::new(0.0, 0.1, -1.0).normalize();
        let focal = [cam.fx, cam.fy];
        let t2 = 16.0;
        let table = Table::new(&corr, focal, t2);
        let (mask, n, sq) = table.inliers(&truth);
        assert!(!mask[0] && !mask[1]);
        let want: Vec<bool> = corr
            .iter()
            .map(|c| refine::squared_error(&truth, c, focal) < t2)
            .collect();
        assert_eq!(mask, want);
        assert_eq!(n, want.iter().filter(|&&m| m).count());
        let want_sq: f64 = corr
            .iter()
            .filter(|c| refine::squared_error(&truth, c, focal) < t2)
            .map(|c| refine::squared_error(&truth, c, focal))
            .sum();
        assert!((sq - want_sq).abs() <= 1e-9 * want_sq, "{sq} vs {want_sq}");
        let (s, count) = table.score(&truth, f64::INFINITY);
        assert_eq!(count, n);
        assert!((s - (sq + (corr.len() - n) as f64 * t2)).abs() <= 1e-9 * s);
        // A bound below the full score stops early with a score at or above it.
        let (partial, _) = table.score(&truth, s / 4.0);
        assert!(partial >= s / 4.0 && partial < s);
        #[cfg(target_arch = "x86_64")]
        if table.avx2 {
            for pose in [truth, testing::pose(&mut testing::rng(3))] {
                let (mut a, mut na, mut b, mut nb) = (0.0, 0, 0.0, 0);
                let (mut ma, mut mb) = (vec![false; corr.len()], vec![false; corr.len()]);
                table.terms_plain(&pose, 0..corr.len(), &mut a, &mut na, Some(&mut ma));
                // SAFETY: `table.avx2` says the CPU has AVX2 and FMA.
                unsafe { table.terms_avx2(&pose, 0..corr.len(), &mut b, &mut nb, Some(&mut mb)) };
                assert_eq!((a.to_bits(), na, ma), (b.to_bits(), nb, mb));
            }
        }
    }

    #[test]
    fn steps_on_the_pool_give_the_pose_of_samples_one_after_the_other() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(2)
            .build()
            .unwrap();
        for seed in 0..12 {
            // Outlier shares from none to most, so the loop stops within its first step in
            // some (the limit falling below the samples already drawn) and runs long (new
            // bests late) in others; every fourth with a prior.
            let outliers = [0.0, 0.2, 0.5, 0.7, 0.85, 0.3][seed as usize % 6];
            let (truth, corr, cam) = scene(seed, 300, outliers, 1.0);
            let opts = RansacOptions {
                threshold_px: 4.0,
                min_iterations: [1, 3, 50][seed as usize % 3],
                seed,
                prior: (seed % 4 == 3).then(|| Rigid {
                    r: truth.r,
                    t: truth.t + Vector3::new(0.02, 0.0, -0.01),
                }),
                ..Default::default()
            };
            let focal = [cam.fx, cam.fy];
            let one_by_one = estimate_in_steps(&corr, focal, &opts, 1).unwrap();
            let here = estimate_pose(&corr, focal, &opts).unwrap();
            let pooled = pool.install(|| estimate_pose(&corr, focal, &opts)).unwrap();
            assert_eq!(here, one_by_one, "seed {seed}: off the pool");
            assert_eq!(pooled, one_by_one, "seed {seed}: on the pool");
        }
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
