//! Loading the maps into the running service, at start and again on demand: the `Admin`
//! service's `ReloadMaps` RPC (`service::admin`) and SIGHUP both land in [`Reloader::reload`],
//! which builds a new set of maps beside the old and swaps it in whole.

use std::collections::{BTreeMap, BTreeSet};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use super::batcher::Batcher;
use super::error::ServeError;
use super::grpc::{Ready, Relocalizer};
use super::maps::{self, LoadError, LoadOptions, Loaded, Outcome, Previous};
use super::metrics::Metrics;
use super::queue::BatchConfig;
use super::refiner::Refiner;

/// Loads the maps into a [`Relocalizer`]; reloads run one at a time.
pub struct Reloader {
    pub(super) maps: PathBuf,
    pub(super) load: LoadOptions,
    batch: BatchConfig,
    metrics: Arc<Metrics>,
    pub(super) service: Relocalizer,
    one_at_a_time: tokio::sync::Mutex<()>,
    /// Map updates (`service::update`) run one at a time.
    pub(super) updates: tokio::sync::Mutex<()>,
    /// The lease, instance name and retention of updates.
    pub(super) fleet: super::FleetConfig,
}

impl Reloader {
    /// A reloader of the maps under `maps` into `service`.
    pub fn new(
        maps: PathBuf,
        load: LoadOptions,
        batch: BatchConfig,
        metrics: Arc<Metrics>,
        service: Relocalizer,
        fleet: super::FleetConfig,
    ) -> Self {
        Self {
            maps,
            load,
            batch,
            metrics,
            service,
            one_at_a_time: tokio::sync::Mutex::new(()),
            updates: tokio::sync::Mutex::new(()),
            fleet,
        }
    }

    /// The first load, before the service is ready: every map and backbone from scratch.
    pub async fn load_initial(&self) -> Result<Ready, super::ServerError> {
        let (dir, opts, batch, metrics) = self.parts();
        tokio::task::spawn_blocking(move || -> Result<Ready, super::ServerError> {
            let loaded = maps::load(&dir, &opts, None)?;
            Ok(assemble(loaded, None, batch, &metrics)?)
        })
        .await
        .map_err(|e| super::ServerError::Thread(std::io::Error::other(e.to_string())))?
    }

    /// Reads the maps directory again and swaps the new set in; returns what happened to each
    /// map. On an error nothing has changed.
    pub async fn reload(&self) -> Result<Vec<(String, Outcome)>, ServeError> {
        let _one = self.one_at_a_time.lock().await;
        let current = self.service.ready()?;
        let (dir, opts, batch, metrics) = self.parts();
        let started = Instant::now();
        let (ready, outcomes) = tokio::task::spawn_blocking(move || {
            let previous = Previous {
                maps: &current.maps,
                backbones: current.batchers.keys().cloned().collect::<BTreeSet<_>>(),
                locals: current.refiners.keys().cloned().collect::<BTreeSet<_>>(),
            };
            let loaded = maps::load(&dir, &opts, Some(&previous)).map_err(|e| match e {
                LoadError::Io { .. } | LoadError::NoMaps(_) => {
                    ServeError::ReloadFailed(e.to_string())
                }
                // Every map failed and none had a previous version: serving nothing would be
                // worse than keeping what is served.
                e => ServeError::ReloadFailed(format!("no map loaded: {e}")),
            })?;
            let outcomes = loaded.outcomes.clone();
            let ready = assemble(loaded, Some(&current), batch, &metrics)
                .map_err(|e| ServeError::Internal(format!("starting a model thread: {e}")))?;
            Ok::<_, ServeError>((ready, outcomes))
        })
        .await
        .map_err(|e| ServeError::Internal(format!("reload task: {e}")))??;
        self.service.set_ready(ready);
        for (id, outcome) in &outcomes {
            match outcome {
                Outcome::Failed {
                    reason,
                    kept_previous,
                } => tracing::warn!(map = %id, kept_previous, "reload: {reason}"),
                o => tracing::info!(map = %id, outcome = ?o, "reload"),
            }
        }
        tracing::info!(seconds = started.elapsed().as_secs_f64(), "maps reloaded");
        Ok(outcomes)
    }

    fn parts(&self) -> (PathBuf, LoadOptions, BatchConfig, Arc<Metrics>) {
        (
            self.maps.clone(),
            self.load.clone(),
            self.batch,
            self.metrics.clone(),
        )
    }
}

/// The servable set: the loaded maps, a queue for each new backbone, and the running queues
/// of `previous` that the maps still use (the others end once their last request is done).
fn assemble(
    loaded: Loaded,
    previous: Option<&Ready>,
    batch: BatchConfig,
    metrics: &Arc<Metrics>,
) -> std::io::Result<Ready> {
    let mut batchers = BTreeMap::new();
    for b in loaded.backbones {
        let queue = Batcher::spawn(&b.name, b.network, batch, metrics.clone())?;
        batchers.insert(b.key, Arc::new(queue));
    }
    let mut refiners = BTreeMap::new();
    for l in loaded.locals {
        let queue = Refiner::spawn(&l.name, l.extractor, batch, metrics.clone())?;
        refiners.insert(l.key, Arc::new(queue));
    }
    if let Some(previous) = previous {
        for m in loaded.maps.values() {
            if !batchers.contains_key(&m.backbone)
                && let Some(queue) = previous.batchers.get(&m.backbone)
            {
                batchers.insert(m.backbone.clone(), queue.clone());
            }
            if let Some(key) = &m.local
                && !refiners.contains_key(key)
                && let Some(queue) = previous.refiners.get(key)
            {
                refiners.insert(key.clone(), queue.clone());
            }
        }
    }
    Ok(Ready {
        maps: loaded.maps,
        failed: loaded.failed,
        batchers,
        refiners,
    })
}
