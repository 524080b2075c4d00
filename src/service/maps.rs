//! Loading the served maps: every map directory under `--maps`, one backbone instance per
//! distinct (backbone, weights), HNSW search for the large ones, and a warm-up pass.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use crate::backbone::{self, Backbone, BackboneKind, weights};
use crate::index::{HnswParams, Precision};
use crate::map::{MANIFEST_FILE, Map, MapError};

/// A map ready to serve.
pub struct LoadedMap {
    /// Its id: the directory name.
    pub id: String,
    /// The map.
    pub map: Map,
    /// Which backbone queue serves it (index into [`Loaded::backbones`]).
    pub backbone: usize,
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
}

/// One distinct backbone and the weights it was loaded from.
pub struct BackboneInstance {
    /// e.g. `efficientnet-lite0@dc113b01`.
    pub name: String,
    /// The network.
    pub network: Box<dyn Backbone>,
}

/// Everything loaded.
pub struct Loaded {
    /// Maps by id.
    pub maps: BTreeMap<String, LoadedMap>,
    /// Maps that failed to load, by id, with the reason (the others are served).
    pub failed: BTreeMap<String, String>,
    /// Backbones, shared by the maps that need the same weights.
    pub backbones: Vec<BackboneInstance>,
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
        /// Its backbone.
        backbone: BackboneKind,
        /// The hash the map records.
        sha256: String,
        /// Where we looked.
        dir: PathBuf,
    },
    /// Loading a backbone failed.
    #[error(transparent)]
    Backbone(#[from] backbone::BackboneError),
    /// Hashing a weights file failed.
    #[error(transparent)]
    Weights(#[from] weights::WeightsError),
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

/// Loads every map under `dir` and the backbones they need, then runs one warm-up query
/// through each map so the first client does not pay for lazy initialisation.
pub fn load(dir: &Path, opts: &LoadOptions) -> Result<Loaded, LoadError> {
    let mut candidates = opts.weights.clone();
    if let Ok(entries) = std::fs::read_dir(&opts.weights_dir) {
        let mut files: Vec<PathBuf> = entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
            .collect();
        files.sort();
        candidates.extend(files);
    }
    // Hash each candidate once, lazily: a directory of several backbones costs only what the
    // maps need.
    let mut hashes: HashMap<PathBuf, String> = HashMap::new();
    let mut by_weights: HashMap<(BackboneKind, String), usize> = HashMap::new();
    let mut backbones: Vec<BackboneInstance> = Vec::new();
    let mut maps = BTreeMap::new();
    let mut failed = BTreeMap::new();
    let mut first_error = None;
    for (id, path) in map_dirs(dir)? {
        // One map's failure (a damaged file, missing weights) must not take the others down.
        let mut load_one = || -> Result<LoadedMap, LoadError> {
            let wrap = |source| LoadError::Map {
                id: id.clone(),
                source: Box::new(source),
            };
            let manifest = Map::read_manifest(&path).map_err(wrap)?;
            let key = (manifest.backbone, manifest.weights_sha256.clone());
            let slot = match by_weights.get(&key) {
                Some(&slot) => slot,
                None => {
                    let preferred = opts.weights_dir.join(weights::file_name(manifest.backbone));
                    let mut file = None;
                    for c in std::iter::once(&preferred).chain(&candidates) {
                        if !c.is_file() {
                            continue;
                        }
                        let sha = match hashes.get(c) {
                            Some(s) => s.clone(),
                            None => {
                                let s = weights::sha256_file(c)?;
                                hashes.insert(c.clone(), s.clone());
                                s
                            }
                        };
                        if sha == manifest.weights_sha256 {
                            file = Some(c.clone());
                            break;
                        }
                    }
                    let Some(file) = file else {
                        return Err(LoadError::NoWeights {
                            id: id.clone(),
                            backbone: manifest.backbone,
                            sha256: manifest.weights_sha256,
                            dir: opts.weights_dir.clone(),
                        });
                    };
                    tracing::info!(backbone = %manifest.backbone, weights = %file.display(), "loading backbone");
                    let network = backbone::load(manifest.backbone, &file)?;
                    backbones.push(BackboneInstance {
                        name: format!(
                            "{}@{}",
                            manifest.backbone,
                            &manifest.weights_sha256[..8.min(manifest.weights_sha256.len())]
                        ),
                        network,
                    });
                    by_weights.insert(key, backbones.len() - 1);
                    backbones.len() - 1
                }
            };
            let mut map = Map::load(&path, Some(&manifest.weights_sha256)).map_err(wrap)?;
            map.store_features(opts.precision);
            if map.len() > opts.hnsw_threshold {
                map.use_hnsw(opts.hnsw);
            }
            tracing::info!(
                map = %id,
                images = map.len(),
                search = map.search_kind(),
                feature_mib = map.index().bytes() as f64 / (1 << 20) as f64,
                version = map.version(),
                "loaded map"
            );
            Ok(LoadedMap {
                id: id.clone(),
                map,
                backbone: slot,
            })
        };
        match load_one() {
            Ok(m) => {
                maps.insert(id, m);
            }
            Err(e) => {
                tracing::error!(map = %id, path = %path.display(), error = %e, "map not loaded; serving the others");
                failed.insert(id, e.to_string());
                first_error.get_or_insert(e);
            }
        }
    }
    if maps.is_empty()
        && let Some(e) = first_error
    {
        return Err(e);
    }
    warm_up(&maps, &backbones)?;
    Ok(Loaded {
        maps,
        failed,
        backbones,
    })
}

/// One forward pass per backbone and one query per map, on a grey image.
fn warm_up(
    maps: &BTreeMap<String, LoadedMap>,
    backbones: &[BackboneInstance],
) -> Result<(), LoadError> {
    for m in maps.values() {
        let net = &backbones[m.backbone].network;
        let pre = net.preprocess();
        let grey = image::RgbImage::from_pixel(pre.width, pre.height, image::Rgb([128, 128, 128]));
        let wrap = |source| LoadError::Map {
            id: m.id.clone(),
            source: Box::new(source),
        };
        let batch = pre
            .batch(std::slice::from_ref(&grey))
            .map_err(|e| wrap(MapError::Model(candle_core::Error::Msg(e.to_string()))))?;
        let pooled = net.forward(&batch)?.pooled;
        let feature = pooled
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .map_err(|e| wrap(MapError::Model(e)))?;
        m.map.localize(&feature, None).map_err(wrap)?;
    }
    Ok(())
}
