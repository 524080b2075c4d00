//! Nearest-neighbour search over feature vectors by L2 distance.
//!
//! Exact search: for the few thousand images of a scene it is one pass over a contiguous matrix
//! per query, and it is the reference an approximate index is measured against. Above a size
//! threshold the server switches to an HNSW graph ([`HnswIndex`], the `instant-distance` crate),
//! which searches the same stored rows rather than a copy of them. Rows can be stored as f16
//! ([`Precision::F16`]) to halve a large map's memory; distances are still computed in f32.

use std::borrow::Cow;
use std::sync::Arc;

use half::f16;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;

/// Why an index could not be built or queried.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IndexError {
    /// The data length is not a multiple of the dimension, or the dimension is zero.
    #[error("{len} values do not form rows of dimension {dim}")]
    BadShape {
        /// Number of values.
        len: usize,
        /// Row dimension.
        dim: usize,
    },
    /// A query has the wrong dimension.
    #[error("query of dimension {got}, index of dimension {expected}")]
    QueryDim {
        /// The index's dimension.
        expected: usize,
        /// The query's.
        got: usize,
    },
    /// Fewer candidates than neighbours asked for.
    #[error("asked for {k} neighbours but only {available} candidates remain")]
    TooFewCandidates {
        /// Neighbours asked for.
        k: usize,
        /// Candidates left after exclusions.
        available: usize,
    },
    /// A value is NaN or infinite.
    #[error("feature vector has a non-finite value")]
    NotFinite,
    /// A stored HNSW graph could not be read, or is not a graph over these rows.
    #[error("stored HNSW graph: {0}")]
    Stored(String),
}

/// One search result.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Neighbor {
    /// Row of the indexed vector.
    pub index: usize,
    /// L2 distance to the query.
    pub distance: f32,
}

/// How an index stores its rows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    /// 4 bytes per value, exactly what the backbone produced.
    #[default]
    F32,
    /// 2 bytes per value (IEEE half, round to nearest); the query stays f32.
    F16,
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Self::F32),
            "f16" => Ok(Self::F16),
            _ => Err(format!("unknown precision {s:?} (f32 or f16)")),
        }
    }
}

#[derive(Debug, Clone)]
enum Rows {
    F32(Vec<f32>),
    F16(Vec<f16>),
}

/// Exact L2 index over row-major vectors.
#[derive(Debug, Clone)]
pub struct ExactIndex {
    rows: Rows,
    len: usize,
    dim: usize,
}

impl ExactIndex {
    /// Indexes `data`, rows of `dim` values.
    pub fn new(data: Vec<f32>, dim: usize) -> Result<Self, IndexError> {
        if dim == 0 || !data.len().is_multiple_of(dim) {
            return Err(IndexError::BadShape {
                len: data.len(),
                dim,
            });
        }
        if data.iter().any(|v| !v.is_finite()) {
            return Err(IndexError::NotFinite);
        }
        Ok(Self {
            len: data.len() / dim,
            rows: Rows::F32(data),
            dim,
        })
    }

    /// The same rows stored at `precision` (values beyond f16's range saturate to +-65504,
    /// so every row stays finite).
    pub fn with_precision(mut self, precision: Precision) -> Self {
        self.set_precision(precision);
        self
    }

    /// Converts the stored rows to `precision` in place.
    pub fn set_precision(&mut self, precision: Precision) {
        let rows = std::mem::replace(&mut self.rows, Rows::F32(Vec::new()));
        self.rows = match (rows, precision) {
            (Rows::F32(v), Precision::F16) => Rows::F16(
                v.iter()
                    .map(|&x| f16::from_f32(x.clamp(-f16::MAX.to_f32(), f16::MAX.to_f32())))
                    .collect(),
            ),
            (Rows::F16(v), Precision::F32) => Rows::F32(v.iter().map(|x| x.to_f32()).collect()),
            (rows, _) => rows,
        };
    }

    /// How the rows are stored.
    pub fn precision(&self) -> Precision {
        match self.rows {
            Rows::F32(_) => Precision::F32,
            Rows::F16(_) => Precision::F16,
        }
    }

    /// Bytes the rows occupy.
    pub fn bytes(&self) -> usize {
        match &self.rows {
            Rows::F32(v) => v.len() * 4,
            Rows::F16(v) => v.len() * 2,
        }
    }

