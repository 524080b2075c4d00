//! Test support: locating the shared data (7-Scenes frames, weights, golden references) that
//! is never part of the repository.
#![allow(dead_code)]

use std::path::{Path, PathBuf};

/// Environment variable naming the shared folder; `../shared` from the crate root by default.
pub const SHARED_DIR_ENV: &str = "POSEGNN_SHARED_DIR";

/// The shared folder.
pub fn dir() -> PathBuf {
    std::env::var_os(SHARED_DIR_ENV)
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../shared"))
}

/// A file under the shared folder, or `None` if it is absent.
///
/// Under CI (`CI=true`) a missing shared file is a failure, so this panics there instead of
/// letting a test skip silently; elsewhere the caller skips and says why.
pub fn file(relative: &str) -> Option<PathBuf> {
    let path = dir().join(relative);
    if path.exists() {
        return Some(path);
    }
    if in_ci() {
        panic!(
            "CI=true but the shared file {} is missing (set {SHARED_DIR_ENV})",
            path.display()
        );
    }
    skipped(&format!(
        "shared file {} not found (set {SHARED_DIR_ENV} to the shared folder)",
        path.display()
    ));
    None
}

/// True under CI (`CI=true`), where nothing may be skipped.
pub fn in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true" || v == "1")
}

/// Says a test is skipped, past libtest's output capture (which only intercepts the print
/// macros), so the reason shows in a plain `cargo test` run.
pub fn skipped(reason: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "SKIPPED: {reason}");
}

/// An empty directory under cargo's per-target temporary folder, named for the test.
pub fn scratch(name: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(name);
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// The coarse answers of queries (features row-major; cells too for a graph-pose map), each
/// through `Map::localize`, the one query path.
pub fn localize_all(
    map: &posegnn::map::Map,
    features: &[f32],
    cells: Option<&[f32]>,
    k: Option<usize>,
) -> Result<Vec<posegnn::map::Localization>, posegnn::map::MapError> {
    let dim = map.index().dim();
    if dim == 0 || features.is_empty() || !features.len().is_multiple_of(dim) {
        // One query of the wrong length, so the map reports the error itself.
        return localize_one(map, features, cells, k).map(|l| vec![l]);
    }
    let n = features.len() / dim;
    let per = cells.map(|c| c.len() / n.max(1));
    (0..n)
        .map(|i| {
            let c = cells.zip(per).map(|(c, p)| &c[i * p..(i + 1) * p]);
            localize_one(map, &features[i * dim..(i + 1) * dim], c, k)
        })
        .collect()
}

fn localize_one(
    map: &posegnn::map::Map,
    features: &[f32],
    cells: Option<&[f32]>,
    k: Option<usize>,
) -> Result<posegnn::map::Localization, posegnn::map::MapError> {
    map.localize(&posegnn::map::Query {
        features,
        cells,
        local: None,
        camera: None,
        options: posegnn::map::QueryOptions {
            k,
            ..Default::default()
        },
    })
    .map(|a| a.coarse)
}
