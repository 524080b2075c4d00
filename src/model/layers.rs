//! Graph-convolution layers. Each layer splits into the message a node sends along its
//! out-edges and the combination a node makes of its own state and its neighbours' messages;
//! the split is what lets a query reuse the training nodes' messages computed once.

use std::str::FromStr;

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

/// The kind of graph convolution.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LayerKind {
    /// WL-GNN / GraphConv: x_i' = W_root x_i + sum_j W_rel x_j + b (the paper's better kind).
    Wl,
    /// GCN: symmetric-normalised adjacency with self loops, x_i' = W sum_j x_j / sqrt(d_i d_j) + b.
    Gcn,
    /// No graph: x_i' = W x_i + b (the PoseNet-style baseline with the same widths and heads).
    Mlp,
}

impl LayerKind {
    /// The name used on command lines and in manifests.
    pub fn name(self) -> &'static str {
        match self {
            LayerKind::Wl => "wl",
            LayerKind::Gcn => "gcn",
            LayerKind::Mlp => "mlp",
        }
    }
}

impl std::fmt::Display for LayerKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for LayerKind {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "wl" | "graphconv" | "wl-gnn" => Ok(LayerKind::Wl),
            "gcn" => Ok(LayerKind::Gcn),
            "mlp" | "none" => Ok(LayerKind::Mlp),
            _ => Err(format!("unknown layer kind '{s}': expected wl, gcn or mlp")),
        }
    }
}

/// How a WL layer pools its neighbours' messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Aggregation {
    /// The sum, as in the paper and PyTorch Geometric's GraphConv default.
    Sum,
    /// The mean: the same function class (a rescaled W_rel), but the neighbour term no longer
    /// grows with K, which keeps Adam's steps on W_rel in proportion (measured on the dev
    /// split: see README).
    Mean,
}

impl FromStr for Aggregation {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "sum" | "add" => Ok(Aggregation::Sum),
            "mean" => Ok(Aggregation::Mean),
            _ => Err(format!("unknown aggregation '{s}': expected sum or mean")),
        }
    }
}

/// One graph-convolution layer, with PyTorch Geometric's parameter names.
#[derive(Debug, Clone)]
pub struct GraphConv {
    kind: LayerKind,
    aggregation: Aggregation,
    /// wl: `lin_root.weight`; gcn, mlp: `lin.weight`. Applied to the node's own state.
    w_self: Tensor,
    /// wl: `lin_rel.weight`; gcn: the same `lin.weight`; mlp: none. Applied to neighbours.
    w_neighbor: Option<Tensor>,
    /// wl: `lin_rel.bias`; gcn, mlp: `lin.bias`.
    bias: Tensor,
}

impl GraphConv {
    /// Creates or loads the layer's parameters under `vb`.
    pub fn new(
        kind: LayerKind,
        aggregation: Aggregation,
        d_in: usize,
        d_out: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        let init = candle_nn::init::DEFAULT_KAIMING_NORMAL;
        let zeros = candle_nn::Init::Const(0.0);
        Ok(match kind {
            LayerKind::Wl => {
                let w_self = vb
                    .pp("lin_root")
                    .get_with_hints((d_out, d_in), "weight", init)?;
                let rel = vb.pp("lin_rel");
                Self {
                    kind,
                    aggregation,
                    w_self,
                    w_neighbor: Some(rel.get_with_hints((d_out, d_in), "weight", init)?),
                    bias: rel.get_with_hints(d_out, "bias", zeros)?,
                }
            }
            LayerKind::Gcn | LayerKind::Mlp => {
                let lin = vb.pp("lin");
                let w = lin.get_with_hints((d_out, d_in), "weight", init)?;
                Self {
                    kind,
                    aggregation,
                    w_neighbor: (kind == LayerKind::Gcn).then(|| w.clone()),
                    w_self: w,
                    bias: lin.get_with_hints(d_out, "bias", zeros)?,
                }
            }
        })
    }

