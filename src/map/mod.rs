//! The map artifact: a trained model and the training set it queries, in one directory
//! (`manifest.json` + `map.safetensors`), and `localize`, the one code path from a query's
//! features to its pose, shared by evaluation and serving.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::Deserialize;

use crate::backbone::BackboneKind;
use crate::graph::Neighborhoods;
use crate::index::{ExactIndex, IndexError, Neighbor, Precision};
use crate::model::layers::Adjacency;
use crate::model::{GraphPose, GraphPoseConfig, LayerKind, NodePose, NodePoseConfig};
use crate::pose::{Pose, PoseError};

pub mod calibrate;
pub mod lease;
pub mod localize;
pub mod manifest;
pub mod points;
pub mod projection;
pub mod storage;
pub mod update;
pub mod verdict;
pub mod views;

/// Versions of a map's tensors kept on disk after a save over it (the newest included): a
/// replica that read the previous manifest still finds its tensors for two more commits.
pub const KEEP_VERSIONS: usize = 3;

pub use calibrate::Covariance;
pub use localize::{Answer, Coarse, Evidence, Query, QueryOptions, Status, Timings};
pub use manifest::{
    FORMAT_VERSION, GeometrySpec, GraphPoseSpec, HistoryEntry, MANIFEST_FILE, Manifest,
    OLDEST_FORMAT_VERSION, RefineSettings, TENSORS_FILE, TrainConfig, TrainingSummary,
};
pub use points::MapPoints;
pub use storage::Residency;
pub use update::{NewImage, UpdateReport};

/// One network's parameters by checkpoint name (`layers.0.lin_rel.weight` ...).
pub type Parameters = HashMap<String, Tensor>;

