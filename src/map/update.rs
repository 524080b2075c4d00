//! Maps that grow: posed images added to or removed from a trained map without retraining.
//!
//! The node-pose GNN is inductive (a node's answer depends on its own features and its
//! neighbours'), and the geometric map is per image, so a new image only needs its features,
//! its place in the kNN graph, and its points. The networks and the input statistics they were
//! trained with never change here. The result is a new [`Map`]: the one being served is never
//! changed in place.
//!
//! Exactness: the neighbour lists are updated, not rebuilt, but the result is the graph a build
//! over the union would give (the same distances, the same (distance, index) order, the same
//! temporal exclusion read from the frame ids), and the cached messages are then computed from
//! those lists for every node: an N x K sparse product per layer (milliseconds at 10^3 nodes,
//! cheaper than tracking which K-hop neighbourhoods changed). `tests/update.rs` checks both
//! against a map assembled from the union.

use std::collections::HashSet;
use std::time::{Duration, Instant};

use super::{Map, MapError, manifest::HistoryEntry};
use crate::dataset::depth::DepthImage;
use crate::local::LocalFeatures;
use crate::pose::Pose;

/// One posed image to add, as the map's networks see it.
#[derive(Debug, Clone)]
pub struct NewImage {
    /// Its frame id (unique in the map; `seq-NN/frame-NNNNNN` gives the temporal exclusion
    /// its sequence and index).
    pub id: String,
    /// Camera-to-world pose in the map's frame and convention.
    pub pose: Pose,
    /// Pooled features of the map's backbone and weights.
    pub features: Vec<f32>,
    /// Its XFeat keypoints (needed when the map has geometry).
    pub local: Option<LocalFeatures>,
    /// Its depth aligned with the map's camera (a map with points from depth uses it; without
    /// it, or in a triangulated map, points come from matching the nearest map images).
    pub depth: Option<DepthImage>,
}

/// What an update did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct UpdateReport {
    /// Images added.
    pub added: usize,
    /// Images removed.
    pub removed: usize,
    /// Training images after the update.
    pub images: usize,
    /// Existing nodes whose neighbour list changed.
    pub neighborhoods_changed: usize,
    /// Geometric entries added (keypoints with a world point).
    pub points_added: usize,
    /// Neighbour search and list updates.
    pub neighbors_time: Duration,
    /// The cached messages (and the rest of the map's assembly).
    pub messages_time: Duration,
    /// Points of the added images.
    pub points_time: Duration,
}

/// Why an update was refused; nothing of it was applied.
#[derive(Debug, thiserror::Error)]
pub enum UpdateError {
    /// An image or id is unusable.
    #[error("{item}: {reason}")]
    Invalid {
        /// The frame id (or the position in the batch).
        item: String,
        /// What is wrong.
        reason: String,
    },
    /// The map cannot take it.
    #[error("{0}")]
    Unsupported(String),
    /// Building the new map failed.
    #[error(transparent)]
    Map(#[from] MapError),
}

impl From<crate::index::IndexError> for UpdateError {
    fn from(e: crate::index::IndexError) -> Self {
        Self::Map(MapError::Index(e))
    }
}

/// A frame id's sequence and index, as the dataset readers derive them (`seq-01/frame-000480`
/// -> `seq-01`, 480; Cambridge `seq1/frame00012.png` -> `seq1`, 12).
pub fn sequence_of(id: &str) -> (&str, Option<usize>) {
    let (sequence, name) = id.rsplit_once('/').unwrap_or(("", id));
    let index = name
        .trim_start_matches(|c: char| !c.is_ascii_digit())
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .and_then(|n| n.parse().ok());
    (sequence, index)
}

impl Map {
    /// Whether training node `i` may not have `j` as a neighbour (itself, or its own
    /// sequence's frames within the map's +-T).
    fn excluded(&self, ids: &[String], i: usize, j: usize) -> bool {
        if i == j {
            return true;
        }
        let t = self.manifest.exclude_adjacent;
        if t == 0 {
            return false;
        }
        let (a, b) = (sequence_of(&ids[i]), sequence_of(&ids[j]));
        match (a.1, b.1) {
            (Some(x), Some(y)) => a.0 == b.0 && x.abs_diff(y) <= t,
            _ => false,
        }
    }

