//! The node-pose model: every image is a node of the kNN graph; graph-conv layers
//! (input -> 256 -> 128 -> 64) and two heads regress each node's position and orientation.

use candle_core::{D, Result, Tensor};
use candle_nn::{Linear, Module, VarBuilder};
use serde::{Deserialize, Serialize};

use super::Dropout;
use super::layers::{Adjacency, Aggregation, GraphConv, LayerKind};

/// The paper's hidden sizes.
pub const HIDDEN: [usize; 3] = [256, 128, 64];

/// Shape of a node-pose model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NodePoseConfig {
    /// Layer kind.
    pub kind: LayerKind,
    /// Neighbour pooling of WL layers.
    pub aggregation: Aggregation,
    /// Input feature dimension (the backbone's).
    pub input_dim: usize,
    /// Hidden sizes of the graph-conv layers.
    pub hidden: Vec<usize>,
}

/// Position (B, 3) and unit quaternion (B, 4, w x y z) predictions.
#[derive(Debug, Clone)]
pub struct PosePrediction {
    /// Camera centre, metres.
    pub position: Tensor,
    /// Camera-to-world orientation, normalised.
    pub orientation: Tensor,
}

/// The position head's output and the orientation head's, normalised to a unit quaternion.
pub fn pose_heads(
    h: &Tensor,
    head_position: &Linear,
    head_orientation: &Linear,
) -> Result<PosePrediction> {
    let position = head_position.forward(h)?;
    let q = head_orientation.forward(h)?;
    // A small floor keeps the gradient finite for an all-zero output.
    let norm = (q.sqr()?.sum_keepdim(D::Minus1)? + 1e-12)?.sqrt()?;
    Ok(PosePrediction {
        position,
        orientation: q.broadcast_div(&norm)?,
    })
}

/// The node-pose GNN.
#[derive(Debug, Clone)]
pub struct NodePose {
    config: NodePoseConfig,
    layers: Vec<GraphConv>,
    head_position: Linear,
    head_orientation: Linear,
}

impl NodePose {
    /// Creates or loads the model's parameters under `vb` (`layers.L.*`, `head_position`,
    /// `head_orientation`).
    pub fn new(config: NodePoseConfig, vb: VarBuilder) -> Result<Self> {
        let mut layers = Vec::with_capacity(config.hidden.len());
        let mut d_in = config.input_dim;
        for (l, &d_out) in config.hidden.iter().enumerate() {
            let vb_l = vb.pp(format!("layers.{l}"));
            layers.push(GraphConv::new(
                config.kind,
                config.aggregation,
                d_in,
                d_out,
                vb_l,
            )?);
            d_in = d_out;
        }
        let head_position = candle_nn::linear(d_in, 3, vb.pp("head_position"))?;
        let head_orientation = candle_nn::linear(d_in, 4, vb.pp("head_orientation"))?;
        Ok(Self {
            config,
            layers,
            head_position,
            head_orientation,
        })
    }

    /// The model's shape.
    pub fn config(&self) -> &NodePoseConfig {
        &self.config
    }

    fn heads(&self, h: &Tensor) -> Result<PosePrediction> {
        pose_heads(h, &self.head_position, &self.head_orientation)
    }

    /// Runs the whole graph: `x` (N, D) node features, `adjacency` over the rows of `x`, every
    /// node with k neighbours. Dropout applies after each layer when given.
    pub fn forward_graph(
        &self,
        x: &Tensor,
        adjacency: &Adjacency,
        mut dropout: Option<&mut Dropout>,
    ) -> Result<PosePrediction> {
        let k = adjacency.k();
        let mut h = x.clone();
        for layer in &self.layers {
            let sum = layer.messages(&h)?.map(|m| adjacency.sum(&m)).transpose()?;
            h = layer.combine(&h, sum.as_ref(), k, k)?.relu()?;
            if let Some(d) = dropout.as_deref_mut() {
                h = d.apply(&h)?;
            }
        }
        self.heads(&h)
    }

    /// The training nodes' messages at every layer, for [`NodePose::forward_query`]: what a
    /// query hears from a training node does not depend on the query, so it is computed once.
    pub fn training_messages(&self, x: &Tensor, adjacency: &Adjacency) -> Result<Vec<Tensor>> {
        let k = adjacency.k();
        let mut h = x.clone();
        let mut cache = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            let messages = layer.messages(&h)?;
            let sum = messages.as_ref().map(|m| adjacency.sum(m)).transpose()?;
            h = layer.combine(&h, sum.as_ref(), k, k)?.relu()?;
            // MLP layers send nothing; an empty tensor keeps one entry per layer.
            cache.push(match messages {
                Some(m) => m,
                None => Tensor::zeros((0, 0), x.dtype(), x.device())?,
            });
        }
        Ok(cache)
    }

    /// Poses of B queries, each linked to k training nodes (`neighbors`) whose cached
    /// messages are `cache`; `train_k` is the training graph's K.
    pub fn forward_query(
        &self,
        queries: &Tensor,
        neighbors: &Adjacency,
        cache: &[Tensor],
        train_k: usize,
    ) -> Result<PosePrediction> {
        let k = neighbors.k();
        if cache.len() != self.layers.len() {
            candle_core::bail!(
                "{} cached layers for a {}-layer model",
                cache.len(),
                self.layers.len()
            );
        }
        let mut h = queries.clone();
        for (layer, messages) in self.layers.iter().zip(cache) {
            let sum = match self.config.kind {
                LayerKind::Mlp => None,
                _ => Some(neighbors.sum(messages)?),
            };
            h = layer.combine(&h, sum.as_ref(), k, train_k)?.relu()?;
        }
        self.heads(&h)
    }
}
