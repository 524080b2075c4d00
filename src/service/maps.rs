//! Loading the served maps: every map directory under `--maps`, one backbone instance per
//! distinct (backbone, weights), HNSW search for the large ones, and a warm-up pass. A reload
//! goes through the same code, given what is already loaded, so unchanged maps and backbones
//! are kept rather than loaded twice.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use sha2::{Digest, Sha256};

use crate::backbone::{self, Backbone};
use crate::index::{HnswParams, Precision};
use crate::map::{MANIFEST_FILE, Map, MapError};
use crate::weights;

/// A map ready to serve.
pub struct LoadedMap {
    /// Its id: the directory name.
    pub id: String,
    /// The map.
    pub map: Map,
    /// Which backbone queue serves it: the key of its backbone and weights.
    pub backbone: String,
    /// Which keypoint stage refines its answers (a map with geometry): `xfeat@<SHA-256>`.
    pub local: Option<String>,
    /// SHA-256 of the manifest file it was loaded from: a reload keeps the map when it is
    /// unchanged (the manifest records the tensor file's checksum, so it changes with it).
    pub manifest_sha256: String,
}

/// How maps are loaded.
#[derive(Debug, Clone)]
pub struct LoadOptions {
    /// Backbone weight files to choose from, matched to each map by SHA-256.
    pub weights: Vec<PathBuf>,
    /// Directory searched for further weight files (`*.safetensors`).
    pub weights_dir: PathBuf,
    /// Maps with more training images than this search with HNSW instead of exactly.
    pub hnsw_threshold: usize,
    /// HNSW parameters.
    pub hnsw: HnswParams,
    /// How training features are kept in memory (f16 halves them, see BENCHMARKS.md).
    pub precision: Precision,
    /// Where the geometry's big arrays live: memory-mapped (the default) or read in.
    pub residency: crate::map::Residency,
}

/// One distinct backbone and the weights it was loaded from.
pub struct BackboneInstance {
    /// The key maps refer to it by: `<backbone>@<weights SHA-256>`.
    pub key: String,
    /// A short name for threads and metrics, e.g. `efficientnet-lite0@dc113b01`.
    pub name: String,
    /// The network.
    pub network: Box<dyn Backbone>,
}

/// One distinct XFeat network, for the maps with geometry.
pub struct LocalInstance {
    /// The key maps refer to it by: `xfeat@<weights SHA-256>`.
    pub key: String,
    /// A short name for threads and metrics.
    pub name: String,
    /// The network and its detection settings.
    pub extractor: crate::local::Extractor,
}

/// What happened to one map in a load or reload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// Loaded for the first time.
    Loaded,
    /// Loaded again: its files changed.
    Updated,
    /// Kept as it was: its manifest is unchanged.
    Unchanged,
    /// Its directory is gone; no longer served.
    Removed,
    /// Loading failed; `kept_previous` says whether the previous version still serves.
    Failed {
        /// Why.
        reason: String,
        /// The earlier version of the map is still served.
        kept_previous: bool,
    },
}

/// Everything loaded.
pub struct Loaded {
    /// Maps by id.
    pub maps: BTreeMap<String, Arc<LoadedMap>>,
    /// Maps that failed to load and have no earlier version to serve, with the reason.
    pub failed: BTreeMap<String, String>,
    /// Backbones this load had to create (those of `previous` are not repeated).
    pub backbones: Vec<BackboneInstance>,
    /// XFeat networks this load had to create.
    pub locals: Vec<LocalInstance>,
    /// What happened to each map id, sorted by id.
    pub outcomes: Vec<(String, Outcome)>,
}

/// What an earlier load left, for a reload to reuse.
pub struct Previous<'a> {
    /// The maps being served.
    pub maps: &'a BTreeMap<String, Arc<LoadedMap>>,
    /// Keys of the backbones already running.
    pub backbones: BTreeSet<String>,
    /// Keys of the keypoint stages already running.
    pub locals: BTreeSet<String>,
}