    /// Number of indexed vectors.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when nothing is indexed.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Vector dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Row `i` as f32 (borrowed when stored as f32).
    pub fn row(&self, i: usize) -> Cow<'_, [f32]> {
        let span = i * self.dim..(i + 1) * self.dim;
        match &self.rows {
            Rows::F32(v) => Cow::Borrowed(&v[span]),
            Rows::F16(v) => Cow::Owned(v[span].iter().map(|x| x.to_f32()).collect()),
        }
    }

    /// L2 distance from `query` to row `i`.
    pub fn distance(&self, query: &[f32], i: usize) -> f32 {
        self.squared_distance(query, i).sqrt()
    }

    /// Squared L2 distance from `query` to row `i`: the quantity [`ExactIndex::search`] ranks by.
    pub fn squared_distance(&self, query: &[f32], i: usize) -> f32 {
        let span = i * self.dim..(i + 1) * self.dim;
        match &self.rows {
            Rows::F32(v) => squared_l2(query, &v[span]),
            Rows::F16(v) => squared_l2_f16(query, &v[span]),
        }
    }

    /// L2 distance between rows `i` and `j`, without allocating.
    fn row_distance(&self, i: usize, j: usize) -> f32 {
        let span = |r: usize| r * self.dim..(r + 1) * self.dim;
        match &self.rows {
            Rows::F32(v) => squared_l2(&v[span(i)], &v[span(j)]).sqrt(),
            Rows::F16(v) => {
                let mut buf = [0f32; 256];
                v[span(i)]
                    .chunks(256)
                    .zip(v[span(j)].chunks(256))
                    .map(|(x, y)| {
                        let x32 = &mut buf[..x.len()];
                        x.convert_to_f32_slice(x32);
                        squared_l2_f16(x32, y)
                    })
                    .sum::<f32>()
                    .sqrt()
            }
        }
    }

    /// All rows, row-major, as f32 (borrowed when stored as f32).
    pub fn data(&self) -> Cow<'_, [f32]> {
        match &self.rows {
            Rows::F32(v) => Cow::Borrowed(v),
            Rows::F16(v) => {
                let mut out = vec![0f32; v.len()];
                v.convert_to_f32_slice(&mut out);
                Cow::Owned(out)
            }
        }
    }

    /// The `k` nearest rows to `query`, closest first, skipping rows for which `exclude` holds.
    /// Ties are broken by row index, so results are deterministic.
    pub fn search(
        &self,
        query: &[f32],
        k: usize,
        exclude: impl Fn(usize) -> bool,
    ) -> Result<Vec<Neighbor>, IndexError> {
        check_query(query, self.dim)?;
        // One storage match per search, not per row, so each arm's loop is a plain kernel.
        let d = self.dim;
        let scan = |dist: &dyn Fn(usize) -> f32| -> Vec<(f32, usize)> {
            (0..self.len)
                .filter(|&i| !exclude(i))
                .map(|i| (dist(i), i))
                .collect()
        };
        let mut candidates = match &self.rows {
            Rows::F32(v) => scan(&|i| squared_l2(query, &v[i * d..(i + 1) * d])),
            Rows::F16(v) => scan(&|i| squared_l2_f16(query, &v[i * d..(i + 1) * d])),
        };
        if candidates.len() < k {
            return Err(IndexError::TooFewCandidates {
                k,
                available: candidates.len(),
            });
        }
        let order = |a: &(f32, usize), b: &(f32, usize)| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1));
        if k < candidates.len() && k > 0 {
            candidates.select_nth_unstable_by(k - 1, order);
        }
        candidates.truncate(k);
        candidates.sort_unstable_by(order);
        Ok(candidates
            .into_iter()
            .map(|(d, index)| Neighbor {
                index,
                distance: d.sqrt(),
            })
            .collect())
    }

    /// For every indexed row, its `k` nearest other rows (never itself), skipping pairs for
    /// which `exclude(i, j)` holds; rows are searched in parallel.
    pub fn self_knn(
        &self,
        k: usize,
        exclude: impl Fn(usize, usize) -> bool + Sync,
    ) -> Result<Vec<Vec<Neighbor>>, IndexError> {
        (0..self.len())
            .into_par_iter()
            .map(|i| self.search(&self.row(i), k, |j| j == i || exclude(i, j)))
            .collect()
    }
}

/// HNSW build and search parameters.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HnswParams {
    /// Candidate list size while building (quality of the graph).
    pub ef_construction: usize,
    /// Candidate list size while searching; raised to K when K is larger.
    pub ef_search: usize,
    /// Seed of the level assignment, so a rebuilt index is the same index.
    pub seed: u64,
}