    /// The map with `images` added, recorded in its history as done `by` (a token's name, or
    /// `cli`). All or nothing: any unusable image refuses the whole batch.
    pub fn add_images(
        &self,
        images: Vec<NewImage>,
        by: &str,
    ) -> Result<(Map, UpdateReport), UpdateError> {
        let dim = self.index.dim();
        let invalid = |item: &str, reason: String| UpdateError::Invalid {
            item: item.to_string(),
            reason,
        };
        if images.is_empty() {
            return Err(UpdateError::Unsupported("no images to add".into()));
        }
        let mut seen: HashSet<&str> = self.frame_ids.iter().map(String::as_str).collect();
        for img in &images {
            if img.id.is_empty() || img.id.contains('\n') {
                return Err(invalid(
                    &img.id,
                    "a frame id must be one non-empty line".into(),
                ));
            }
            if !seen.insert(&img.id) {
                return Err(invalid(
                    &img.id,
                    "the map already has (or the batch repeats) this frame id".into(),
                ));
            }
            if img.features.len() != dim || img.features.iter().any(|v| !v.is_finite()) {
                return Err(invalid(
                    &img.id,
                    format!(
                        "{} features, expected {dim} finite values",
                        img.features.len()
                    ),
                ));
            }
            if self.points.is_some() && img.local.is_none() {
                return Err(invalid(
                    &img.id,
                    "the map has geometry: keypoints are needed".into(),
                ));
            }
        }
        let mut report = UpdateReport {
            added: images.len(),
            ..Default::default()
        };

        // The geometric map first: it may refuse an image (a depth of the wrong size).
        let t = Instant::now();
        let points = match &self.points {
            None => None,
            Some(p) => {
                let mut p = p.clone();
                let from_depth = matches!(
                    self.manifest.geometry.as_ref().map(|g| g.source),
                    Some(super::points::PointSource::Depth { .. })
                );
                let mut poses = self.poses.clone();
                for img in &images {
                    let Some(local) = &img.local else { continue };
                    poses.push(img.pose);
                    let added = match (&img.depth, from_depth) {
                        (Some(depth), true) => p.push_from_depth(local, &img.pose, depth),
                        _ => {
                            // The map images nearest by pose, the earlier images of this batch
                            // included (the geometric map holds them already).
                            let near = super::points::nearest_views(&poses, poses.len() - 1, 5);
                            p.push_from_map(local, &img.pose, &near, 0.8, 4.0)
                        }
                    }
                    .map_err(|e| invalid(&img.id, e.to_string()))?;
                    report.points_added += added;
                }
                Some(p)
            }
        };
        report.points_time = t.elapsed();

        let t = Instant::now();
        let n_old = self.len();
        let mut features = self.index.data().to_vec();
        let mut poses = self.poses.clone();
        let mut ids = self.frame_ids.clone();
        for img in &images {
            features.extend_from_slice(&img.features);
            poses.push(img.pose);
            ids.push(img.id.clone());
        }
        let union = crate::index::ExactIndex::new(features.clone(), dim)?;
        let k = self.manifest.k;
        let n = union.len();
        let mut neighbors = Vec::with_capacity(n * k);
        // Old nodes: the K best of their current list and the new images, by (distance,
        // index) as a search over the union orders them.
        for i in 0..n_old {
            let row = union.row(i);
            let mut cand: Vec<(f32, usize)> = self.neighbors[i * k..(i + 1) * k]
                .iter()
                .map(|&j| j as usize)
                .chain((n_old..n).filter(|&j| !self.excluded(&ids, i, j)))
                .map(|j| (union.squared_distance(&row, j), j))
                .collect();
            cand.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            cand.truncate(k);
            let new_row: Vec<u32> = cand.iter().map(|c| c.1 as u32).collect();
            if new_row[..] != self.neighbors[i * k..(i + 1) * k] {
                report.neighborhoods_changed += 1;
            }
            neighbors.extend(new_row);
        }
        // New nodes: a search over the union.
        for i in n_old..n {
            let found = union.search(&union.row(i), k, |j| self.excluded(&ids, i, j))?;
            neighbors.extend(found.iter().map(|nb| nb.index as u32));
        }
        report.neighbors_time = t.elapsed();

        let t = Instant::now();
        let history = self.change("add", by, images.iter().map(|i| i.id.clone()).collect(), n);
        let map = self.rebuilt(features, poses, ids, neighbors, points, Some(history))?;
        report.messages_time = t.elapsed();
        report.images = map.len();
        Ok((map, report))
    }

