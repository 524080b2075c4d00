//! Pose regression models over kNN graphs of image features, and their loss.

pub mod graph_pose;
pub mod layers;
pub mod node_pose;

use candle_core::{D, Result, Tensor};
use candle_nn::VarMap;
use rand::{Rng, SeedableRng, rngs::StdRng};

pub use graph_pose::{GraphPose, GraphPoseConfig, Readout};
pub use layers::{Aggregation, GraphConv, LayerKind};
pub use node_pose::{HIDDEN, NodePose, NodePoseConfig, PosePrediction};

/// The paper's loss: mean over samples of ||p^ - p||_2 + alpha * ||q^ - q||_2.
///
/// `position` (B, 3), `orientation` (B, 4, unit); targets alike. A 1e-12 floor under each square
/// root keeps the gradient finite at an exact hit; it changes no reported number.
pub fn pose_loss(
    pred: &PosePrediction,
    position: &Tensor,
    orientation: &Tensor,
    alpha: f64,
) -> Result<Tensor> {
    let norm = |a: &Tensor, b: &Tensor| -> Result<Tensor> {
        ((a - b)?.sqr()?.sum(D::Minus1)? + 1e-12)?.sqrt()
    };
    let lp = norm(&pred.position, position)?;
    let lq = norm(&pred.orientation, orientation)?;
    (lp + (lq * alpha)?)?.mean_all()
}

/// Dropout with its own seeded generator, so training runs are reproducible (candle's CPU
/// generator cannot be seeded).
#[derive(Debug)]
pub struct Dropout {
    p: f32,
    rng: StdRng,
}

impl Dropout {
    /// Drops each value with probability `p`.
    pub fn new(p: f32, seed: u64) -> Self {
        Self {
            p,
            rng: StdRng::seed_from_u64(seed),
        }
    }

    /// Zeroes values with probability p and scales the rest by 1 / (1 - p).
    pub fn apply(&mut self, x: &Tensor) -> Result<Tensor> {
        if self.p <= 0.0 {
            return Ok(x.clone());
        }
        let keep = 1.0 / (1.0 - self.p);
        let mask: Vec<f32> = (0..x.elem_count())
            .map(|_| {
                if self.rng.random::<f32>() < self.p {
                    0.0
                } else {
                    keep
                }
            })
            .collect();
        x * Tensor::from_vec(mask, x.shape(), x.device())?
    }
}

/// Re-initialises every variable from a seeded generator: weights uniform in
/// +-1/sqrt(fan_in) (PyTorch's default for linear layers), biases zero.
pub fn seed_parameters(varmap: &VarMap, seed: u64) -> Result<()> {
    let mut rng = StdRng::seed_from_u64(seed);
    let data = varmap
        .data()
        .lock()
        .map_err(|_| candle_core::Error::Msg("poisoned varmap".into()))?;
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let var = &data[name];
        let dims = var.dims().to_vec();
        let values: Vec<f32> = if dims.len() >= 2 {
            let bound = 1.0 / (dims[1..].iter().product::<usize>() as f32).sqrt();
            (0..var.elem_count())
                .map(|_| rng.random_range(-bound..bound))
                .collect()
        } else {
            vec![0.0; var.elem_count()]
        };
        var.set(&Tensor::from_vec(values, dims, var.device())?)?;
    }
    Ok(())
}

/// Per-dimension standardisation of input features, fitted on the training features.
///
/// It is derived from the training features alone, so a map stores nothing extra for it:
/// training and every query standardise with the same statistics by construction.
#[derive(Debug, Clone, PartialEq)]
pub struct Standardize {
    mean: Vec<f32>,
    inv_std: Vec<f32>,
}

impl Standardize {
    /// Fits mean and standard deviation per dimension (rows of `dim` values).
    pub fn fit(features: &[f32], dim: usize) -> Self {
        let n = (features.len() / dim.max(1)).max(1) as f64;
        let mut mean = vec![0f64; dim];
        let mut sq = vec![0f64; dim];
        for row in features.chunks_exact(dim) {
            for (d, &v) in row.iter().enumerate() {
                mean[d] += v as f64;
                sq[d] += (v as f64) * (v as f64);
            }
        }
        let inv_std = (0..dim)
            .map(|d| {
                let m = mean[d] / n;
                let var = (sq[d] / n - m * m).max(0.0);
                // Constant dimensions (ReLU units that never fire) stay at zero.
                if var > 1e-12 {
                    (1.0 / var.sqrt()) as f32
                } else {
                    0.0
                }
            })
            .collect();
        Self {
            mean: mean.iter().map(|m| (m / n) as f32).collect(),
            inv_std,
        }
    }

    /// From stored statistics (graph-pose maps keep them: their training cells are not stored).
    pub fn from_parts(mean: Vec<f32>, inv_std: Vec<f32>) -> Self {
        Self { mean, inv_std }
    }

    /// The per-dimension mean and inverse standard deviation.
    pub fn parts(&self) -> (&[f32], &[f32]) {
        (&self.mean, &self.inv_std)
    }

    /// Standardised copy of `features` (rows of the fitted dimension).
    pub fn apply(&self, features: &[f32]) -> Vec<f32> {
        let dim = self.mean.len();
        features
            .iter()
            .enumerate()
            .map(|(i, &v)| (v - self.mean[i % dim]) * self.inv_std[i % dim])
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn loss_on_a_hand_computed_case() {
        let dev = Device::Cpu;
        // Sample 1: position off by (3, 4, 0) -> 5; orientation exact.
        // Sample 2: position exact; orientation (1,0,0,0) vs (0,1,0,0) -> sqrt(2).
        let pred = PosePrediction {
            position: Tensor::new(&[[3f32, 4., 0.], [1., 1., 1.]], &dev).unwrap(),
            orientation: Tensor::new(&[[1f32, 0., 0., 0.], [1., 0., 0., 0.]], &dev).unwrap(),
        };
        let p = Tensor::new(&[[0f32, 0., 0.], [1., 1., 1.]], &dev).unwrap();
        let q = Tensor::new(&[[1f32, 0., 0., 0.], [0., 1., 0., 0.]], &dev).unwrap();
        let loss = pose_loss(&pred, &p, &q, 10.0)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        let expected = (5.0 + 10.0 * 2f32.sqrt()) / 2.0;
        assert!((loss - expected).abs() < 1e-4, "{loss} vs {expected}");
    }

    #[test]
    fn dropout_is_seeded_and_keeps_the_mean() {
        let x = Tensor::ones(10_000, candle_core::DType::F32, &Device::Cpu).unwrap();
        let a = Dropout::new(0.3, 7)
            .apply(&x)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        let b = Dropout::new(0.3, 7)
            .apply(&x)
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert_eq!(a, b);
        let mean = a.iter().sum::<f32>() / a.len() as f32;
        assert!((mean - 1.0).abs() < 0.05, "{mean}");
        assert!(a.iter().filter(|&&v| v == 0.0).count() > 2500);
    }

    #[test]
    fn standardize_centres_and_scales_and_keeps_constant_dims_at_zero() {
        // Two dimensions: values 1, 3 (mean 2, std 1) and a constant 5.
        let f = [1.0f32, 5.0, 3.0, 5.0];
        let s = Standardize::fit(&f, 2);
        assert_eq!(s.apply(&f), vec![-1.0, 0.0, 1.0, 0.0]);
        assert_eq!(s.apply(&[2.0, 7.0]), vec![0.0, 0.0]);
    }
}