impl Default for HnswParams {
    fn default() -> Self {
        Self {
            ef_construction: 100,
            ef_search: 100,
            seed: 0,
        }
    }
}

/// An `instant-distance` point: a stored row (by reference, so the graph holds no second copy
/// of the vectors) or a query.
#[derive(Clone)]
enum Feature {
    Row(Arc<ExactIndex>, usize),
    Query(Vec<f32>),
}

thread_local! {
    /// The rows a stored graph's points are read against ([`HnswIndex::from_bytes`]): a point
    /// is stored as its row number, and serde gives `Deserialize` no other way to reach them.
    static STORED_ROWS: std::cell::RefCell<Option<Arc<ExactIndex>>> =
        const { std::cell::RefCell::new(None) };
}

impl serde::Serialize for Feature {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Feature::Row(_, i) => s.serialize_u32(*i as u32),
            Feature::Query(_) => Err(serde::ser::Error::custom("a query is not stored")),
        }
    }
}

impl<'de> serde::Deserialize<'de> for Feature {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let i = <u32 as serde::Deserialize>::deserialize(d)? as usize;
        let rows = STORED_ROWS
            .with(|r| r.borrow().clone())
            .ok_or_else(|| serde::de::Error::custom("no rows to read a stored graph against"))?;
        if i >= rows.len() {
            return Err(serde::de::Error::custom(format!(
                "row {i} of a graph over {} rows",
                rows.len()
            )));
        }
        Ok(Feature::Row(rows, i))
    }
}

impl instant_distance::Point for Feature {
    fn distance(&self, other: &Self) -> f32 {
        match (self, other) {
            (Feature::Row(rows, i), Feature::Row(_, j)) => rows.row_distance(*i, *j),
            (Feature::Row(rows, i), Feature::Query(q))
            | (Feature::Query(q), Feature::Row(rows, i)) => rows.distance(q, *i),
            (Feature::Query(a), Feature::Query(b)) => squared_l2(a, b).sqrt(),
        }
    }
}

/// Approximate L2 index: a hierarchical navigable small-world graph over the rows.
pub struct HnswIndex {
    map: instant_distance::HnswMap<Feature, usize>,
    dim: usize,
    len: usize,
    params: HnswParams,
}

impl HnswIndex {
    /// Builds the graph over the rows of `exact` (parallel over the cores).
    pub fn build(exact: &Arc<ExactIndex>, params: HnswParams) -> Self {
        let points: Vec<Feature> = (0..exact.len())
            .map(|i| Feature::Row(Arc::clone(exact), i))
            .collect();
        let values: Vec<usize> = (0..exact.len()).collect();
        let map = instant_distance::Builder::default()
            .ef_construction(params.ef_construction)
            .ef_search(params.ef_search)
            .seed(params.seed)
            .build(points, values);
        Self {
            map,
            dim: exact.dim(),
            len: exact.len(),
            params,
        }
    }

    /// The graph as bytes, for a map to store: its rows by number (not their values) and its
    /// links, so loading it costs a read instead of a build.
    pub fn to_bytes(&self) -> Result<Vec<u8>, IndexError> {
        postcard::to_stdvec(&self.map).map_err(|e| IndexError::Stored(e.to_string()))
    }

    /// A graph written by [`HnswIndex::to_bytes`] over the rows of `exact`, searched with the
    /// parameters it was built with, `params` (instant-distance stores `ef_search` in the graph:
    /// the caller checks they are the ones it wants).
    pub fn from_bytes(
        bytes: &[u8],
        exact: &Arc<ExactIndex>,
        params: HnswParams,
    ) -> Result<Self, IndexError> {
        struct Clear;
        impl Drop for Clear {
            fn drop(&mut self) {
                STORED_ROWS.with(|r| r.borrow_mut().take());
            }
        }
        STORED_ROWS.with(|r| *r.borrow_mut() = Some(Arc::clone(exact)));
        let _clear = Clear;
        let map: instant_distance::HnswMap<Feature, usize> =
            postcard::from_bytes(bytes).map_err(|e| IndexError::Stored(e.to_string()))?;
        let points = map.iter().count();
        if points != exact.len() || map.values.iter().any(|&v| v >= exact.len()) {
            return Err(IndexError::Stored(format!(
                "{points} points for {} rows",
                exact.len()
            )));
        }
        Ok(Self {
            map,
            dim: exact.dim(),
            len: exact.len(),
            params,
        })
    }

