//! Mutual nearest-neighbour matching of unit descriptors by cosine similarity: `a[i]` and
//! `b[j]` match when each is the other's most similar descriptor (the original XFeat's
//! `match`). The similarity matrix is never held whole: each thread takes blocks of A's rows
//! and walks B in tiles small enough to stay in its cache, keeping every row's best so far and
//! its own best per column; the columns' bests are merged at the end. PyTorch's `match` builds
//! the full 4096 x 4096 matrix twice (both products) and reads it twice more for the maxima.

pub mod int8;

use candle_core::{Device, Tensor};
use rayon::prelude::*;

/// Rows of A per block, and columns of B per tile: one tile's similarities (128 x 1024 x 4
/// bytes, 512 KiB) stay in a core's L2 while both maxima read them.
const ROWS: usize = 128;
const COLS: usize = 1024;

/// One mutual match.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Match {
    /// Index into the first set.
    pub a: u32,
    /// Index into the second set.
    pub b: u32,
    /// Their cosine similarity.
    pub similarity: f32,
}

/// Why two descriptor sets could not be matched.
#[derive(Debug, thiserror::Error)]
pub enum MatchError {
    /// A set's length is not a multiple of the descriptor dimension.
    #[error("{values} descriptor values are not a whole number of {dim}-d descriptors")]
    Ragged {
        /// Values given.
        values: usize,
        /// Descriptor dimension.
        dim: usize,
    },
    /// The product failed.
    #[error("similarity product: {0}")]
    Product(#[from] candle_core::Error),
}

/// The best value so far and where it was (the first such index on ties, as `torch.max`).
#[derive(Debug, Clone, Copy)]
struct Best {
    value: f32,
    index: u32,
}

impl Best {
    const NONE: Best = Best {
        value: f32::NEG_INFINITY,
        index: u32::MAX,
    };

