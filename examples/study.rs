//! The Pose-GNN design study on the 7-Scenes development split (EXPERIMENTS.md):
//! node-pose vs graph-pose, WL vs GCN, error against K, backbone against backbone, and the
//! training-time choices (dropout, edge dropout, temporal exclusion).
//!
//! Every choice is made on the validation part of the training split (its last 20 %, in
//! order); the test split is used once, for the final table, by models retrained on the whole
//! training split with the chosen settings.
//!
//! ```text
//! cargo run --release --example study -- --dataset ../shared/data/7scenes/redkitchen --out docs/study
//! ```

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use posegnn::backbone::{self, BackboneKind};
use posegnn::dataset::features::{FeatureCache, extract, extract_cells};
use posegnn::dataset::seven_scenes::SplitFiles;
use posegnn::eval::{Line, plot_lines};
use posegnn::map::TrainConfig;
use posegnn::model::{LayerKind, Readout};
use posegnn::pose::Pose;
use posegnn::train::{Cells, Extracted, Family, MapOptions, build_map_from_features};
use posegnn::weights;
use serde::Serialize;

#[derive(Parser)]
struct Args {
    /// The scene (7-Scenes layout) with split-train.txt / split-test.txt.
    #[arg(long, default_value = "../shared/data/7scenes/redkitchen")]
    dataset: PathBuf,
    /// Directory of the backbones' weight files.
    #[arg(long, default_value = "../shared/weights")]
    weights_dir: PathBuf,
    /// Where results.json, tables.md and the plots go.
    #[arg(long, default_value = "docs/study")]
    out: PathBuf,
    /// Graph-pose epochs (passes over the training images).
    #[arg(long, default_value_t = 30)]
    graph_epochs: usize,
    /// Node-pose epochs (full-graph steps).
    #[arg(long, default_value_t = 500)]
    node_epochs: usize,
    /// Seeds per setting (results are their mean).
    #[arg(long, default_value_t = 1)]
    seeds: u64,
    /// Only these experiments (comma-separated: models, k, choices, final); all by default.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Choose the final table's K from this earlier results.json (e.g. the K sweep's) instead.
    #[arg(long)]
    choose_from: Option<PathBuf>,
}

/// One backbone's features of every frame of the split.
struct Data {
    kind: BackboneKind,
    dim: usize,
    cells_per_image: usize,
    weights_sha256: String,
    preprocess: posegnn::image::Preprocess,
    train: Part,
    val: Part,
    test: Part,
    /// The whole training split (train + val), for the final models.
    full: Part,
}

#[derive(Clone)]
struct Part {
    frames: Vec<posegnn::dataset::Frame>,
    pooled: Vec<f32>,
    cells: Vec<f32>,
}

impl Part {
    fn truth(&self) -> Vec<Pose> {
        self.frames.iter().map(|f| f.pose).collect()
    }
}

/// One trained and evaluated setting.
#[derive(Debug, Clone, Serialize, serde::Deserialize)]
struct Row {
    experiment: String,
    backbone: String,
    model: String,
    layer: String,
    k: usize,
    setting: String,
    on: String,
    median_translation_m: f64,
    median_rotation_deg: f64,
    mean_translation_m: f64,
    nearest_neighbor_median_m: f64,
    nearest_neighbor_median_deg: f64,
    mlp_median_m: Option<f64>,
    seconds: f64,
    seeds: u64,
}

#[derive(Clone)]
struct Setting {
    family: Family,
    layer: LayerKind,
    /// Node-pose: the training graph's K (and the query's); graph-pose: the cell graph's.
    k: usize,
    dropout: f32,
    edge_dropout: f32,
    exclude_adjacent: usize,
    label: String,
}

impl Setting {
    fn node(layer: LayerKind, k: usize) -> Self {
        Self {
            family: Family::NodePose,
            layer,
            k,
            dropout: 0.0,
            edge_dropout: 0.0,
            exclude_adjacent: 10,
            label: "default".into(),
        }
    }

    fn graph(layer: LayerKind, k: usize, readout: Readout) -> Self {
        Self {
            family: Family::GraphPose { k, readout },
            layer,
            k,
            dropout: 0.0,
            edge_dropout: 0.0,
            exclude_adjacent: 10,
            label: match readout {
                Readout::Mean => "default".into(),
                Readout::Max => "max readout".into(),
            },
        }
    }
}