/// Why a map could not be saved, loaded or queried.
#[derive(Debug, thiserror::Error)]
pub enum MapError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The manifest is not valid JSON of the expected shape.
    #[error("{path}: bad manifest: {source}")]
    Manifest {
        /// The manifest.
        path: PathBuf,
        /// Why.
        source: serde_json::Error,
    },
    /// The map was written in a format version this build does not read.
    #[error("{path}: map format version {found}, this build reads versions {oldest} to {expected}")]
    Version {
        /// The manifest.
        path: PathBuf,
        /// Version in the file.
        found: u32,
        /// Newest version this build reads.
        expected: u32,
        /// Oldest version this build reads.
        oldest: u32,
    },
    /// The geometric map is missing, malformed or inconsistent with the manifest.
    #[error("{path}: {source}")]
    Points {
        /// The tensor file.
        path: PathBuf,
        /// Why.
        source: points::PointsError,
    },
    /// The backbone weights given differ from those the map was trained with.
    #[error(
        "{path}: the map was built with {backbone} weights {map}, but the weights given hash to {given}"
    )]
    WeightsMismatch {
        /// The manifest.
        path: PathBuf,
        /// The backbone.
        backbone: BackboneKind,
        /// Hash recorded in the map.
        map: String,
        /// Hash of the weights given.
        given: String,
    },
    /// The tensors are missing, malformed or inconsistent with the manifest.
    #[error("{path}: {source}")]
    Tensors {
        /// The tensor file.
        path: PathBuf,
        /// Why.
        source: candle_core::Error,
    },
    /// The tensor file is not the one the manifest was written with (truncated, bit-flipped,
    /// or replaced).
    #[error(
        "{path}: corrupt map: its SHA-256 is {found}, the manifest recorded {expected} (truncated, damaged or replaced file)"
    )]
    Corrupt {
        /// The tensor file.
        path: PathBuf,
        /// Checksum recorded in the manifest.
        expected: String,
        /// Checksum of the file as read.
        found: String,
    },
    /// A query's K is out of range.
    #[error("k must be between 1 and {max}, got {k}")]
    BadK {
        /// Requested.
        k: usize,
        /// Largest allowed (the number of training images).
        max: usize,
    },
    /// Searching the training features failed (a query of the wrong dimension, for instance).
    #[error(transparent)]
    Index(#[from] IndexError),
    /// The model produced no valid pose.
    #[error("the model produced an invalid pose: {0}")]
    Pose(#[from] PoseError),
    /// A graph-pose map was queried without the query's feature-map cells.
    #[error("a graph-pose map needs each query's feature-map cells ({cells} x {dim} values)")]
    NeedsCells {
        /// Cells per image.
        cells: usize,
        /// Values per cell.
        dim: usize,
    },
    /// The model failed.
    #[error("model error: {0}")]
    Model(#[from] candle_core::Error),
}

/// One localized query.
#[derive(Debug, Clone, PartialEq)]
pub struct Localization {
    /// The predicted camera-to-world pose.
    pub pose: Pose,
    /// The query's neighbours among the training images, nearest first.
    pub neighbors: Vec<Neighbor>,
    /// How much the ensemble's members disagree: RMS distance of their positions from the
    /// answer, metres (0 for a single model).
    pub spread_m: f64,
}

/// One network of the map's ensemble, with its cached training-node messages.
struct Member {
    model: NodePose,
    tensors: HashMap<String, Tensor>,
    /// Per layer, the training nodes' messages (empty for the graph-free baseline).
    cache: Vec<Tensor>,
}

/// One graph-pose network of the map's ensemble.
struct CellMember {
    model: GraphPose,
    tensors: HashMap<String, Tensor>,
}

/// A loaded (or freshly trained) map.
pub struct Map {
    /// The manifest.
    pub manifest: Manifest,
    /// Node-pose networks (empty in a graph-pose map).
    members: Vec<Member>,
    /// Graph-pose networks (empty in a node-pose map).
    cell_members: Vec<CellMember>,
    /// Standardisation of graph-pose cells, stored: the training cells are not.
    cell_standardize: Option<crate::model::Standardize>,
    mlp: Vec<Member>,
    index: Arc<ExactIndex>,
    poses: Vec<Pose>,
    frame_ids: Vec<String>,
    neighbors: Vec<u32>,
    standardize: Option<crate::model::Standardize>,
    hnsw: Option<crate::index::HnswIndex>,
    /// The stored search graph read at load (`search.hnsw`), until [`Map::use_hnsw`] takes it.
    stored_hnsw: Option<Vec<u8>>,
    version: String,
    /// The geometric map, when the map has one.
    points: Option<MapPoints>,
    /// The training poses, searchable by pose (views near an estimated pose).
    views: views::ViewIndex,
}

/// Flushes a written file to the disk, so a rename that follows never names a file whose
/// bytes a crash could still lose.
fn sync_file(path: &Path) -> Result<(), MapError> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(|source| MapError::Io {
            path: path.to_path_buf(),
            source,
        })
}

fn model_from(
    tensors: &HashMap<String, Tensor>,
    config: NodePoseConfig,
) -> candle_core::Result<NodePose> {
    NodePose::new(
        config,
        VarBuilder::from_tensors(tensors.clone(), DType::F32, &Device::Cpu),
    )
}

impl Map {
    /// Assembles a map from the trained ensembles' parameters and the training data; computes
    /// the cached training-node messages.
    pub fn new(
        manifest: Manifest,
        gnn: Vec<Parameters>,
        mlp: Vec<Parameters>,
        features: Vec<f32>,
        poses: Vec<Pose>,
        frame_ids: Vec<String>,
        graph: &Neighborhoods,
    ) -> Result<Self, MapError> {
        Self::assemble(
            manifest,
            gnn,
            mlp,
            features,
            poses,
            frame_ids,
            graph.indices.clone(),
            None,
            None,
            None,
        )
    }

    /// Assembles a graph-pose map: the graph-pose ensemble, the mlp baseline over pooled
    /// features, the training set (searched for the confidence and the neighbours returned),
    /// and the cells' standardisation.
    #[allow(clippy::too_many_arguments)]
    pub fn new_graph_pose(
        manifest: Manifest,
        nets: Vec<Parameters>,
        mlp: Vec<Parameters>,
        features: Vec<f32>,
        poses: Vec<Pose>,
        frame_ids: Vec<String>,
        graph: &Neighborhoods,
        cell_standardize: Option<crate::model::Standardize>,
    ) -> Result<Self, MapError> {
        Self::assemble(
            manifest,
            nets,
            mlp,
            features,
            poses,
            frame_ids,
            graph.indices.clone(),
            None,
            cell_standardize,
            None,
        )
    }

    #[allow(clippy::too_many_arguments)]
    fn assemble(
        manifest: Manifest,
        model_tensors: Vec<HashMap<String, Tensor>>,
        mlp_tensors: Vec<HashMap<String, Tensor>>,
        features: Vec<f32>,
        poses: Vec<Pose>,
        frame_ids: Vec<String>,
        neighbors: Vec<u32>,
        caches: Option<Vec<Vec<Tensor>>>,
        cell_standardize: Option<crate::model::Standardize>,
        standardize: Option<crate::model::Standardize>,
    ) -> Result<Self, MapError> {
        if model_tensors.is_empty() || model_tensors.len() != mlp_tensors.len() {
            return Err(MapError::Model(candle_core::Error::Msg(format!(
                "{} GNN and {} baseline networks; both need the same, non-zero count",
                model_tensors.len(),
                mlp_tensors.len()
            ))));
        }
        let config = |kind| NodePoseConfig {
            kind,
            aggregation: manifest.train.aggregation,
            input_dim: manifest.input_dim,
            hidden: manifest.train.hidden.clone(),
        };
        let index = ExactIndex::new(features, manifest.input_dim)?;
        let n = index.len();
        if poses.len() != n || frame_ids.len() != n || neighbors.len() != n * manifest.k {
            return Err(MapError::Model(candle_core::Error::Msg(format!(
                "{n} training features but {} poses, {} frame ids, {} neighbour entries",
                poses.len(),
                frame_ids.len(),
                neighbors.len()
            ))));
        }
        // The statistics the networks were trained with: fitted on the training features, or
        // kept from the map's first version once images were added or removed (the frozen
        // networks expect the same inputs).
        let standardize = manifest.train.standardize.then(|| {
            standardize.unwrap_or_else(|| {
                crate::model::Standardize::fit(&index.data(), manifest.input_dim)
            })
        });
        let mut caches = caches.map(Vec::into_iter);
        let mut members = Vec::with_capacity(model_tensors.len());
        let mut cell_members = Vec::new();
        // One family's networks: a graph-pose map's tensors build GraphPose members, a
        // node-pose map's NodePose members with their cached messages.
        let node_tensors = match manifest.graph_pose {
            Some(spec) => {
                let config = GraphPoseConfig {
                    kind: manifest.train.kind,
                    aggregation: manifest.train.aggregation,
                    input_dim: manifest.input_dim,
                    hidden: manifest.train.hidden.clone(),
                    k: spec.k,
                    readout: spec.readout,
                };
                for tensors in model_tensors {
                    let vb = VarBuilder::from_tensors(tensors.clone(), DType::F32, &Device::Cpu);
                    cell_members.push(CellMember {
                        model: GraphPose::new(config.clone(), vb)?,
                        tensors,
                    });
                }
                Vec::new()
            }
            None => model_tensors,
        };
        for tensors in node_tensors {
            let model = model_from(&tensors, config(manifest.train.kind))?;
            let cache = match caches.as_mut().and_then(Iterator::next) {
                Some(c) => c,
                None => {
                    let input = match &standardize {
                        Some(s) => s.apply(&index.data()),
                        None => index.data().to_vec(),
                    };
                    let x = Tensor::from_slice(&input, (n, manifest.input_dim), &Device::Cpu)?;
                    let adjacency = Adjacency::for_training(&neighbors, manifest.k, n)?;
                    model.training_messages(&x, &adjacency)?
                }
            };
            members.push(Member {
                model,
                tensors,
                cache,
            });
        }
        let empty = Tensor::zeros((0, 0), DType::F32, &Device::Cpu)?;
        let mlp = mlp_tensors
            .into_iter()
            .map(|tensors| {
                Ok(Member {
                    model: model_from(&tensors, config(LayerKind::Mlp))?,
                    tensors,
                    cache: vec![empty.clone(); manifest.train.hidden.len()],
                })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            manifest,
            members,
            cell_members,
            cell_standardize,
            mlp,
            index: Arc::new(index),
            views: views::ViewIndex::new(&poses),
            poses,
            frame_ids,
            neighbors,
            standardize,
            hnsw: None,
            stored_hnsw: None,
            version: "unsaved".into(),
            points: None,
        })
    }

    /// The model's input for raw backbone features (standardised when the map says so).
    fn model_input(&self, features: &[f32]) -> Vec<f32> {
        match &self.standardize {
            Some(s) => s.apply(features),
            None => features.to_vec(),
        }
    }

    /// Attaches a geometric map (one entry per training image) and records it in the
    /// manifest.
    pub fn set_points(&mut self, points: MapPoints, spec: GeometrySpec) -> Result<(), MapError> {
        if points.images() != self.len() {
            return Err(MapError::Model(candle_core::Error::Msg(format!(
                "a geometric map of {} images for a map of {}",
                points.images(),
                self.len()
            ))));
        }
        self.manifest.geometry = Some(spec);
        self.points = Some(points);
        Ok(())
    }

    /// The training graph: K neighbour indices per training image, row-major.
    pub fn training_neighbors(&self) -> &[u32] {
        &self.neighbors
    }

    /// Each node-pose network's cached per-layer messages of the training nodes, as
    /// (rows x width) values (an empty entry for a layer that sends none).
    pub fn cached_messages(&self) -> Result<Vec<Vec<Vec<f32>>>, MapError> {
        self.members
            .iter()
            .map(|m| {
                m.cache
                    .iter()
                    .map(|t| Ok(t.flatten_all()?.to_vec1::<f32>()?))
                    .collect::<Result<Vec<_>, MapError>>()
            })
            .collect()
    }

    /// The training poses as a spatial index.
    pub fn views(&self) -> &views::ViewIndex {
        &self.views
    }

    /// The geometric map, when there is one.
    pub fn points(&self) -> Option<&MapPoints> {
        self.points.as_ref()
    }

    /// Number of training images.
    pub fn len(&self) -> usize {
        self.index.len()
    }

    /// True for a map without training images (never produced by training).
    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    /// Training poses, in training order.
    pub fn poses(&self) -> &[Pose] {
        &self.poses
    }

    /// Training frame ids, in training order.
    pub fn frame_ids(&self) -> &[String] {
        &self.frame_ids
    }

    /// The training features.
    pub fn index(&self) -> &ExactIndex {
        &self.index
    }

    /// Stores the training features at `precision` (f16 halves them); drops an HNSW graph,
    /// which the next [`Map::use_hnsw`] rebuilds over the converted rows.
    pub fn store_features(&mut self, precision: Precision) {
        // Without the graph's references the rows are ours alone: converted in place, no copy.
        self.hnsw = None;
        Arc::make_mut(&mut self.index).set_precision(precision);
    }

    /// Switches this map's search to an HNSW graph over its training features: the one stored
    /// with the map when it was built with `params`, else one built now (minutes at 10^5
    /// images). True when the stored graph was used.
    pub fn use_hnsw(&mut self, params: crate::index::HnswParams) -> bool {
        if let Some(bytes) = self.stored_hnsw.take() {
            if self.manifest.hnsw == Some(params) {
                match crate::index::HnswIndex::from_bytes(&bytes, &self.index, params) {
                    Ok(graph) => {
                        self.hnsw = Some(graph);
                        return true;
                    }
                    Err(e) => tracing::warn!("rebuilding the search graph: {e}"),
                }
            } else {
                tracing::warn!(
                    stored = ?self.manifest.hnsw,
                    asked = ?params,
                    "the map's stored search graph was built with other parameters: rebuilding"
                );
            }
        }
        self.hnsw = Some(crate::index::HnswIndex::build(&self.index, params));
        false
    }

    /// The search in use: `exact` or `hnsw`.
    pub fn search_kind(&self) -> &'static str {
        if self.hnsw.is_some() { "hnsw" } else { "exact" }
    }

    /// The first 16 hex digits of the SHA-256 of the map's tensor file (`unsaved` for a map
    /// that was never loaded from disk).
    pub fn version(&self) -> &str {
        &self.version
    }

    /// Writes the map into `dir` atomically: a sibling temporary directory, then a rename;
    /// over an existing map, [`KEEP_VERSIONS`] versions' tensors are kept.
    pub fn save(&self, dir: &Path) -> Result<(), MapError> {
        self.save_keeping(dir, KEEP_VERSIONS)
    }

    /// [`Map::save`] keeping the tensors of the `keep` most recent versions (the new one
    /// included) when saving over an existing map: a replica still loading or reading an
    /// earlier version finds its file for `keep - 1` more commits.
    pub fn save_keeping(&self, dir: &Path, keep: usize) -> Result<(), MapError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| MapError::Io { path, source }
        };
        let parent = dir
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        std::fs::create_dir_all(parent).map_err(io(parent))?;
        let name = dir.file_name().and_then(|n| n.to_str()).unwrap_or("map");
        let tmp = parent.join(format!(".{name}.partial-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&tmp);
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;

        let mut tensors: HashMap<String, Tensor> = HashMap::new();
        for (i, m) in self.members.iter().enumerate() {
            for (k, v) in &m.tensors {
                tensors.insert(format!("model.{i}.{k}"), v.clone());
            }
            for (l, c) in m.cache.iter().enumerate() {
                tensors.insert(format!("cache.{i}.layer{l}"), c.clone());
            }
        }
        for (i, m) in self.cell_members.iter().enumerate() {
            for (k, v) in &m.tensors {
                tensors.insert(format!("model.{i}.{k}"), v.clone());
            }
        }
        for (i, m) in self.mlp.iter().enumerate() {
            for (k, v) in &m.tensors {
                tensors.insert(format!("baseline_mlp.{i}.{k}"), v.clone());
            }
        }
        let n = self.len();
        let dev = Device::Cpu;
        if let Some(s) = &self.cell_standardize {
            let (mean, inv_std) = s.parts();
            tensors.insert(
                "cells.mean".into(),
                Tensor::from_slice(mean, mean.len(), &dev)?,
            );
            tensors.insert(
                "cells.inv_std".into(),
                Tensor::from_slice(inv_std, inv_std.len(), &dev)?,
            );
        }
        if let Some(s) = &self.standardize {
            let (mean, inv_std) = s.parts();
            tensors.insert(
                "train.mean".into(),
                Tensor::from_slice(mean, mean.len(), &dev)?,
            );
            tensors.insert(
                "train.inv_std".into(),
                Tensor::from_slice(inv_std, inv_std.len(), &dev)?,
            );
        }
        tensors.insert(
            "train.features".into(),
            Tensor::from_slice(&self.index.data(), (n, self.index.dim()), &dev)?,
        );
        let poses: Vec<f64> = self
            .poses
            .iter()
            .flat_map(|p| p.position.into_iter().chain(p.rotation))
            .collect();
        tensors.insert("train.poses".into(), Tensor::from_vec(poses, (n, 7), &dev)?);
        tensors.insert(
            "train.neighbors".into(),
            Tensor::from_slice(&self.neighbors, self.neighbors.len(), &dev)?,
        );
        let ids = self.frame_ids.join("\n").into_bytes();
        let ids_len = ids.len();
        tensors.insert(
            "train.frame_ids".into(),
            Tensor::from_vec(ids, ids_len, &dev)?,
        );
        // The search graph goes with the version it indexes: a replica loads it instead of
        // building it (minutes at 10^5 images).
        let graph = match (&self.hnsw, &self.stored_hnsw) {
            (Some(g), _) => Some((g.params(), g.to_bytes()?)),
            (None, Some(bytes)) => self.manifest.hnsw.map(|p| (p, bytes.clone())),
            (None, None) => None,
        };
        let hnsw = graph.as_ref().map(|(p, _)| *p);
        if let Some((_, bytes)) = graph {
            let len = bytes.len();
            tensors.insert("search.hnsw".into(), Tensor::from_vec(bytes, len, &dev)?);
        }
        let mut tensors: Vec<(String, storage::Stored<'_>)> = tensors
            .into_iter()
            .map(|(k, t)| (k, storage::Stored::Tensor(t)))
            .collect();
        if let Some(points) = &self.points {
            tensors.extend(points.stored()?);
        }
        if dir.join(MANIFEST_FILE).is_file() {
            let _ = std::fs::remove_dir_all(&tmp);
            return self.save_over(dir, &tensors, keep, hnsw);
        }
        let tensor_path = tmp.join(TENSORS_FILE);
        storage::write(&tensors, &tensor_path).map_err(|source| MapError::Tensors {
            path: tensor_path.clone(),
            source,
        })?;
        // The checksum of the bytes as written, so `load` can tell a damaged file from this one.
        let written = crate::weights::file_sha256(&tensor_path).map_err(io(&tensor_path))?;
        let manifest = Manifest {
            tensors_sha256: Some(written),
            tensors_file: None,
            previous_tensors_files: Vec::new(),
            hnsw,
            ..self.manifest.clone()
        };
        let manifest_path = tmp.join(MANIFEST_FILE);
        let json =
            serde_json::to_string_pretty(&manifest).map_err(|source| MapError::Manifest {
                path: manifest_path.clone(),
                source,
            })?;
        std::fs::write(&manifest_path, json).map_err(io(&manifest_path))?;

        if dir.exists() {
            let old = parent.join(format!(".{name}.old-{}", std::process::id()));
            std::fs::rename(dir, &old).map_err(io(dir))?;
            std::fs::rename(&tmp, dir).map_err(io(dir))?;
            let _ = std::fs::remove_dir_all(&old);
        } else {
            std::fs::rename(&tmp, dir).map_err(io(dir))?;
        }
        Ok(())
    }

    /// Replaces the map in `dir`, which holds one: the tensors under a new name first, then
    /// the manifest by a rename, the one step that commits the new version; the previous
    /// tensors are deleted after it. A crash before the rename leaves the previous version
    /// whole and served (and a stray file the next save removes).
    fn save_over(
        &self,
        dir: &Path,
        tensors: &[(String, storage::Stored<'_>)],
        keep: usize,
        hnsw: Option<crate::index::HnswParams>,
    ) -> Result<(), MapError> {
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| MapError::Io { path, source }
        };
        let partial = dir.join(format!(".tensors.partial-{}", std::process::id()));
        storage::write(tensors, &partial).map_err(|source| MapError::Tensors {
            path: partial.clone(),
            source,
        })?;
        let sha = crate::weights::file_sha256(&partial).map_err(io(&partial))?;
        sync_file(&partial)?;
        let name = format!("map-{}.safetensors", &sha[..16]);
        let final_path = dir.join(&name);
        std::fs::rename(&partial, &final_path).map_err(io(&final_path))?;
        // The versions kept: what the committed manifest names now and kept before it, newest
        // first, `keep - 1` of them (a file written by a save that died before its commit was
        // never named, so it is not kept).
        let committed = Self::read_manifest(dir).ok();
        let mut previous: Vec<String> = committed
            .map(|m| {
                std::iter::once(m.tensors_file.unwrap_or_else(|| TENSORS_FILE.to_string()))
                    .chain(m.previous_tensors_files)
                    .collect()
            })
            .unwrap_or_default();
        previous.retain(|f| *f != name);
        previous.dedup();
        previous.truncate(keep.saturating_sub(1));
        let manifest = Manifest {
            tensors_sha256: Some(sha),
            tensors_file: Some(name.clone()),
            previous_tensors_files: previous.clone(),
            hnsw,
            ..self.manifest.clone()
        };
        let manifest_tmp = dir.join(format!(".manifest.partial-{}", std::process::id()));
        let json =
            serde_json::to_string_pretty(&manifest).map_err(|source| MapError::Manifest {
                path: manifest_tmp.clone(),
                source,
            })?;
        std::fs::write(&manifest_tmp, json).map_err(io(&manifest_tmp))?;
        sync_file(&manifest_tmp)?;
        // Fault injection for the crash test: a pause with the new tensors written and the
        // manifest not yet replaced, so a test can kill the process there.
        if let Some(ms) = std::env::var("POSEGNN_TEST_PAUSE_BEFORE_COMMIT_MS")
            .ok()
            .and_then(|v| v.parse::<u64>().ok())
        {
            std::thread::sleep(std::time::Duration::from_millis(ms));
        }
        let manifest_path = dir.join(MANIFEST_FILE);
        std::fs::rename(&manifest_tmp, &manifest_path).map_err(io(&manifest_path))?;
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
        // Retention: the committed tensors and the kept previous ones stay; older versions and
        // leftovers of saves that died before their commit go (one writer holds the map's lease,
        // map::lease, so nothing else is being written here).
        if let Ok(entries) = std::fs::read_dir(dir) {
            for e in entries.flatten() {
                let file = e.file_name().to_string_lossy().to_string();
                let stale =
                    (file.ends_with(".safetensors") && file != name && !previous.contains(&file))
                        || file.starts_with(".tensors.partial-")
                        || file.starts_with(".manifest.partial-");
                if stale {
                    let _ = std::fs::remove_file(e.path());
                }
            }
        }
        Ok(())
    }

    /// Reads a map's manifest alone.
    pub fn read_manifest(dir: &Path) -> Result<Manifest, MapError> {
        let path = dir.join(MANIFEST_FILE);
        let text = std::fs::read_to_string(&path).map_err(|source| MapError::Io {
            path: path.clone(),
            source,
        })?;
        // The version is checked before the rest, so a newer layout gets the right message.
        #[derive(Deserialize)]
        struct Version {
            format_version: u32,
        }
        let version: Version =
            serde_json::from_str(&text).map_err(|source| MapError::Manifest {
                path: path.clone(),
                source,
            })?;
        if !(OLDEST_FORMAT_VERSION..=FORMAT_VERSION).contains(&version.format_version) {
            return Err(MapError::Version {
                path,
                found: version.format_version,
                expected: FORMAT_VERSION,
                oldest: OLDEST_FORMAT_VERSION,
            });
        }
        serde_json::from_str(&text).map_err(|source| MapError::Manifest { path, source })
    }

    /// Loads a map; with `weights_sha256`, refuses a map built with other backbone weights.
    /// Its geometry's big arrays stay in the memory-mapped tensor file ([`Residency::Mapped`]).
    pub fn load(dir: &Path, weights_sha256: Option<&str>) -> Result<Self, MapError> {
        Self::load_with(dir, weights_sha256, Residency::Mapped)
    }

    /// [`Map::load`], with the geometry's big arrays where `residency` says.
    pub fn load_with(
        dir: &Path,
        weights_sha256: Option<&str>,
        residency: Residency,
    ) -> Result<Self, MapError> {
        let manifest = Self::read_manifest(dir)?;
        if let Some(given) = weights_sha256
            && given != manifest.weights_sha256
        {
            return Err(MapError::WeightsMismatch {
                path: dir.join(MANIFEST_FILE),
                backbone: manifest.backbone,
                map: manifest.weights_sha256.clone(),
                given: given.to_string(),
            });
        }
        let path = dir.join(manifest.tensors_file.as_deref().unwrap_or(TENSORS_FILE));
        let bad = |source| MapError::Tensors {
            path: path.clone(),
            source,
        };
        let io_err = |source| MapError::Io {
            path: path.clone(),
            source,
        };
        let file = storage::MappedFile::open(&path).map_err(io_err)?;
        // The checksum through read(), not the mapping: the pages it reads go to the page
        // cache without becoming this process's resident memory. It reads every byte: ~1 s per
        // GB on a Zen 3 core (10.5 GB at 10^5 images: ~10 s of a 23 s load).
        let started = std::time::Instant::now();
        let digest = crate::weights::file_sha256(&path).map_err(io_err)?;
        tracing::debug!(
            path = %path.display(),
            mib = file.bytes().len() >> 20,
            seconds = started.elapsed().as_secs_f64(),
            "tensor file checksum"
        );
        let verified = match &manifest.tensors_sha256 {
            Some(expected) if *expected != digest => {
                return Err(MapError::Corrupt {
                    path,
                    expected: expected.clone(),
                    found: digest,
                });
            }
            Some(_) => true,
            None => false,
        };
        let version: String = digest.chars().take(16).collect();
        let parsed = safetensors::SafeTensors::deserialize(file.bytes())
            .map_err(|e| bad(candle_core::Error::Msg(format!("safetensors: {e}"))))?;
        let base = file.bytes().as_ptr() as usize;
        let mut tensors = HashMap::new();
        let mut mapped = HashMap::new();
        for (name, view) in parsed.iter() {
            let dtype = match view.dtype() {
                safetensors::Dtype::F32 => Some(DType::F32),
                safetensors::Dtype::F16 => Some(DType::F16),
                safetensors::Dtype::U8 => Some(DType::U8),
                _ => None,
            };
            match dtype {
                Some(dtype)
                    if residency == Residency::Mapped && points::MAPPED_TENSORS.contains(&name) =>
                {
                    let start = view.data().as_ptr() as usize - base;
                    mapped.insert(
                        name.to_string(),
                        points::MappedTensor {
                            range: start..start + view.data().len(),
                            dtype,
                            shape: view.shape().to_vec(),
                        },
                    );
                }
                _ => {
                    use candle_core::safetensors::Load;
                    tensors.insert(name.to_string(), view.load(&Device::Cpu).map_err(bad)?);
                }
            }
        }
        drop(parsed);
        // What was read through the mapping is copied now: not this process's memory any more.
        file.release_pages().map_err(io_err)?;
        let stored_hnsw = match tensors.remove("search.hnsw") {
            Some(t) if manifest.hnsw.is_some() => Some(t.to_vec1::<u8>().map_err(bad)?),
            _ => None,
        };
        let mut take = |name: &str| {
            tensors
                .remove(name)
                .ok_or_else(|| bad(candle_core::Error::Msg(format!("missing tensor {name}"))))
        };
        let features = take("train.features")?
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(bad)?;
        let raw_poses = take("train.poses")?.to_vec2::<f64>().map_err(bad)?;
        let neighbors = take("train.neighbors")?.to_vec1::<u32>().map_err(bad)?;
        let ids = take("train.frame_ids")?.to_vec1::<u8>().map_err(bad)?;
        let n_layers = manifest.train.hidden.len();
        let graph_pose = manifest.graph_pose.is_some();
        let caches = if graph_pose {
            None
        } else {
            Some(
                (0..manifest.train.ensemble)
                    .map(|i| {
                        (0..n_layers)
                            .map(|l| take(&format!("cache.{i}.layer{l}")))
                            .collect::<Result<Vec<_>, _>>()
                    })
                    .collect::<Result<Vec<_>, _>>()?,
            )
        };
        let cell_standardize = if graph_pose && manifest.train.standardize {
            let mean = take("cells.mean")?.to_vec1::<f32>().map_err(bad)?;
            let inv_std = take("cells.inv_std")?.to_vec1::<f32>().map_err(bad)?;
            if mean.len() != manifest.input_dim || inv_std.len() != manifest.input_dim {
                return Err(bad(candle_core::Error::Msg(format!(
                    "cell statistics of {} values for features of {}",
                    mean.len(),
                    manifest.input_dim
                ))));
            }
            Some(crate::model::Standardize::from_parts(mean, inv_std))
        } else {
            None
        };
        let standardize = match (
            tensors.remove("train.mean"),
            tensors.remove("train.inv_std"),
        ) {
            (Some(mean), Some(inv_std)) => {
                let mean = mean.to_vec1::<f32>().map_err(bad)?;
                let inv_std = inv_std.to_vec1::<f32>().map_err(bad)?;
                if mean.len() != manifest.input_dim || inv_std.len() != manifest.input_dim {
                    return Err(bad(candle_core::Error::Msg(format!(
                        "feature statistics of {} values for features of {}",
                        mean.len(),
                        manifest.input_dim
                    ))));
                }
                Some(crate::model::Standardize::from_parts(mean, inv_std))
            }
            _ => None,
        };
        let frame_ids: Vec<String> = String::from_utf8_lossy(&ids)
            .split('\n')
            .map(str::to_string)
            .collect();
        let poses = raw_poses
            .iter()
            .map(|r| match r[..] {
                [x, y, z, w, i, j, k] => Pose::new([x, y, z], [w, i, j, k]).map_err(MapError::from),
                _ => Err(bad(candle_core::Error::Msg(
                    "train.poses rows must have 7 values".into(),
                ))),
            })
            .collect::<Result<Vec<_>, _>>()?;
        let strip = |prefix: &str, tensors: &HashMap<String, Tensor>| -> HashMap<String, Tensor> {
            tensors
                .iter()
                .filter_map(|(k, v)| k.strip_prefix(prefix).map(|k| (k.to_string(), v.clone())))
                .collect()
        };
        let members = |prefix: &str| {
            (0..manifest.train.ensemble)
                .map(|i| strip(&format!("{prefix}.{i}."), &tensors))
                .collect::<Vec<_>>()
        };
        let model_tensors = members("model");
        let mlp_tensors = members("baseline_mlp");
        let geometry = manifest.geometry.clone();
        let n_images = features.len() / manifest.input_dim.max(1);
        let points = geometry
            .map(|g| {
                MapPoints::from_parts(
                    &mut tensors,
                    &mut mapped,
                    &file,
                    verified,
                    points::PointsSpec {
                        images: n_images,
                        camera: g.camera,
                        camera_to_pose: crate::geometry::Rigid::from_matrix(&g.camera_to_pose),
                        precision: g.descriptors,
                    },
                )
                .map_err(|source| MapError::Points {
                    path: path.clone(),
                    source,
                })
            })
            .transpose()?;
        let mut map = Self::assemble(
            manifest,
            model_tensors,
            mlp_tensors,
            features,
            poses,
            frame_ids,
            neighbors,
            caches,
            cell_standardize,
            standardize,
        )
        .map_err(|e| match e {
            MapError::Model(source) => bad(source),
            other => other,
        })?;
        map.version = version;
        map.points = points;
        map.stored_hnsw = stored_hnsw;
        Ok(map)
    }

    fn resolve_k(&self, k: Option<usize>) -> Result<usize, MapError> {
        let k = k.unwrap_or(self.manifest.k);
        if k == 0 || k > self.len() {
            return Err(MapError::BadK { k, max: self.len() });
        }
        Ok(k)
    }

    /// The ensemble's answer per query: the mean position, the mean of the sign-aligned
    /// quaternions (normalised), and the members' spread.
    fn combine(preds: &[crate::model::PosePrediction]) -> Result<Vec<(Pose, f64)>, MapError> {
        let members = preds
            .iter()
            .map(|p| {
                Ok((
                    p.position.to_vec2::<f32>()?,
                    p.orientation.to_vec2::<f32>()?,
                ))
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let Some((first_p, first_q)) = members.first() else {
            return Ok(Vec::new());
        };
        let m = members.len() as f64;
        (0..first_p.len())
            .map(|b| {
                let mut position = [0f64; 3];
                let mut rotation = [0f64; 4];
                for (p, q) in &members {
                    // q and -q are one rotation: align each member with the first before summing.
                    let dot: f32 = q[b].iter().zip(&first_q[b]).map(|(u, v)| u * v).sum();
                    let sign = if dot < 0.0 { -1.0 } else { 1.0 };
                    for a in 0..3 {
                        position[a] += p[b][a] as f64 / m;
                    }
                    for a in 0..4 {
                        rotation[a] += sign * q[b][a] as f64;
                    }
                }
                let spread = (members
                    .iter()
                    .map(|(p, _)| {
                        (0..3)
                            .map(|a| (p[b][a] as f64 - position[a]).powi(2))
                            .sum::<f64>()
                    })
                    .sum::<f64>()
                    / m)
                    .sqrt();
                Ok((Pose::new(position, rotation)?, spread))
            })
            .collect()
    }

    /// The ensemble's answers paired with each query's neighbours.
    fn localizations(
        preds: &[crate::model::PosePrediction],
        neighbors: Vec<Vec<Neighbor>>,
    ) -> Result<Vec<Localization>, MapError> {
        Ok(Self::combine(preds)?
            .into_iter()
            .zip(neighbors)
            .map(|((pose, spread_m), neighbors)| Localization {
                pose,
                neighbors,
                spread_m,
            })
            .collect())
    }

    /// Whether queries need their feature-map cells (a graph-pose map): cells per image.
    pub fn cells_per_image(&self) -> Option<usize> {
        self.manifest.graph_pose.map(|g| g.cells)
    }

    /// The coarse answers of queries whose neighbours [`Map::search`] found, with their cells
    /// for a graph-pose map (the neighbours are what the answer's confidence is judged by in
    /// both families): the first half of [`Map::localize`].
    fn localize_query(
        &self,
        features: &[f32],
        cells: Option<&[f32]>,
        neighbors: Vec<Vec<Neighbor>>,
    ) -> Result<Vec<Localization>, MapError> {
        let Some(spec) = self.manifest.graph_pose else {
            return self.localize_with(features, neighbors);
        };
        let dim = self.manifest.input_dim;
        let b = neighbors.len();
        let need = MapError::NeedsCells {
            cells: spec.cells,
            dim,
        };
        let Some(cells) = cells else {
            return Err(need);
        };
        if b == 0 {
            return Ok(Vec::new());
        }
        if cells.len() != b * spec.cells * dim {
            return Err(need);
        }
        let adjacency: Vec<f32> = cells
            .chunks_exact(spec.cells * dim)
            .flat_map(|img| crate::model::graph_pose::cell_adjacency(img, dim, spec.k))
            .collect();
        let input = match &self.cell_standardize {
            Some(s) => s.apply(cells),
            None => cells.to_vec(),
        };
        let dev = Device::Cpu;
        let x = Tensor::from_vec(input, (b, spec.cells, dim), &dev)?;
        let a = Tensor::from_vec(adjacency, (b, spec.cells, spec.cells), &dev)?;
        let preds = self
            .cell_members
            .iter()
            .map(|m| m.model.forward(&x, &a, None))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Self::localizations(&preds, neighbors)
    }

    /// The `k` (default: the map's K) nearest training images of each query, nearest first, by
    /// the map's search (exact, or HNSW once [`Map::use_hnsw`] was called).
    pub fn search(
        &self,
        features: &[f32],
        k: Option<usize>,
    ) -> Result<Vec<Vec<Neighbor>>, MapError> {
        let k = self.resolve_k(k)?;
        let dim = self.index.dim();
        if dim == 0 || !features.len().is_multiple_of(dim) {
            return Err(IndexError::QueryDim {
                expected: dim,
                got: features.len() % dim.max(1),
            }
            .into());
        }
        Ok(features
            .chunks_exact(dim)
            .map(|q| match &self.hnsw {
                Some(h) => h.search(q, k),
                None => self.index.search(q, k, |_| false),
            })
            .collect::<Result<Vec<_>, _>>()?)
    }

    /// Node-pose answers of queries whose neighbours [`Map::search`] found (every query with
    /// the same K).
    fn localize_with(
        &self,
        features: &[f32],
        neighbors: Vec<Vec<Neighbor>>,
    ) -> Result<Vec<Localization>, MapError> {
        if let Some(spec) = self.manifest.graph_pose {
            return Err(MapError::NeedsCells {
                cells: spec.cells,
                dim: self.manifest.input_dim,
            });
        }
        let dim = self.index.dim();
        let b = neighbors.len();
        if b == 0 {
            return Ok(Vec::new());
        }
        let k = neighbors[0].len();
        if features.len() != b * dim || neighbors.iter().any(|n| n.len() != k) || k == 0 {
            return Err(MapError::Model(candle_core::Error::Msg(format!(
                "{} feature values for {b} queries of dimension {dim}, or uneven neighbour lists",
                features.len()
            ))));
        }
        let flat: Vec<u32> = neighbors
            .iter()
            .flat_map(|r| r.iter().map(|n| n.index as u32))
            .collect();
        let dev = Device::Cpu;
        let queries = Tensor::from_vec(self.model_input(features), (b, dim), &dev)?;
        let nb = Adjacency::Lists {
            indices: Tensor::from_slice(&flat, flat.len(), &dev)?,
            k,
        };
        let preds = self
            .members
            .iter()
            .map(|m| {
                m.model
                    .forward_query(&queries, &nb, &m.cache, self.manifest.k)
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Self::localizations(&preds, neighbors)
    }

    /// The retrieval baseline: the pose of the nearest training image.
    pub fn nearest_neighbor(&self, feature: &[f32]) -> Result<Localization, MapError> {
        let neighbors = self.index.search(feature, 1, |_| false)?;
        Ok(Localization {
            pose: self.poses[neighbors[0].index],
            neighbors,
            spread_m: 0.0,
        })
    }

    /// The graph-free baseline trained beside the GNN (same widths, heads and budget).
    pub fn mlp(&self, features: &[f32]) -> Result<Vec<Pose>, MapError> {
        let dim = self.index.dim();
        let b = features.len() / dim.max(1);
        let x = Tensor::from_vec(self.model_input(features), (b, dim), &Device::Cpu)?;
        let none = Adjacency::Lists {
            indices: Tensor::zeros(0, DType::U32, &Device::Cpu)?,
            k: 0,
        };
        let preds = self
            .mlp
            .iter()
            .map(|m| m.model.forward_query(&x, &none, &m.cache, self.manifest.k))
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self::combine(&preds)?.into_iter().map(|(p, _)| p).collect())
    }

    /// Runs the whole test graph explicitly — training nodes plus the queries, each query
    /// linked to its K nearest training images — and returns the queries' poses. Slow; it
    /// exists to prove that [`Map::localize`]'s cached path computes the same thing.
    pub fn localize_explicit(&self, features: &[f32]) -> Result<Vec<Pose>, MapError> {
        let dim = self.index.dim();
        let k = self.manifest.k;
        let n = self.len();
        let b = features.len() / dim;
        let mut all = self.model_input(&self.index.data());
        all.extend(self.model_input(features));
        let mut nb = self.neighbors.clone();
        for q in features.chunks_exact(dim) {
            nb.extend(
                self.index
                    .search(q, k, |_| false)?
                    .iter()
                    .map(|n| n.index as u32),
            );
        }
        let dev = Device::Cpu;
        let x = Tensor::from_slice(&all, (n + b, dim), &dev)?;
        let nb = Adjacency::Lists {
            indices: Tensor::from_slice(&nb, nb.len(), &dev)?,
            k,
        };
        let preds = self
            .members
            .iter()
            .map(|m| {
                let pred = m.model.forward_graph(&x, &nb, None)?;
                Ok(crate::model::PosePrediction {
                    position: pred.position.narrow(0, n, b)?,
                    orientation: pred.orientation.narrow(0, n, b)?,
                })
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self::combine(&preds)?.into_iter().map(|(p, _)| p).collect())
    }
}
