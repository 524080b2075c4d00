//! Pieces the command-line tools share: logging set-up and the feature-cache flags.

use std::path::PathBuf;

use crate::dataset::features::FeatureCache;

/// Logs to stderr at `info` unless `RUST_LOG` says otherwise.
pub fn init_logging() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
}

/// Where extracted features are cached.
#[derive(Debug, Clone, clap::Args)]
pub struct CacheArgs {
    /// Feature cache directory (default: models/cache).
    #[arg(long, env = crate::dataset::features::CACHE_DIR_ENV)]
    pub cache_dir: Option<PathBuf>,
    /// Do not cache features.
    #[arg(long)]
    pub no_cache: bool,
}

impl CacheArgs {
    /// The cache directory, or `None` with `--no-cache`.
    pub fn dir(&self) -> Option<PathBuf> {
        (!self.no_cache).then(|| {
            self.cache_dir
                .clone()
                .unwrap_or_else(FeatureCache::default_dir)
        })
    }
}