/// Why a map (or every map) could not be loaded. One bad map does not stop the others; the
/// server refuses to start only when no map loads.
#[derive(Debug, thiserror::Error)]
pub enum LoadError {
    /// The maps directory cannot be read.
    #[error("{path}: {source}")]
    Io {
        /// The directory.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// No map directory was found.
    #[error("{0}: no map directories (with a {MANIFEST_FILE}) found")]
    NoMaps(PathBuf),
    /// A map failed to load.
    #[error("map {id}: {source}")]
    Map {
        /// The map id.
        id: String,
        /// Why.
        source: Box<MapError>,
    },
    /// No weights file matches a map's recorded hash.
    #[error(
        "map {id} needs {backbone} weights with SHA-256 {sha256}; none of the files given or in {dir} match (fetch them with posegnn-weights)"
    )]
    NoWeights {
        /// The map id.
        id: String,
        /// Its network (a backbone, or xfeat for a map with geometry).
        backbone: weights::Network,
        /// The hash the map records.
        sha256: String,
        /// Where we looked.
        dir: PathBuf,
    },
    /// Loading a backbone failed.
    #[error(transparent)]
    Backbone(#[from] backbone::BackboneError),
    /// Loading XFeat failed (boxed: the error is large and rare).
    #[error(transparent)]
    Local(Box<crate::local::LocalError>),
    /// Hashing a weights file failed.
    #[error(transparent)]
    Weights(#[from] weights::WeightsError),
}

impl From<crate::local::LocalError> for LoadError {
    fn from(e: crate::local::LocalError) -> Self {
        Self::Local(Box::new(e))
    }
}

/// The weight file among `opts`' candidates whose SHA-256 is `sha256` (what a map records).
pub fn weights_for(
    opts: &LoadOptions,
    kind: weights::Network,
    sha256: &str,
) -> Result<Option<PathBuf>, LoadError> {
    WeightFinder::new(opts).find(kind, sha256)
}

/// Map directories: `dir` itself when it holds a manifest, else its sub-directories that do.
pub fn map_dirs(dir: &Path) -> Result<Vec<(String, PathBuf)>, LoadError> {
    let io = |source| LoadError::Io {
        path: dir.to_path_buf(),
        source,
    };
    let name = |p: &Path| {
        p.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "map".into())
    };
    if dir.join(MANIFEST_FILE).is_file() {
        return Ok(vec![(name(dir), dir.to_path_buf())]);
    }
    let mut found = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        if path.join(MANIFEST_FILE).is_file() {
            found.push((name(&path), path));
        }
    }
    found.sort();
    if found.is_empty() {
        return Err(LoadError::NoMaps(dir.to_path_buf()));
    }
    Ok(found)
}

/// Finds weight files by SHA-256 among the candidates, hashing each at most once.
struct WeightFinder<'a> {
    opts: &'a LoadOptions,
    candidates: Vec<PathBuf>,
    hashes: HashMap<PathBuf, String>,
}

impl<'a> WeightFinder<'a> {
    fn new(opts: &'a LoadOptions) -> Self {
        let mut candidates = opts.weights.clone();
        if let Ok(entries) = std::fs::read_dir(&opts.weights_dir) {
            let mut files: Vec<PathBuf> = entries
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
                .collect();
            files.sort();
            candidates.extend(files);
        }
        Self {
            opts,
            candidates,
            hashes: HashMap::new(),
        }
    }

    /// The file with these weights: the backbone's usual file name first, then the others.
    /// Hashing is lazy, so a directory of several backbones costs only what the maps need.
    fn find(&mut self, kind: weights::Network, sha256: &str) -> Result<Option<PathBuf>, LoadError> {
        let preferred = self.opts.weights_dir.join(weights::file_name(kind));
        for c in std::iter::once(&preferred).chain(&self.candidates) {
            if !c.is_file() {
                continue;
            }
            let sha = match self.hashes.get(c) {
                Some(s) => s.clone(),
                None => {
                    let s = weights::sha256_file(c)?;
                    self.hashes.insert(c.clone(), s.clone());
                    s
                }
            };
            if sha == sha256 {
                return Ok(Some(c.clone()));
            }
        }
        Ok(None)
    }
}