fn load(a: &Args, kind: BackboneKind, file: &str) -> Result<Data> {
    let weights_path = a.weights_dir.join(file);
    let sha = weights::sha256_file(&weights_path)
        .with_context(|| format!("weights {}", weights_path.display()))?;
    let net = backbone::load(kind, &weights_path)?;
    let split = posegnn::dataset::load(
        &a.dataset,
        &SplitFiles {
            train: Some(a.dataset.join("split-train.txt")),
            test: Some(a.dataset.join("split-test.txt")),
        },
    )?;
    let cache = FeatureCache::new(&FeatureCache::default_dir(), &a.dataset, kind.name(), &sha);
    let part = |frames: Vec<posegnn::dataset::Frame>| -> Result<Part> {
        let pooled = extract(net.as_ref(), &frames, Some(&cache), 8, true)?;
        let (cells, _) = extract_cells(net.as_ref(), &frames, Some(&cache), 8, true)?;
        Ok(Part {
            frames,
            pooled,
            cells,
        })
    };
    let mut train_frames = split.train;
    let full = part(train_frames.clone())?;
    let n_val = (train_frames.len() as f64 * 0.2).round() as usize;
    let val_frames = train_frames.split_off(train_frames.len() - n_val);
    let dim = net.feature_dim();
    let cells_per_image = full.cells.len() / (full.frames.len() * dim).max(1);
    let n_train = train_frames.len();
    let slice = |from: usize, to: usize, frames: Vec<posegnn::dataset::Frame>| Part {
        frames,
        pooled: full.pooled[from * dim..to * dim].to_vec(),
        cells: full.cells[from * cells_per_image * dim..to * cells_per_image * dim].to_vec(),
    };
    let train = slice(0, n_train, train_frames);
    let val = slice(n_train, n_train + n_val, val_frames);
    Ok(Data {
        kind,
        dim,
        cells_per_image,
        weights_sha256: sha,
        preprocess: net.preprocess(),
        test: part(split.test)?,
        train,
        val,
        full,
    })
}

