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