    #[inline]
    fn offer(&mut self, value: f32, index: u32) {
        if value > self.value || (value == self.value && index < self.index) {
            *self = Best { value, index };
        }
    }
}

/// Mutual nearest neighbours between `a` (n x dim) and `b` (m x dim), row-major unit
/// descriptors, ordered by `a`'s index. With `min_similarity`, only matches whose similarity
/// exceeds it are kept.
pub fn mutual_nearest(
    a: &[f32],
    b: &[f32],
    dim: usize,
    min_similarity: Option<f32>,
) -> Result<Vec<Match>, MatchError> {
    for values in [a.len(), b.len()] {
        if dim == 0 || values % dim != 0 {
            return Err(MatchError::Ragged { values, dim });
        }
    }
    let (n, m) = (a.len() / dim, b.len() / dim);
    if n == 0 || m == 0 {
        return Ok(Vec::new());
    }
    let dev = Device::Cpu;
    // B transposed once: each tile is then a column range of one (dim, m) matrix.
    let bt = Tensor::from_slice(b, (m, dim), &dev)?.t()?.contiguous()?;
    let tiles: Vec<Tensor> = (0..m)
        .step_by(COLS)
        .map(|c0| bt.narrow(1, c0, COLS.min(m - c0))?.contiguous())
        .collect::<candle_core::Result<_>>()?;
    let mut row_best = vec![Best::NONE; n];
    let col_best = row_best
        .par_chunks_mut(ROWS)
        .enumerate()
        .try_fold(
            || vec![Best::NONE; m],
            |mut cols, (block, rows)| -> Result<Vec<Best>, MatchError> {
                let r0 = block * ROWS;
                let blk = Tensor::from_slice(
                    &a[r0 * dim..(r0 + rows.len()) * dim],
                    (rows.len(), dim),
                    &dev,
                )?;
                for (t, tile) in tiles.iter().enumerate() {
                    let c0 = t * COLS;
                    let sims: Vec<f32> = blk.matmul(tile)?.flatten_all()?.to_vec1()?;
                    let width = tile.dim(1)?;
                    for (i, (row, best)) in
                        sims.chunks_exact(width).zip(rows.iter_mut()).enumerate()
                    {
                        let r = (r0 + i) as u32;
                        for (j, &s) in row.iter().enumerate() {
                            best.offer(s, (c0 + j) as u32);
                            cols[c0 + j].offer(s, r);
                        }
                    }
                }
                Ok(cols)
            },
        )
        .try_reduce(
            || vec![Best::NONE; m],
            |mut x, y| {
                for (p, q) in x.iter_mut().zip(y) {
                    p.offer(q.value, q.index);
                }
                Ok(x)
            },
        )?;
    Ok(row_best
        .iter()
        .enumerate()
        .filter_map(|(i, best)| {
            let j = best.index as usize;
            let mutual = col_best.get(j).is_some_and(|c| c.index as usize == i);
            let similar = min_similarity.is_none_or(|t| best.value > t);
            (mutual && similar).then_some(Match {
                a: i as u32,
                b: best.index,
                similarity: best.value,
            })
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit(v: &[f32]) -> Vec<f32> {
        let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        v.iter().map(|x| x / n).collect()
    }

    #[test]
    fn a_best_match_that_is_not_mutual_is_dropped() {
        // a0 and a1 both like b0 best, b0 prefers a1: a1-b0 is mutual, a0's best is not.
        // a2's best is b1 and b1's best is a2.
        let a: Vec<f32> = [unit(&[1.0, 0.1]), unit(&[1.0, 0.0]), unit(&[0.0, 1.0])].concat();
        let b: Vec<f32> = [unit(&[1.0, 0.0]), unit(&[0.1, 1.0])].concat();
        let m = mutual_nearest(&a, &b, 2, None).unwrap();
        let pairs: Vec<(u32, u32)> = m.iter().map(|m| (m.a, m.b)).collect();
        assert_eq!(pairs, vec![(1, 0), (2, 1)]);
        assert!((m[0].similarity - 1.0).abs() < 1e-6);
        // A minimum similarity above a2-b1's drops it.
        let strict = mutual_nearest(&a, &b, 2, Some(0.999)).unwrap();
        assert_eq!(strict.len(), 1);
    }

    #[test]
    fn large_sets_agree_with_a_plain_double_loop() {
        // More rows than a block and more columns than a tile, so the merges are exercised.
        let (n, m, dim) = (300, 2100, 8);
        let mut state = 12345u64;
        let mut next = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((state >> 40) as f32 / (1u64 << 24) as f32) - 0.5
        };
        let mut set = |k: usize| -> Vec<f32> {
            (0..k)
                .flat_map(|_| unit(&(0..dim).map(|_| next()).collect::<Vec<_>>()))
                .collect()
        };
        let (a, b) = (set(n), set(m));
        let dot =
            |i: usize, j: usize| -> f32 { (0..dim).map(|d| a[i * dim + d] * b[j * dim + d]).sum() };
        let argmax = |len: usize, f: &dyn Fn(usize) -> f32| {
            (0..len).fold((0, f32::NEG_INFINITY), |(bi, bv), k| {
                let v = f(k);
                if v > bv { (k, v) } else { (bi, bv) }
            })
        };
        let want: Vec<(u32, u32)> = (0..n)
            .filter_map(|i| {
                let (j, _) = argmax(m, &|j| dot(i, j));
                let (back, _) = argmax(n, &|k| dot(k, j));
                (back == i).then_some((i as u32, j as u32))
            })
            .collect();
        let got: Vec<(u32, u32)> = mutual_nearest(&a, &b, dim, None)
            .unwrap()
            .iter()
            .map(|m| (m.a, m.b))
            .collect();
        assert!(!want.is_empty());
        assert_eq!(got, want);
    }

    #[test]
    fn empty_and_ragged_inputs() {
        assert!(
            mutual_nearest(&[], &[1.0, 0.0], 2, None)
                .unwrap()
                .is_empty()
        );
        assert!(matches!(
            mutual_nearest(&[1.0, 0.0, 1.0], &[1.0, 0.0], 2, None),
            Err(MatchError::Ragged { values: 3, dim: 2 })
        ));
        assert!(mutual_nearest(&[1.0], &[1.0], 0, None).is_err());
    }
}
