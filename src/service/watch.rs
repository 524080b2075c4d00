//! Replicas that follow a map's writer: every interval, the manifests under the maps directory
//! are read (a few KB each) and, when any changed, the maps are reloaded as `ReloadMaps` does
//! (unchanged maps reused, a map that fails keeps its previous version, requests never fail).
//! A version is visible only once its manifest is renamed into place after its tensors are
//! synced (`Map::save`), so a half-written version is never seen; its tensors' SHA-256 is
//! checked at load besides.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use sha2::{Digest, Sha256};

use super::reload::Reloader;
use crate::map::MANIFEST_FILE;

/// What identifies the committed versions under `maps`: every manifest's path and digest.
pub fn fingerprint(maps: &Path) -> Vec<(PathBuf, [u8; 32])> {
    let mut dirs = vec![maps.to_path_buf()];
    if let Ok(entries) = std::fs::read_dir(maps) {
        dirs.extend(entries.flatten().map(|e| e.path()).filter(|p| p.is_dir()));
    }
    let mut out: Vec<(PathBuf, [u8; 32])> = dirs
        .into_iter()
        .filter_map(|d| {
            let path = d.join(MANIFEST_FILE);
            let bytes = std::fs::read(&path).ok()?;
            Some((path, Sha256::digest(&bytes).into()))
        })
        .collect();
    out.sort();
    out
}

/// Reloads whenever the fingerprint changes, checking every `every`.
pub async fn watch(reloader: Arc<Reloader>, every: Duration) {
    let dir = reloader.maps.clone();
    let read = |d: PathBuf| async move {
        tokio::task::spawn_blocking(move || fingerprint(&d))
            .await
            .unwrap_or_default()
    };
    let mut seen = read(dir.clone()).await;
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    tick.tick().await;
    loop {
        tick.tick().await;
        let now = read(dir.clone()).await;
        if now == seen {
            continue;
        }
        match reloader.reload().await {
            Ok(outcomes) => {
                tracing::info!(
                    maps = outcomes.len(),
                    "a new committed version was found: reloaded"
                );
                seen = now;
            }
            // Still loading at start, or the directory unreadable: try again next time.
            Err(e) => tracing::warn!("watching the maps: reload failed, will retry: {e}"),
        }
    }
}