    /// The map without the images `ids`, recorded in its history as done `by`. All or
    /// nothing: an unknown id refuses the whole request.
    pub fn remove_images(
        &self,
        ids: &[String],
        by: &str,
    ) -> Result<(Map, UpdateReport), UpdateError> {
        if ids.is_empty() {
            return Err(UpdateError::Unsupported("no frame ids to remove".into()));
        }
        let gone: HashSet<&str> = ids.iter().map(String::as_str).collect();
        for id in &gone {
            if !self.frame_ids.iter().any(|f| f == id) {
                return Err(UpdateError::Invalid {
                    item: id.to_string(),
                    reason: "no such frame in the map".into(),
                });
            }
        }
        let keep: Vec<bool> = self
            .frame_ids
            .iter()
            .map(|f| !gone.contains(f.as_str()))
            .collect();
        let n = keep.iter().filter(|&&k| k).count();
        let k = self.manifest.k;
        if n <= k {
            return Err(UpdateError::Unsupported(format!(
                "removing {} of {} images leaves {n}, and K = {k} needs more",
                gone.len(),
                self.len()
            )));
        }
        let mut report = UpdateReport {
            removed: gone.len(),
            ..Default::default()
        };
        let t = Instant::now();
        let dim = self.index.dim();
        // Old index -> new index, for the kept.
        let mut new_of = vec![u32::MAX; self.len()];
        let mut next = 0u32;
        for (i, &kp) in keep.iter().enumerate() {
            if kp {
                new_of[i] = next;
                next += 1;
            }
        }
        let data = self.index.data();
        let features: Vec<f32> = (0..self.len())
            .filter(|&i| keep[i])
            .flat_map(|i| data[i * dim..(i + 1) * dim].to_vec())
            .collect();
        let poses: Vec<Pose> = (0..self.len())
            .filter(|&i| keep[i])
            .map(|i| self.poses[i])
            .collect();
        let new_ids: Vec<String> = (0..self.len())
            .filter(|&i| keep[i])
            .map(|i| self.frame_ids[i].clone())
            .collect();
        let union = crate::index::ExactIndex::new(features.clone(), dim)?;
        let mut neighbors = Vec::with_capacity(n * k);
        for i in (0..self.len()).filter(|&i| keep[i]) {
            let row = &self.neighbors[i * k..(i + 1) * k];
            if row.iter().all(|&j| keep[j as usize]) {
                // Every neighbour stays: still the K nearest of a subset, renumbered.
                neighbors.extend(row.iter().map(|&j| new_of[j as usize]));
            } else {
                report.neighborhoods_changed += 1;
                let me = new_of[i] as usize;
                let found = union.search(&union.row(me), k, |j| self.excluded(&new_ids, me, j))?;
                neighbors.extend(found.iter().map(|nb| nb.index as u32));
            }
        }
        report.neighbors_time = t.elapsed();
        let t = Instant::now();
        let points = self
            .points
            .as_ref()
            .map(|p| p.retain_images(&keep))
            .transpose()
            .map_err(|e| UpdateError::Unsupported(e.to_string()))?;
        report.points_time = t.elapsed();
        let t = Instant::now();
        let history = self.change("remove", by, ids.to_vec(), n);
        let map = self.rebuilt(features, poses, new_ids, neighbors, points, Some(history))?;
        report.messages_time = t.elapsed();
        report.images = map.len();
        Ok((map, report))
    }