    /// The parameters it was built with.
    pub fn params(&self) -> HnswParams {
        self.params
    }

    /// Number of indexed rows.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True when nothing is indexed.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Up to the `k` nearest rows found, closest first.
    pub fn search(&self, query: &[f32], k: usize) -> Result<Vec<Neighbor>, IndexError> {
        check_query(query, self.dim)?;
        if k > self.len.min(self.params.ef_search) {
            return Err(IndexError::TooFewCandidates {
                k,
                available: self.len.min(self.params.ef_search),
            });
        }
        let mut search = instant_distance::Search::default();
        let found: Vec<Neighbor> = self
            .map
            .search(&Feature::Query(query.to_vec()), &mut search)
            .take(k)
            .map(|item| Neighbor {
                index: *item.value,
                distance: item.distance,
            })
            .collect();
        if found.len() < k {
            return Err(IndexError::TooFewCandidates {
                k,
                available: found.len(),
            });
        }
        Ok(found)
    }
}

/// A query must have the index's dimension and finite values.
fn check_query(query: &[f32], dim: usize) -> Result<(), IndexError> {
    if query.len() != dim {
        return Err(IndexError::QueryDim {
            expected: dim,
            got: query.len(),
        });
    }
    if query.iter().any(|v| !v.is_finite()) {
        return Err(IndexError::NotFinite);
    }
    Ok(())
}

/// Squared L2 distance to an f16 row, converted a block at a time on the stack (F16C when the CPU
/// has it) so the f32 kernel below does the arithmetic.
fn squared_l2_f16(a: &[f32], b: &[f16]) -> f32 {
    let mut buf = [0f32; 256];
    a.chunks(256)
        .zip(b.chunks(256))
        .map(|(x, y)| {
            let y32 = &mut buf[..y.len()];
            y.convert_to_f32_slice(y32);
            squared_l2(x, y32)
        })
        .sum()
}

