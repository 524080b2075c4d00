//! Pieces the command-line tools share: logging set-up and the feature-cache flags.

use std::path::PathBuf;

use crate::dataset::features::FeatureCache;

/// Logs to stderr at `info` unless `RUST_LOG` says otherwise.
pub fn init_logging() {
    init_logging_as(LogFormat::Plain);
}

/// How log lines are written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum LogFormat {
    /// Human-readable lines.
    Plain,
    /// One JSON object per line, for log collectors.
    Json,
}

/// Logs to stderr in `format` at `info` unless `RUST_LOG` says otherwise.
pub fn init_logging_as(format: LogFormat) {
    init_logging_filtered(format, "info");
}

/// Logs to stderr in `format` with `default` as the filter unless `RUST_LOG` says otherwise.
pub fn init_logging_filtered(format: LogFormat, default: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match format {
        LogFormat::Plain => builder.init(),
        LogFormat::Json => builder.json().with_current_span(true).init(),
    }
}

/// Refuses a `POSEGNN_ISA` the CPU cannot honour, logs the kernels' backend and keeps the
/// memory each pass frees for the next ([`crate::kernels::base::retain_freed_memory`]): every
/// binary that runs a network calls it once, after the logging is set up.
pub fn check_kernels() -> Result<(), crate::kernels::dispatch::IsaError> {
    crate::kernels::dispatch::check()?;
    crate::kernels::dispatch::log_choice();
    if !crate::kernels::base::retain_freed_memory() {
        tracing::debug!("the allocator keeps its own policy for freed memory");
    }
    Ok(())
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

/// TLS flags of the tools that call a server (`posegnn-load`, `posegnn-health`); any of them
/// turns TLS on.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct ClientTlsArgs {
    /// PEM CA certificate(s) the server's certificate must chain to.
    #[arg(long, env = "POSEGNN_CLIENT_TLS_CA")]
    pub tls_ca: Option<PathBuf>,
    /// PEM client certificate, for a server that requires mutual TLS.
    #[arg(long, env = "POSEGNN_CLIENT_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// PEM key of the client certificate.
    #[arg(long, env = "POSEGNN_CLIENT_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// Name the server's certificate must carry (default: the host in the address).
    #[arg(long, env = "POSEGNN_CLIENT_TLS_DOMAIN")]
    pub tls_domain: Option<String>,
}

impl ClientTlsArgs {
    /// The TLS set-up these flags describe.
    pub fn tls(&self) -> crate::service::tls::ClientTls {
        crate::service::tls::ClientTls {
            ca: self.tls_ca.clone(),
            cert: self.tls_cert.clone(),
            key: self.tls_key.clone(),
            domain: self.tls_domain.clone(),
        }
    }
}

/// Overrides of a map's refinement settings (`posegnn-eval`, the studies).
#[derive(Debug, Clone, Default, clap::Args)]
pub struct RefineArgs {
    /// Candidate training images by global-feature distance.
    #[arg(long)]
    pub candidates: Option<usize>,
    /// Candidate training images nearest the coarse pose.
    #[arg(long)]
    pub pose_candidates: Option<usize>,
    /// RANSAC inlier threshold, pixels.
    #[arg(long)]
    pub threshold_px: Option<f64>,
    /// Inliers an answer needs to be REFINED.
    #[arg(long)]
    pub min_inliers: Option<usize>,
    /// Inliers the first pass (against the retrieved images) needs for REFINED.
    #[arg(long)]
    pub min_first_inliers: Option<usize>,
    /// The normal equations' position standard deviation REFINED allows, metres.
    #[arg(long)]
    pub max_position_sigma_m: Option<f64>,
    /// Mutual matches below this cosine similarity are dropped (-1: none).
    #[arg(long)]
    pub min_similarity: Option<f32>,
    /// XFeat keypoints per query.
    #[arg(long)]
    pub query_keypoints: Option<usize>,
    /// Passes of the geometric stage (1: the retrieved images only; each later pass matches
    /// the map images nearest the pose so far).
    #[arg(long)]
    pub passes: Option<usize>,
    /// Map images nearest the estimated pose matched in each later pass.
    #[arg(long)]
    pub pose_views: Option<usize>,
    /// Later passes match by projection within this radius, pixels (0: mutual nearest
    /// neighbours against the pose-nearest images).
    #[arg(long)]
    pub projection_px: Option<f64>,
    /// Answers not REFINED are served their unverified pose when it has at least this many
    /// inliers; `none`: always the coarse pose.
    #[arg(long)]
    pub serve_unverified_min_inliers: Option<MinInliers>,
    /// Drop the map's verdict model: REFINED by its bounds alone (maps of today's defaults
    /// carry none, so every pose found is then REFINED; add `--min-first-inliers` etc.).
    #[arg(long)]
    pub no_verdict: bool,
}

/// An inlier count or `none` (`--serve-unverified-min-inliers`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MinInliers(pub Option<usize>);

impl std::str::FromStr for MinInliers {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        if s == "none" {
            return Ok(Self(None));
        }
        s.parse()
            .map(|n| Self(Some(n)))
            .map_err(|_| format!("{s}: an inlier count or `none`"))
    }
}

impl RefineArgs {
    /// `base` with the given overrides.
    pub fn apply(&self, base: crate::map::RefineSettings) -> crate::map::RefineSettings {
        crate::map::RefineSettings {
            candidates: self.candidates.unwrap_or(base.candidates),
            pose_candidates: self.pose_candidates.unwrap_or(base.pose_candidates),
            threshold_px: self.threshold_px.unwrap_or(base.threshold_px),
            min_inliers: self.min_inliers.unwrap_or(base.min_inliers),
            min_first_inliers: self.min_first_inliers.unwrap_or(base.min_first_inliers),
            max_position_sigma_m: self
                .max_position_sigma_m
                .unwrap_or(base.max_position_sigma_m),
            min_similarity: self.min_similarity.unwrap_or(base.min_similarity),
            query_keypoints: self.query_keypoints.unwrap_or(base.query_keypoints),
            passes: self.passes.unwrap_or(base.passes),
            pose_views: self.pose_views.unwrap_or(base.pose_views),
            projection_px: self.projection_px.unwrap_or(base.projection_px),
            serve_unverified_min_inliers: self
                .serve_unverified_min_inliers
                .map_or(base.serve_unverified_min_inliers, |m| m.0),
            verdict: base.verdict.filter(|_| !self.no_verdict),
            ..base
        }
    }
}

#[cfg(test)]
mod tests {
    use super::MinInliers;

    #[test]
    fn min_inliers_reads_a_count_or_none() {
        assert_eq!("12".parse::<MinInliers>(), Ok(MinInliers(Some(12))));
        assert_eq!("none".parse::<MinInliers>(), Ok(MinInliers(None)));
        assert!("-3".parse::<MinInliers>().is_err());
        assert!("twelve".parse::<MinInliers>().is_err());
    }
}