    /// What each node sends to the nodes it neighbours, (N, d_out); `None` for `mlp`.
    pub fn messages(&self, h: &Tensor) -> Result<Option<Tensor>> {
        self.w_neighbor
            .as_ref()
            .map(|w| h.matmul(&w.t()?))
            .transpose()
    }

    /// The layer's output for nodes with states `h` (B, d_in) and the sum of their neighbours'
    /// messages (B, d_out), before the activation.
    ///
    /// `degree` is the number of neighbours of these nodes and `neighbor_degree` that of the
    /// (training) nodes they hear from: GCN normalises each edge by 1/sqrt of both plus one.
    pub fn combine(
        &self,
        h: &Tensor,
        message_sum: Option<&Tensor>,
        degree: usize,
        neighbor_degree: usize,
    ) -> Result<Tensor> {
        let own = h.matmul(&self.w_self.t()?)?;
        let out = match (self.kind, message_sum) {
            (LayerKind::Wl, Some(m)) => match self.aggregation {
                Aggregation::Sum => (own + m)?,
                Aggregation::Mean => (own + (m / degree.max(1) as f64)?)?,
            },
            (LayerKind::Gcn, Some(m)) => {
                let d_self = (degree + 1) as f64;
                let d_edge = (d_self * (neighbor_degree + 1) as f64).sqrt();
                ((own / d_self)? + (m / d_edge)?)?
            }
            (LayerKind::Mlp, _) => own,
            (_, None) => candle_core::bail!("{} layer needs neighbour messages", self.kind),
        };
        out.broadcast_add(&self.bias)
    }
}

/// Who each node hears from: k neighbour indices per node, or the same as a dense matrix.
#[derive(Debug, Clone)]
pub enum Adjacency {
    /// (B * k) u32 indices into the message rows, k per node.
    Lists {
        /// The indices.
        indices: Tensor,
        /// Neighbours per node.
        k: usize,
    },
    /// (B, N) f32 with A[i, j] = 1 when node i hears from node j; every row sums to `k`.
    ///
    /// For training graphs of up to a few thousand nodes one matrix product (and its
    /// transpose in the backward pass) is several times faster than gathering rows.
    Dense {
        /// The matrix.
        matrix: Tensor,
        /// Neighbours per node.
        k: usize,
    },
}

impl Adjacency {
    /// The training graph's adjacency: dense up to 8192 nodes (a 256 MiB matrix, one product
    /// per layer), lists beyond.
    pub fn for_training(neighbors: &[u32], k: usize, n: usize) -> Result<Self> {
        if n <= 8192 {
            Self::dense(neighbors, k, n)
        } else {
            Ok(Self::Lists {
                indices: Tensor::from_slice(neighbors, neighbors.len(), &candle_core::Device::Cpu)?,
                k,
            })
        }
    }

    /// Dense form of k-neighbour lists over `n` source nodes.
    pub fn dense(indices: &[u32], k: usize, n: usize) -> Result<Self> {
        let rows = indices.len() / k.max(1);
        let mut a = vec![0f32; rows * n];
        for (i, chunk) in indices.chunks_exact(k.max(1)).enumerate() {
            for &j in chunk {
                a[i * n + j as usize] += 1.0;
            }
        }
        Ok(Adjacency::Dense {
            matrix: Tensor::from_vec(a, (rows, n), &candle_core::Device::Cpu)?,
            k,
        })
    }

    /// Neighbours per node.
    pub fn k(&self) -> usize {
        match self {
            Adjacency::Lists { k, .. } | Adjacency::Dense { k, .. } => *k,
        }
    }

    /// For each node, the sum of its neighbours' messages: (N, d) -> (B, d).
    pub fn sum(&self, messages: &Tensor) -> Result<Tensor> {
        match self {
            Adjacency::Lists { indices, k } => {
                let d = messages.dim(1)?;
                let b = indices.dim(0)? / (*k).max(1);
                messages
                    .index_select(indices, 0)?
                    .reshape((b, *k, d))?
                    .sum(1)
            }
            Adjacency::Dense { matrix, .. } => matrix.matmul(messages),
        }
    }
}