    /// The same frozen networks (and input statistics) over another training set, everything
    /// derived computed from scratch: the messages from `neighbors` (row-major, K per image),
    /// the low-confidence threshold as training computes it, the bounds. What `add_images`
    /// and `remove_images` end with, and the reference their tests compare against.
    pub fn with_training_set(
        &self,
        features: Vec<f32>,
        poses: Vec<Pose>,
        ids: Vec<String>,
        neighbors: Vec<u32>,
        points: Option<super::MapPoints>,
    ) -> Result<Map, MapError> {
        self.rebuilt(features, poses, ids, neighbors, points, None)
    }

    /// The history entry of a change applied to this version.
    fn change(
        &self,
        action: &str,
        by: &str,
        frames: Vec<String>,
        images_after: usize,
    ) -> HistoryEntry {
        HistoryEntry {
            action: action.into(),
            unix_seconds: unix_now(),
            by: by.to_string(),
            frames,
            images_after,
            from_version: self.version.clone(),
        }
    }

    fn rebuilt(
        &self,
        features: Vec<f32>,
        poses: Vec<Pose>,
        ids: Vec<String>,
        neighbors: Vec<u32>,
        points: Option<super::MapPoints>,
        history: Option<HistoryEntry>,
    ) -> Result<Map, MapError> {
        let k = self.manifest.k;
        if neighbors.len() != poses.len() * k {
            return Err(MapError::Model(candle_core::Error::Msg(format!(
                "{} neighbour entries for {} images at K = {k}",
                neighbors.len(),
                poses.len()
            ))));
        }
        let mut manifest = self.manifest.clone();
        manifest.training.n_images = poses.len();
        let axis = |f: fn(f64, f64) -> f64, start: f64| -> [f64; 3] {
            std::array::from_fn(|a| poses.iter().map(|p| p.position[a]).fold(start, f))
        };
        manifest.training.position_min = axis(f64::min, f64::INFINITY);
        manifest.training.position_max = axis(f64::max, f64::NEG_INFINITY);
        manifest.history.extend(history);
        if let (Some(g), Some(p)) = (manifest.geometry.as_mut(), &points) {
            g.stats = p.stats();
        }
        let members = |m: &[super::Member]| m.iter().map(|m| m.tensors.clone()).collect::<Vec<_>>();
        let model_tensors = if self.cell_members.is_empty() {
            members(&self.members)
        } else {
            self.cell_members
                .iter()
                .map(|m| m.tensors.clone())
                .collect()
        };
        let mut map = Map::assemble(
            manifest,
            model_tensors,
            members(&self.mlp),
            features,
            poses,
            ids,
            neighbors,
            None,
            self.cell_standardize.clone(),
            self.standardize.clone(),
        )?;
        map.points = points;
        map.manifest.training.low_confidence_distance =
            low_confidence_distance(&map.index, &map.neighbors, k);
        Ok(map)
    }
}

/// The 95th percentile of the training nodes' distances to their first graph neighbour, the
/// threshold past which a query is LOW_CONFIDENCE (training and every update compute it here).
pub fn low_confidence_distance(
    index: &crate::index::ExactIndex,
    neighbors: &[u32],
    k: usize,
) -> f32 {
    let mut far: Vec<f32> = (0..index.len())
        .map(|i| index.distance(&index.row(i), neighbors[i * k] as usize))
        .collect();
    far.sort_by(f32::total_cmp);
    far[(far.len() * 95 / 100).min(far.len().saturating_sub(1))]
}

fn unix_now() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_secs())
}