/// Trains `s` on `train` (mean over `seeds`) and evaluates it on `eval`.
fn run(
    a: &Args,
    d: &Data,
    s: &Setting,
    train: &Part,
    eval: &Part,
    experiment: &str,
    on: &str,
) -> Result<Row> {
    let started = Instant::now();
    let mut t = Vec::new();
    let mut r = Vec::new();
    let mut mt = Vec::new();
    let mut nn = (0.0, 0.0);
    let mut mlp = Vec::new();
    for seed in 0..a.seeds {
        let graph = matches!(s.family, Family::GraphPose { .. });
        let opts = MapOptions {
            family: s.family,
            dataset: a.dataset.clone(),
            split: SplitFiles::default(),
            backbone: d.kind,
            weights: PathBuf::new(),
            // Graph-pose maps still search K training images for the confidence.
            k: if graph { 20 } else { s.k },
            exclude_adjacent: s.exclude_adjacent,
            train: TrainConfig {
                kind: s.layer,
                epochs: if graph { a.graph_epochs } else { a.node_epochs },
                dropout: s.dropout,
                edge_dropout: s.edge_dropout,
                seed,
                ..TrainConfig::default()
            },
            validation_fraction: 0.0,
            cache_dir: None,
            batch_size: 8,
            progress: false,
            geometry: None,
        };
        let built = build_map_from_features(
            &opts,
            Extracted {
                train_frames: &train.frames,
                train_features: &train.pooled,
                val_frames: &[],
                val_features: &[],
                cells: graph.then_some(Cells {
                    train: &train.cells,
                    val: &[],
                    per_image: d.cells_per_image,
                }),
                dim: d.dim,
                weights_sha256: d.weights_sha256.clone(),
                preprocess: d.preprocess,
            },
        )?;
        let queries = posegnn::eval::EvalQueries::coarse(
            &eval.pooled,
            graph.then_some(eval.cells.as_slice()),
        );
        let ev = posegnn::eval::evaluate(&built.map, &queries, &eval.truth())?;
        t.push(ev.report.model.median_translation_m);
        r.push(ev.report.model.median_rotation_deg);
        mt.push(ev.report.model.mean_translation_m);
        let n = ev.report.baselines.nearest_neighbor;
        nn = (n.median_translation_m, n.median_rotation_deg);
        if !graph {
            mlp.push(ev.report.baselines.mlp.median_translation_m);
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len().max(1) as f64;
    let row = Row {
        experiment: experiment.into(),
        backbone: d.kind.name().into(),
        model: s.family.name().into(),
        layer: s.layer.name().into(),
        k: s.k,
        setting: s.label.clone(),
        on: on.into(),
        median_translation_m: mean(&t),
        median_rotation_deg: mean(&r),
        mean_translation_m: mean(&mt),
        nearest_neighbor_median_m: nn.0,
        nearest_neighbor_median_deg: nn.1,
        mlp_median_m: (!mlp.is_empty()).then(|| mean(&mlp)),
        seconds: started.elapsed().as_secs_f64(),
        seeds: a.seeds,
    };
    println!(
        "{:<8} {:<18} {:<10} {:<3} K={:<3} {:<22} {:<10} {:.3} m {:>6.2} deg (NN {:.3} m{}) {:.0} s",
        row.experiment,
        row.backbone,
        row.model,
        row.layer,
        row.k,
        row.setting,
        row.on,
        row.median_translation_m,
        row.median_rotation_deg,
        row.nearest_neighbor_median_m,
        row.mlp_median_m
            .map_or(String::new(), |m| format!(", mlp {m:.3} m")),
        row.seconds
    );
    Ok(row)
}

fn table(rows: &[&Row]) -> String {
    let mut s = String::from(
        "| backbone | model | layer | K | setting | median m | median deg | NN median m | NN median deg | mlp median m |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        s += &format!(
            "| {} | {} | {} | {} | {} | {:.3} | {:.2} | {:.3} | {:.2} | {} |\n",
            r.backbone,
            r.model,
            r.layer,
            r.k,
            r.setting,
            r.median_translation_m,
            r.median_rotation_deg,
            r.nearest_neighbor_median_m,
            r.nearest_neighbor_median_deg,
            r.mlp_median_m.map_or("".into(), |m| format!("{m:.3}"))
        );
    }
    s
}

fn main() -> Result<()> {
    posegnn::cli::init_logging();
    let a = Args::parse();
    std::fs::create_dir_all(&a.out)?;
    let want = |e: &str| a.only.is_empty() || a.only.iter().any(|o| o == e);
    let started = Instant::now();
    let data = [
        load(
            &a,
            BackboneKind::EfficientNetLite0,
            "efficientnet_lite0.safetensors",
        )?,
        load(
            &a,
            BackboneKind::MobileNetV2,
            "mobilenetv2_imagenet_nohead.safetensors",
        )?,
    ];
    let mut rows: Vec<Row> = Vec::new();
    let ks = [1usize, 2, 5, 10, 20, 35, 50];
    for d in &data {
        println!(
            "{}: {} train / {} validation / {} test frames, {} cells of {} per image",
            d.kind.name(),
            d.train.frames.len(),
            d.val.frames.len(),
            d.test.frames.len(),
            d.cells_per_image,
            d.dim
        );
        if want("models") {
            for s in [
                Setting::node(LayerKind::Wl, 20),
                Setting::node(LayerKind::Gcn, 20),
                Setting::graph(LayerKind::Wl, 8, Readout::Mean),
                Setting::graph(LayerKind::Gcn, 8, Readout::Mean),
                Setting::graph(LayerKind::Wl, 8, Readout::Max),
            ] {
                rows.push(run(&a, d, &s, &d.train, &d.val, "models", "validation")?);
            }
        }
        if want("k") {
            for &k in &ks {
                rows.push(run(
                    &a,
                    d,
                    &Setting::node(LayerKind::Wl, k),
                    &d.train,
                    &d.val,
                    "k",
                    "validation",
                )?);
                // A 7x7 map has 48 other cells.
                let ck = k.min(d.cells_per_image - 1);
                rows.push(run(
                    &a,
                    d,
                    &Setting::graph(LayerKind::Wl, ck, Readout::Mean),
                    &d.train,
                    &d.val,
                    "k",
                    "validation",
                )?);
            }
        }
    }
    if want("choices") {
        let d = &data[0];
        let base = Setting::node(LayerKind::Wl, 20);
        let choices = [
            Setting {
                dropout: 0.2,
                label: "dropout 0.2".into(),
                ..base.clone()
            },
            Setting {
                edge_dropout: 0.2,
                label: "edge dropout 0.2".into(),
                ..base.clone()
            },
            Setting {
                exclude_adjacent: 0,
                label: "no temporal exclusion".into(),
                ..base.clone()
            },
            Setting {
                exclude_adjacent: 30,
                label: "exclude +-30 frames".into(),
                ..base.clone()
            },
            base.clone(),
        ];
        for s in choices {
            rows.push(run(&a, d, &s, &d.train, &d.val, "choices", "validation")?);
        }
        let g = Setting::graph(LayerKind::Wl, 8, Readout::Mean);
        rows.push(run(
            &a,
            d,
            &Setting {
                dropout: 0.2,
                label: "dropout 0.2".into(),
                ..g.clone()
            },
            &d.train,
            &d.val,
            "choices",
            "validation",
        )?);
    }
    // The final table: per backbone and model, the K with the lowest validation error, then
    // retrained on the whole training split and tested once.
    if want("final") {
        let earlier: Vec<Row> = match &a.choose_from {
            Some(p) => serde_json::from_str(
                &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            )?,
            None => Vec::new(),
        };
        for d in &data {
            for family in ["node-pose", "graph-pose"] {
                // With an earlier sweep, K comes from it alone (one protocol for every K).
                let pool = if earlier.is_empty() { &rows } else { &earlier };
                let best = pool
                    .iter()
                    .filter(|r| {
                        r.on == "validation"
                            && r.backbone == d.kind.name()
                            && r.model == family
                            && r.layer == "wl"
                            && r.setting == "default"
                    })
                    .min_by(|x, y| x.median_translation_m.total_cmp(&y.median_translation_m))
                    .map(|r| r.k);
                let k = best.unwrap_or(if family == "node-pose" { 20 } else { 8 });
                let s = if family == "node-pose" {
                    Setting::node(LayerKind::Wl, k)
                } else {
                    Setting::graph(LayerKind::Wl, k, Readout::Mean)
                };
                rows.push(run(&a, d, &s, &d.full, &d.test, "final", "test")?);
            }
        }
    }

    // Outputs: every row, the tables, the K figure.
    std::fs::write(
        a.out.join("results.json"),
        serde_json::to_string_pretty(&rows)?,
    )?;
    let mut md = String::new();
    let mut by: BTreeMap<&str, Vec<&Row>> = BTreeMap::new();
    for r in &rows {
        by.entry(r.experiment.as_str()).or_default().push(r);
    }
    for (e, rs) in &by {
        md += &format!("### {e} ({})\n\n{}\n", rs[0].on, table(rs));
    }
    std::fs::write(a.out.join("tables.md"), &md)?;
    if want("k") {
        let mut lines = Vec::new();
        let names: Vec<String> = data
            .iter()
            .flat_map(|d| {
                ["node-pose", "graph-pose"]
                    .iter()
                    .map(move |m| format!("{m} {}", d.kind.name()))
            })
            .collect();
        let mut i = 0;
        for d in &data {
            for m in ["node-pose", "graph-pose"] {
                let points: Vec<(f64, f64)> = rows
                    .iter()
                    .filter(|r| r.experiment == "k" && r.backbone == d.kind.name() && r.model == m)
                    .map(|r| (r.k as f64, r.median_translation_m))
                    .collect();
                lines.push(Line {
                    name: &names[i],
                    points,
                    dashed: false,
                });
                i += 1;
            }
        }
        let nn_names: Vec<String> = data
            .iter()
            .map(|d| format!("nearest neighbour {}", d.kind.name()))
            .collect();
        for (d, name) in data.iter().zip(&nn_names) {
            if let Some(r) = rows
                .iter()
                .find(|r| r.experiment == "k" && r.backbone == d.kind.name())
            {
                lines.push(Line {
                    name,
                    points: vec![
                        (ks[0] as f64, r.nearest_neighbor_median_m),
                        (ks[ks.len() - 1] as f64, r.nearest_neighbor_median_m),
                    ],
                    dashed: true,
                });
            }
        }
        plot_lines(
            &a.out.join("k-sweep.png"),
            "7-Scenes redkitchen, validation: median translation error against K",
            "K (node-pose: training-image neighbours; graph-pose: cell neighbours)",
            "median translation error (m)",
            &lines,
        )?;
    }
    println!(
        "{} settings in {:.0} s; {} / tables.md / results.json / k-sweep.png",
        rows.len(),
        started.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}
