//! kNN graphs over training images: each node's neighbourhood is its K nearest training images
//! in feature space. Edges point from a neighbour to the node it informs.

use crate::dataset::Frame;
use crate::index::{ExactIndex, IndexError, Neighbor};

/// Fixed-size neighbourhoods: row i lists the K training nodes node i aggregates from.
#[derive(Debug, Clone, PartialEq)]
pub struct Neighborhoods {
    /// Neighbours per node.
    pub k: usize,
    /// Row-major (nodes x k) training-node indices.
    pub indices: Vec<u32>,
}

impl Neighborhoods {
    /// Number of nodes.
    pub fn len(&self) -> usize {
        self.indices.len().checked_div(self.k).unwrap_or(0)
    }

    /// True when there are no nodes.
    pub fn is_empty(&self) -> bool {
        self.indices.is_empty()
    }

    /// Builds from per-node search results (each of length k).
    pub fn from_results(k: usize, results: &[Vec<Neighbor>]) -> Self {
        let indices = results
            .iter()
            .flat_map(|r| r.iter().map(|n| n.index as u32))
            .collect();
        Self { k, indices }
    }

    /// Node i's neighbours.
    pub fn row(&self, i: usize) -> &[u32] {
        &self.indices[i * self.k..(i + 1) * self.k]
    }
}

/// Which neighbours a training node may not have.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Exclusion {
    /// Frames of the node's own sequence within +-T frames are skipped (0: only itself).
    ///
    /// A query's neighbours come from other moments than the query; consecutive frames make
    /// training neighbourhoods unrealistically close unless they are left out.
    pub adjacent: usize,
}

/// The training graph: every training frame's K nearest other training frames.
pub fn training_graph(
    index: &ExactIndex,
    frames: &[Frame],
    k: usize,
    exclusion: Exclusion,
) -> Result<Neighborhoods, IndexError> {
    let t = exclusion.adjacent;
    let results = index.self_knn(k, |i, j| {
        t > 0
            && frames[i].sequence == frames[j].sequence
            && frames[i].index.abs_diff(frames[j].index) <= t
    })?;
    Ok(Neighborhoods::from_results(k, &results))
}