fn manifest_sha256(dir: &Path) -> Result<String, MapError> {
    let path = dir.join(MANIFEST_FILE);
    let bytes = std::fs::read(&path).map_err(|source| MapError::Io { path, source })?;
    Ok(format!("{:x}", Sha256::digest(&bytes)))
}

/// Loads every map under `dir` and the backbones they need, then warms up what is new (one
/// forward pass per new backbone, one query per new map) so the first client does not pay
/// for lazy initialisation. With `previous`, unchanged maps and running backbones are reused,
/// and a map that fails to load keeps its previous version.
pub fn load(
    dir: &Path,
    opts: &LoadOptions,
    previous: Option<&Previous<'_>>,
) -> Result<Loaded, LoadError> {
    let mut finder = WeightFinder::new(opts);
    let mut backbones: Vec<BackboneInstance> = Vec::new();
    let mut locals: Vec<LocalInstance> = Vec::new();
    let mut maps = BTreeMap::new();
    let mut failed = BTreeMap::new();
    let mut outcomes = Vec::new();
    let mut fresh = Vec::new();
    let mut first_error = None;
    let found = map_dirs(dir)?;
    for (id, path) in &found {
        let old = previous.and_then(|p| p.maps.get(id));
        let wrap = |source| LoadError::Map {
            id: id.clone(),
            source: Box::new(source),
        };
        let sha = manifest_sha256(path).map_err(wrap);
        if let (Ok(sha), Some(old)) = (&sha, old)
            && old.manifest_sha256 == *sha
        {
            maps.insert(id.clone(), old.clone());
            outcomes.push((id.clone(), Outcome::Unchanged));
            continue;
        }
        // One map's failure (a damaged file, missing weights) must not take the others down.
        let mut load_one = |manifest_sha256: String| -> Result<LoadedMap, LoadError> {
            let manifest = Map::read_manifest(path).map_err(wrap)?;
            let key = format!("{}@{}", manifest.backbone, manifest.weights_sha256);
            let running = previous.is_some_and(|p| p.backbones.contains(&key))
                || backbones.iter().any(|b| b.key == key);
            if !running {
                let Some(file) = finder.find(manifest.backbone.into(), &manifest.weights_sha256)?
                else {
                    return Err(LoadError::NoWeights {
                        id: id.clone(),
                        backbone: manifest.backbone.into(),
                        sha256: manifest.weights_sha256,
                        dir: opts.weights_dir.clone(),
                    });
                };
                tracing::info!(backbone = %manifest.backbone, weights = %file.display(), "loading backbone");
                let network = backbone::load(manifest.backbone, &file)?;
                warm_up_backbone(network.as_ref())?;
                backbones.push(BackboneInstance {
                    name: format!(
                        "{}@{}",
                        manifest.backbone,
                        &manifest.weights_sha256[..8.min(manifest.weights_sha256.len())]
                    ),
                    key: key.clone(),
                    network,
                });
            }
            let local = match &manifest.geometry {
                None => None,
                Some(g) => {
                    let key = format!("xfeat@{}", g.xfeat_sha256);
                    let running = previous.is_some_and(|p| p.locals.contains(&key))
                        || locals.iter().any(|l| l.key == key);
                    if !running {
                        let Some(file) = finder.find(weights::Network::XFeat, &g.xfeat_sha256)?
                        else {
                            return Err(LoadError::NoWeights {
                                id: id.clone(),
                                backbone: weights::Network::XFeat,
                                sha256: g.xfeat_sha256.clone(),
                                dir: opts.weights_dir.clone(),
                            });
                        };
                        tracing::info!(weights = %file.display(), "loading xfeat");
                        let extractor = crate::local::Extractor::load(&file, Default::default())?;
                        // One pass at the map's image size, so the first client does not pay
                        // for first-touch allocations.
                        let grey = image::RgbImage::from_pixel(
                            g.camera.width.max(32),
                            g.camera.height.max(32),
                            image::Rgb([128, 128, 128]),
                        );
                        extractor.extract(std::slice::from_ref(&grey))?;
                        locals.push(LocalInstance {
                            name: format!(
                                "xfeat@{}",
                                &g.xfeat_sha256[..8.min(g.xfeat_sha256.len())]
                            ),
                            key: key.clone(),
                            extractor,
                        });
                    }
                    Some(key)
                }
            };
            let mut map = Map::load_with(path, Some(&manifest.weights_sha256), opts.residency)
                .map_err(wrap)?;
            map.store_features(opts.precision);
            let stored_graph = map.len() > opts.hnsw_threshold && map.use_hnsw(opts.hnsw);
            warm_up_map(&map).map_err(wrap)?;
            tracing::info!(
                map = %id,
                images = map.len(),
                search = map.search_kind(),
                stored_graph,
                mapped = map.points().is_some_and(|p| p.is_mapped()),
                feature_mib = map.index().bytes() as f64 / (1 << 20) as f64,
                version = map.version(),
                "loaded map"
            );
            Ok(LoadedMap {
                id: id.clone(),
                map,
                backbone: key,
                local,
                manifest_sha256,
            })
        };
        match sha.and_then(&mut load_one) {
            Ok(m) => {
                maps.insert(id.clone(), Arc::new(m));
                fresh.push(id.clone());
                let outcome = if old.is_some() {
                    Outcome::Updated
                } else {
                    Outcome::Loaded
                };
                outcomes.push((id.clone(), outcome));
            }
            Err(e) => {
                tracing::error!(map = %id, path = %path.display(), error = %e, "map not loaded; serving the others");
                if let Some(old) = old {
                    maps.insert(id.clone(), old.clone());
                } else {
                    failed.insert(id.clone(), e.to_string());
                }
                outcomes.push((
                    id.clone(),
                    Outcome::Failed {
                        reason: e.to_string(),
                        kept_previous: old.is_some(),
                    },
                ));
                first_error.get_or_insert(e);
            }
        }
    }
    if let Some(p) = previous {
        for id in p.maps.keys() {
            if !found.iter().any(|(f, _)| f == id) {
                outcomes.push((id.clone(), Outcome::Removed));
            }
        }
        outcomes.sort_by(|a, b| a.0.cmp(&b.0));
    }
    if maps.is_empty()
        && let Some(e) = first_error
    {
        return Err(e);
    }
    // Networks loaded only for maps that then failed are not kept running.
    backbones.retain(|b| maps.values().any(|m| m.backbone == b.key));
    locals.retain(|l| maps.values().any(|m| m.local.as_ref() == Some(&l.key)));
    Ok(Loaded {
        maps,
        failed,
        backbones,
        locals,
        outcomes,
    })
}

/// One forward pass on a grey image.
fn warm_up_backbone(net: &dyn Backbone) -> Result<(), LoadError> {
    let pre = net.preprocess();
    let grey = image::RgbImage::from_pixel(pre.width, pre.height, image::Rgb([128, 128, 128]));
    let batch = pre.batch(std::slice::from_ref(&grey)).map_err(|e| {
        backbone::BackboneError::Forward(candle_core::Error::Msg(format!("warm-up input: {e}")))
    })?;
    net.forward(&batch)?;
    Ok(())
}

/// One query with the map's first training feature (and grey cells for a graph-pose map):
/// search, graph and heads all run once.
fn warm_up_map(map: &Map) -> Result<(), MapError> {
    let feature = map.index().row(0).into_owned();
    let cells = map
        .cells_per_image()
        .map(|n| vec![0.5f32; n * feature.len()]);
    map.localize(&crate::map::Query {
        features: &feature,
        cells: cells.as_deref(),
        local: None,
        camera: None,
        options: crate::map::QueryOptions::default(),
    })?;
    Ok(())
}
