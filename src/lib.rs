//! posegnn: camera relocalization with graph neural networks over CNN image features.
//!
//! Data flows one way: [`image`] (decode, resize, normalise) -> [`backbone`] (pooled vector and
//! feature map) -> index / graph -> model -> pose. See ARCHITECTURE.md.

#![warn(missing_docs)]

pub mod backbone;
pub mod cli;
pub mod dataset;
pub mod demo;
pub mod eval;
pub mod geometry;
pub mod graph;
pub mod image;
pub mod index;
pub mod kernels;
pub mod local;
pub mod map;
pub mod metrics;
pub mod model;
pub mod pose;
pub mod progress;
pub mod ros2;
pub mod service;
pub mod train;
pub mod weights;
