//! The REFINED verdict as a logistic model over an answer's evidence: fitted on validation
//! answers labelled by whether they lie within 10 cm / 5 deg of the truth, thresholded on
//! validation (docs/refine-study.md). Bounds on one quantity at a time cannot trade one
//! piece of evidence against another (many inliers against a loose position, say); this can.

use serde::{Deserialize, Serialize};

/// Inputs of the model: a bias, then log inliers, log first-pass inliers, log position sigma,
/// log move by projection (m, deg), inlier ratio and RMS reprojection error (px).
pub const FEATURES: usize = 8;

/// What the model reads of an answer.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inputs {
    /// Inliers of the final pose.
    pub inliers: usize,
    /// Inliers of the first pass.
    pub first_inliers: usize,
    /// The normal equations' position standard deviation, metres.
    pub sigma_m: f64,
    /// How far the passes by projection moved the pose, metres ...
    pub change_m: f64,
    /// ... and degrees.
    pub change_deg: f64,
    /// inliers / matches.
    pub ratio: f64,
    /// RMS reprojection error of the inliers, pixels.
    pub rms_px: f64,
}

impl Inputs {
    /// The model's feature vector; None when the sigma is not a finite positive number (no
    /// covariance: such an answer is never REFINED anyway).
    pub fn features(&self) -> Option<[f64; FEATURES]> {
        (self.sigma_m.is_finite() && self.sigma_m > 0.0).then(|| {
            [
                1.0,
                (1.0 + self.inliers as f64).ln(),
                (1.0 + self.first_inliers as f64).ln(),
                self.sigma_m.max(1e-5).ln(),
                (1e-4 + self.change_m.max(0.0)).ln(),
                (1e-3 + self.change_deg.max(0.0)).ln(),
                self.ratio,
                self.rms_px,
            ]
        })
    }
}

/// A fitted model and its threshold.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Verdict {
    /// Weights of the standardised features (the bias first).
    pub weights: [f64; FEATURES],
    /// The features' means over the fit (the bias's 0) ...
    pub mean: [f64; FEATURES],
    /// ... and standard deviations (the bias's 1).
    pub scale: [f64; FEATURES],
    /// REFINED when the score (log-odds of being within 10 cm / 5 deg) is at least this.
    pub threshold: f64,
}

impl Verdict {
    /// The log-odds the model gives `x`.
    pub fn score(&self, x: &[f64; FEATURES]) -> f64 {
        (0..FEATURES)
            .map(|j| self.weights[j] * (x[j] - self.mean[j]) / self.scale[j])
            .sum()
    }

    /// Whether `inputs` earn REFINED, and their score (NaN without features).
    pub fn judge(&self, inputs: &Inputs) -> (bool, f64) {
        match inputs.features() {
            Some(x) => {
                let s = self.score(&x);
                (s >= self.threshold, s)
            }
            None => (false, f64::NAN),
        }
    }

    /// Logistic regression of `good` on `x` by full-batch gradient descent on the standardised
    /// features (a small L2 penalty keeps separable data finite), deterministic; threshold 0.
    /// None without both kinds of sample.
    pub fn fit(x: &[[f64; FEATURES]], good: &[bool]) -> Option<Verdict> {
        let n = x.len();
        if n != good.len() || !good.iter().any(|&g| g) || good.iter().all(|&g| g) {
            return None;
        }
        let mut mean = [0.0; FEATURES];
        let mut scale = [1.0; FEATURES];
        for j in 1..FEATURES {
            mean[j] = x.iter().map(|r| r[j]).sum::<f64>() / n as f64;
            let var = x.iter().map(|r| (r[j] - mean[j]).powi(2)).sum::<f64>() / n as f64;
            scale[j] = var.sqrt().max(1e-9);
        }
        let z: Vec<[f64; FEATURES]> = x
            .iter()
            .map(|r| std::array::from_fn(|j| (r[j] - mean[j]) / scale[j]))
            .collect();
        let mut w = [0.0; FEATURES];
        const STEPS: usize = 300;
        const RATE: f64 = 0.5;
        const L2: f64 = 1e-3;
        for _ in 0..STEPS {
            let mut g = [0.0; FEATURES];
            for (zi, &gi) in z.iter().zip(good) {
                let s: f64 = (0..FEATURES).map(|j| w[j] * zi[j]).sum();
                let p = 1.0 / (1.0 + (-s.clamp(-30.0, 30.0)).exp());
                let t = if gi { 1.0 } else { 0.0 };
                for j in 0..FEATURES {
                    g[j] += (p - t) * zi[j];
                }
            }
            for j in 0..FEATURES {
                w[j] -= RATE * (g[j] / n as f64 + L2 * w[j]);
            }
        }
        Some(Verdict {
            weights: w,
            mean,
            scale,
            threshold: 0.0,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn inputs(inliers: usize, sigma_m: f64) -> Inputs {
        Inputs {
            inliers,
            first_inliers: inliers / 2,
            sigma_m,
            change_m: 0.005,
            change_deg: 0.1,
            ratio: 0.5,
            rms_px: 2.5,
        }
    }

    #[test]
    fn the_fit_ranks_strong_evidence_above_weak_and_the_threshold_decides() {
        // Good answers: many inliers, tight sigma; bad ones: few, loose. A seeded draw of both
        // with overlap, so the fit is not separable.
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(3);
        let (mut x, mut good) = (Vec::new(), Vec::new());
        for i in 0..400 {
            let g = i % 2 == 0;
            let inl = if g {
                rng.random_range(150..900)
            } else {
                rng.random_range(20..300)
            };
            let sigma = if g {
                rng.random_range(0.002..0.008)
            } else {
                rng.random_range(0.005..0.03)
            };
            x.push(inputs(inl, sigma).features().unwrap());
            good.push(g);
        }
        let mut v = Verdict::fit(&x, &good).expect("both kinds");
        let strong = inputs(800, 0.002);
        let weak = inputs(30, 0.03);
        let (_, s_strong) = v.judge(&strong);
        let (_, s_weak) = v.judge(&weak);
        assert!(s_strong > 2.0 && s_weak < -2.0, "{s_strong} {s_weak}");
        // The training samples are mostly ranked right.
        let right = x
            .iter()
            .zip(&good)
            .filter(|(r, g)| (v.score(r) >= 0.0) == **g)
            .count();
        assert!(right * 10 >= 8 * x.len(), "{right} of {}", x.len());
        // The threshold is the decision: between the two scores, one passes, one not.
        v.threshold = 0.5 * (s_strong + s_weak);
        assert!(v.judge(&strong).0);
        assert!(!v.judge(&weak).0);
        // No covariance, no verdict.
        assert!(!v.judge(&inputs(800, f64::NAN)).0);
        assert!(v.judge(&inputs(800, f64::NAN)).1.is_nan());
    }

    #[test]
    fn one_kind_of_sample_fits_nothing() {
        let x = vec![inputs(100, 0.01).features().unwrap(); 3];
        assert!(Verdict::fit(&x, &[true, true, true]).is_none());
        assert!(Verdict::fit(&x, &[false, false, false]).is_none());
        assert!(Verdict::fit(&x, &[true, false]).is_none());
    }

    #[test]
    fn it_round_trips_through_json() {
        let v = Verdict {
            weights: [0.5; FEATURES],
            mean: [0.1; FEATURES],
            scale: [2.0; FEATURES],
            threshold: 1.25,
        };
        let text = serde_json::to_string(&v).unwrap();
        assert_eq!(serde_json::from_str::<Verdict>(&text).unwrap(), v);
    }
}
