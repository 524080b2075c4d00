//! The graph-pose model: each image is its own graph, the cells of its last feature map (7x7
//! at 224x224) the nodes, linked by kNN among themselves; the same graph-conv stack as
//! node-pose, a graph-level readout and the same heads regress the image's pose.

use std::str::FromStr;

use candle_core::{Result, Tensor};
use candle_nn::{Linear, VarBuilder};
use serde::{Deserialize, Serialize};

use super::Dropout;
use super::layers::{Aggregation, GraphConv, LayerKind};
use super::node_pose::{PosePrediction, pose_heads};

/// How node states become one graph state.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Readout {
    /// The mean over nodes.
    Mean,
    /// The per-channel maximum over nodes.
    Max,
}

impl FromStr for Readout {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "mean" => Ok(Readout::Mean),
            "max" => Ok(Readout::Max),
            _ => Err(format!("unknown readout '{s}': expected mean or max")),
        }
    }
}

/// Shape of a graph-pose model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GraphPoseConfig {
    /// Layer kind (`wl` or `gcn`; `mlp` ignores the edges).
    pub kind: LayerKind,
    /// Neighbour pooling of WL layers.
    pub aggregation: Aggregation,
    /// Node feature dimension (the backbone's channels).
    pub input_dim: usize,
    /// Hidden sizes of the graph-conv layers.
    pub hidden: Vec<usize>,
    /// Neighbours of each cell among the other cells of its image.
    pub k: usize,
    /// Graph-level readout.
    pub readout: Readout,
}

/// The graph-pose GNN.
#[derive(Debug, Clone)]
pub struct GraphPose {
    config: GraphPoseConfig,
    layers: Vec<GraphConv>,
    head_position: Linear,
    head_orientation: Linear,
}

impl GraphPose {
    /// Creates or loads the parameters under `vb`: the same names as node-pose (`layers.L.*`,
    /// `head_position`, `head_orientation`).
    pub fn new(config: GraphPoseConfig, vb: VarBuilder) -> Result<Self> {
        let mut layers = Vec::with_capacity(config.hidden.len());
        let mut d_in = config.input_dim;
        for (l, &d_out) in config.hidden.iter().enumerate() {
            layers.push(GraphConv::new(
                config.kind,
                config.aggregation,
                d_in,
                d_out,
                vb.pp(format!("layers.{l}")),
            )?);
            d_in = d_out;
        }
        Ok(Self {
            head_position: candle_nn::linear(d_in, 3, vb.pp("head_position"))?,
            head_orientation: candle_nn::linear(d_in, 4, vb.pp("head_orientation"))?,
            layers,
            config,
        })
    }

    /// The model's shape.
    pub fn config(&self) -> &GraphPoseConfig {
        &self.config
    }

    /// Poses of B graphs: `x` (B, n, D) node features, `adjacency` (B, n, n) with
    /// A[b, i, j] = 1 when node i of graph b hears from node j (k per row).
    pub fn forward(
        &self,
        x: &Tensor,
        adjacency: &Tensor,
        mut dropout: Option<&mut Dropout>,
    ) -> Result<PosePrediction> {
        let (b, n, d) = x.dims3()?;
        let k = self.config.k;
        let mut h = x.reshape((b * n, d))?;
        for layer in &self.layers {
            // One batched product per layer: the graphs are small, dense and all the same size.
            let sum = match layer.messages(&h)? {
                Some(m) => {
                    let d_out = m.dim(1)?;
                    Some(
                        adjacency
                            .matmul(&m.reshape((b, n, d_out))?)?
                            .reshape((b * n, d_out))?,
                    )
                }
                None => None,
            };
            h = layer.combine(&h, sum.as_ref(), k, k)?.relu()?;
            if let Some(dr) = dropout.as_deref_mut() {
                h = dr.apply(&h)?;
            }
        }
        let d_last = h.dim(1)?;
        let h = h.reshape((b, n, d_last))?;
        let graph = match self.config.readout {
            Readout::Mean => h.mean(1)?,
            Readout::Max => h.max(1)?,
        };
        pose_heads(&graph, &self.head_position, &self.head_orientation)
    }
}

/// The kNN graph of one image's cells: `nodes` (n x dim, row-major), each linked to its `k`
/// nearest other cells by L2 distance (no self loops; ties by index). Row-major (n, n) 0/1.
pub fn cell_adjacency(nodes: &[f32], dim: usize, k: usize) -> Vec<f32> {
    let n = nodes.len() / dim.max(1);
    let k = k.min(n.saturating_sub(1));
    let mut a = vec![0f32; n * n];
    let row = |i: usize| &nodes[i * dim..(i + 1) * dim];
    let mut dist: Vec<(f32, usize)> = Vec::with_capacity(n);
    for i in 0..n {
        dist.clear();
        dist.extend((0..n).filter(|&j| j != i).map(|j| {
            let d: f32 = row(i)
                .iter()
                .zip(row(j))
                .map(|(a, b)| (a - b) * (a - b))
                .sum();
            (d, j)
        }));
        dist.sort_by(|x, y| x.0.total_cmp(&y.0).then(x.1.cmp(&y.1)));
        for &(_, j) in &dist[..k] {
            a[i * n + j] = 1.0;
        }
    }
    a
}

/// Channels-last cells of a (D, h, w) feature map: (h*w, D) row-major.
pub fn cells(feature_map: &Tensor) -> Result<Tensor> {
    let (d, h, w) = feature_map.dims3()?;
    feature_map.reshape((d, h * w))?.t()?.contiguous()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn cells_link_to_their_nearest_other_cells() {
        // Four cells on a line at 0, 1, 3, 7: with k = 1 each hears from its nearest other.
        let a = cell_adjacency(&[0.0, 1.0, 3.0, 7.0], 1, 1);
        let want = [
            0., 1., 0., 0., //
            1., 0., 0., 0., //
            0., 1., 0., 0., //
            0., 0., 1., 0.,
        ];
        assert_eq!(a, want);
        // k is capped at n - 1 and never includes the node itself.
        let full = cell_adjacency(&[0.0, 1.0, 3.0], 1, 10);
        assert_eq!(full, [0., 1., 1., 1., 0., 1., 1., 1., 0.]);
    }

    #[test]
    fn a_graph_s_pose_does_not_depend_on_the_order_of_its_cells() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let config = GraphPoseConfig {
            kind: LayerKind::Wl,
            aggregation: Aggregation::Mean,
            input_dim: 5,
            hidden: vec![8, 4],
            k: 2,
            readout: Readout::Mean,
        };
        let model = GraphPose::new(config, vb).unwrap();
        let nodes: Vec<f32> = (0..30).map(|i| ((i * 37 % 11) as f32).sin()).collect();
        let run = |nodes: &[f32]| {
            let a = cell_adjacency(nodes, 5, 2);
            let x = Tensor::from_slice(nodes, (1, 6, 5), &dev).unwrap();
            let a = Tensor::from_vec(a, (1, 6, 6), &dev).unwrap();
            model
                .forward(&x, &a, None)
                .unwrap()
                .position
                .to_vec2::<f32>()
                .unwrap()
        };
        let mut reversed = Vec::new();
        for c in nodes.chunks(5).rev() {
            reversed.extend_from_slice(c);
        }
        let (p, q) = (run(&nodes), run(&reversed));
        for (a, b) in p[0].iter().zip(&q[0]) {
            assert!((a - b).abs() < 1e-5, "{p:?} vs {q:?}");
        }
    }
}