/// Squared L2 distance; eight independent accumulators let the compiler vectorise the loop.
fn squared_l2(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| (x - y) * (x - y))
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            let d = x[i] - y[i];
            acc[i] += d * d;
        }
    }
    acc.iter().sum::<f32>() + tail
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_first_self_excluded_ties_by_index() {
        // Points on a line at 0, 1, 2, 3, 10 (dimension 2, second coordinate zero).
        let data: Vec<f32> = [0.0, 1.0, 2.0, 3.0, 10.0]
            .iter()
            .flat_map(|&x| [x, 0.0])
            .collect();
        let idx = ExactIndex::new(data, 2).unwrap();
        let r = idx.search(&[1.4, 0.0], 3, |_| false).unwrap();
        assert_eq!(r.iter().map(|n| n.index).collect::<Vec<_>>(), [1, 2, 0]);
        assert!((r[0].distance - 0.4).abs() < 1e-6);
        // Query at 2: rows 1 and 3 tie at distance 1; the lower index comes first.
        let all = idx.self_knn(2, |_, _| false).unwrap();
        assert_eq!(all[2].iter().map(|n| n.index).collect::<Vec<_>>(), [1, 3]);
        assert!(
            all.iter()
                .enumerate()
                .all(|(i, nb)| nb.iter().all(|n| n.index != i))
        );
        // Excluding neighbours within one row of each other.
        let far = idx.self_knn(1, |i, j| i.abs_diff(j) <= 1).unwrap();
        assert_eq!(far[0][0].index, 2);
        assert_eq!(
            idx.self_knn(5, |_, _| false).unwrap_err(),
            IndexError::TooFewCandidates { k: 5, available: 4 }
        );
    }

    #[test]
    fn shapes_and_values_are_checked() {
        assert!(ExactIndex::new(vec![1.0; 5], 2).is_err());
        assert!(ExactIndex::new(vec![f32::NAN; 2], 2).is_err());
        let idx = ExactIndex::new(vec![0.0; 4], 2).unwrap();
        assert!(matches!(
            idx.search(&[0.0; 3], 1, |_| false),
            Err(IndexError::QueryDim { .. })
        ));
    }

    #[test]
    fn hnsw_finds_the_exact_neighbours_on_clustered_data() {
        let mut data = Vec::new();
        for i in 0..2000 {
            let c = (i % 20) as f32;
            for d in 0..16 {
                data.push(c + ((i * 31 + d * 7) % 97) as f32 / 970.0);
            }
        }
        let exact = Arc::new(ExactIndex::new(data, 16).unwrap());
        let hnsw = HnswIndex::build(&exact, HnswParams::default());
        let (mut hit, mut total) = (0, 0);
        for q in (0..2000).step_by(37) {
            let truth: Vec<usize> = exact
                .search(&exact.row(q), 10, |_| false)
                .unwrap()
                .iter()
                .map(|n| n.index)
                .collect();
            let found = hnsw.search(&exact.row(q), 10).unwrap();
            assert!(found.windows(2).all(|w| w[0].distance <= w[1].distance));
            hit += found.iter().filter(|n| truth.contains(&n.index)).count();
            total += 10;
        }
        let recall = hit as f64 / total as f64;
        assert!(recall > 0.9, "recall@10 {recall}");
        assert!(hnsw.search(&[0.0; 3], 1).is_err());
        assert!(hnsw.search(&exact.row(0), 101).is_err());
    }

    #[test]
    fn a_stored_graph_searches_as_the_built_one() {
        let data: Vec<f32> = (0..500 * 8)
            .map(|i| ((i * 37 % 101) as f32 / 10.0).sin())
            .collect();
        let exact = Arc::new(ExactIndex::new(data, 8).unwrap());
        let params = HnswParams {
            ef_search: 40,
            ..HnswParams::default()
        };
        let built = HnswIndex::build(&exact, params);
        let bytes = built.to_bytes().unwrap();
        let loaded = HnswIndex::from_bytes(&bytes, &exact, params).unwrap();
        for q in (0..500).step_by(13) {
            assert_eq!(
                built.search(&exact.row(q), 10).unwrap(),
                loaded.search(&exact.row(q), 10).unwrap()
            );
        }
        // Over other rows, or damaged: refused, never a graph pointing past the rows.
        let fewer = Arc::new(ExactIndex::new(vec![0.0; 100 * 8], 8).unwrap());
        assert!(matches!(
            HnswIndex::from_bytes(&bytes, &fewer, params),
            Err(IndexError::Stored(_))
        ));
        assert!(HnswIndex::from_bytes(&bytes[..bytes.len() / 2], &exact, params).is_err());
        // The rows a load reads against are not left behind for the next one.
        assert!(STORED_ROWS.with(|r| r.borrow().is_none()));
    }

    #[test]
    fn f16_rows_give_f32_distances_to_half_precision() {
        let data: Vec<f32> = (0..64 * 300)
            .map(|i| ((i * 7919) % 1000) as f32 / 37.0)
            .collect();
        let full = ExactIndex::new(data.clone(), 300).unwrap();
        let half = full.clone().with_precision(Precision::F16);
        assert_eq!(half.precision(), Precision::F16);
        assert_eq!(half.bytes() * 2, full.bytes());
        let q = &data[5 * 300..6 * 300];
        for i in 0..64 {
            let (a, b) = (full.distance(q, i), half.distance(q, i));
            // Each stored value moves by at most 2^-11 of itself (11 significant bits), so the
            // distance moves by at most the norm of that rounding: sqrt(dim) * max|v| * 2^-11.
            let bound = (300f32).sqrt() * (999.0 / 37.0) * 2f32.powi(-11);
            assert!((a - b).abs() <= bound, "row {i}: {a} vs {b}");
            assert!((half.row_distance(5, i) - half.distance(&half.row(5), i)).abs() < 1e-3);
        }
        assert_eq!(half.search(q, 1, |_| false).unwrap()[0].index, 5);
        // Out-of-range values saturate instead of becoming infinite.
        let big = ExactIndex::new(vec![1e6, -1e6], 2)
            .unwrap()
            .with_precision(Precision::F16);
        assert!(big.row(0).iter().all(|v| v.is_finite()));
        let back = half.with_precision(Precision::F32);
        assert!(
            back.data()
                .iter()
                .zip(&data)
                .all(|(a, b)| (a - b).abs() <= 1e-3 * b.abs().max(1.0))
        );
        assert_eq!("f16".parse::<Precision>(), Ok(Precision::F16));
        assert!("f8".parse::<Precision>().is_err());
    }

    #[test]
    fn distance_matches_the_definition_on_long_vectors() {
        let a: Vec<f32> = (0..1283).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..1283).map(|i| (i as f32 * 0.11).cos()).collect();
        let naive: f32 = a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum();
        assert!((squared_l2(&a, &b) - naive).abs() / naive < 1e-5);
    }
}
