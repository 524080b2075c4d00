//! Pose-error metrics, the evaluation report with its baselines, and the report plot.

use std::path::Path;

use crate::geometry::Camera;
use crate::local::LocalFeatures;
use crate::map::{Answer, Map, MapError, Query, QueryOptions, RefineSettings};
use crate::metrics::{
    Baselines, CovarianceReport, Metrics, RefinedReport, Report, errors, quantile,
};
use crate::pose::Pose;

/// A fixed-width table of the report for the terminal: the served answer and the REFINED ones
/// alone (where the geometric stage ran), the GNN and both baselines.
pub fn table(report: &Report, model_name: &str) -> String {
    let mut s = format!(
        "{:<22} {:>9} {:>10} {:>8} {:>10} {:>9} {:>9} {:>11}\n",
        "method",
        "median m",
        "median deg",
        "mean m",
        "mean deg",
        "2cm/2deg",
        "5cm/5deg",
        "10cm/10deg"
    );
    let mut rows: Vec<(String, &Metrics)> = Vec::new();
    if let Some(r) = &report.refined {
        rows.push(("answer as served".into(), &r.answer));
        rows.push((
            format!("refined only ({:.0} %)", 100.0 * r.share_refined),
            &r.refined_only,
        ));
    }
    rows.push((model_name.to_string(), &report.model));
    rows.push((
        "nearest neighbour".into(),
        &report.baselines.nearest_neighbor,
    ));
    rows.push(("mlp (no graph)".into(), &report.baselines.mlp));
    for (name, m) in rows {
        s += &format!(
            "{:<22} {:>9.3} {:>10.2} {:>8.3} {:>10.2} {:>8.1}% {:>8.1}% {:>10.1}%\n",
            name,
            m.median_translation_m,
            m.median_rotation_deg,
            m.mean_translation_m,
            m.mean_rotation_deg,
            100.0 * m.within_2cm_2deg,
            100.0 * m.within_5cm_5deg,
            100.0 * m.within_10cm_10deg
        );
    }
    if let Some(r) = &report.refined {
        s += &format!(
            "refined: p95 {:.3} m / {:.2} deg; median {:.0} matches, {:.0} inliers; statuses {:?}\n",
            r.refined_p95_translation_m,
            r.refined_p95_rotation_deg,
            r.median_matches,
            r.median_inliers,
            r.statuses
        );
        let c = &r.covariance;
        s += &format!(
            "REFINED worse than 10 cm / 5 deg: {:.1} %; covariance: {:.1} % of {} REFINED errors inside their 95 % ellipsoid (z RMS {}), {:.1} % of {} unverified served, {:.1} % of {} coarse\n",
            100.0 * r.refined_worse_10cm_5deg,
            100.0 * c.refined_inside_95,
            c.refined,
            c.refined_z_rms
                .iter()
                .map(|v| format!("{v:.2}"))
                .collect::<Vec<_>>()
                .join(" "),
            100.0 * c.unverified_inside_95,
            c.unverified,
            100.0 * c.coarse_inside_95,
            c.coarse
        );
        s += &format!(
            "geometric stage per query: matching {:.1} ms, pose {:.1} ms (mean, this machine)\n",
            r.mean_matching_ms, r.mean_pose_ms
        );
    }
    s
}

/// Why the plot could not be drawn.
#[derive(Debug, thiserror::Error)]
#[error("cannot draw {path}: {message}")]
pub struct PlotError {
    /// The PNG being written.
    pub path: String,
    /// The drawing backend's message.
    pub message: String,
}

/// Fonts tried for plot labels; `POSEGNN_FONT` names another TTF file. Without any, the plot
/// is drawn without text.
const FONT_CANDIDATES: [&str; 3] = [
    "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf",
    "/usr/share/fonts/TTF/DejaVuSans.ttf",
    "/Library/Fonts/Arial.ttf",
];

fn register_font() -> bool {
    use std::sync::OnceLock;
    static FONT: OnceLock<bool> = OnceLock::new();
    *FONT.get_or_init(|| {
        let env = std::env::var("POSEGNN_FONT").ok();
        let candidates = env.iter().map(String::as_str).chain(FONT_CANDIDATES);
        for path in candidates {
            if let Ok(bytes) = std::fs::read(path) {
                // The font must outlive every plot: leaking one file's bytes once is the price.
                let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
                if plotters::style::register_font(
                    "sans-serif",
                    plotters::style::FontStyle::Normal,
                    bytes,
                )
                .is_ok()
                {
                    return true;
                }
            }
        }
        tracing::warn!("no TTF font found (set POSEGNN_FONT): the plot has no labels");
        false
    })
}

/// Draws the report PNG: top view of the ground-truth and predicted test trajectories, and the
/// cumulative translation-error curves of the model and both baselines.
///
/// The top view drops the axis along which the ground truth varies least: a hand-held camera
/// keeps its height, and datasets disagree on which axis is vertical (7-Scenes: y; a z-up map: z).
pub fn plot(path: &Path, truth: &[Pose], predicted: &[(&str, &[Pose])]) -> Result<(), PlotError> {
    plot_with_uncertainty(path, truth, predicted, &[])
}

/// The 95 % ellipse of a position covariance's (ax, ay) block: its outline as points.
fn ellipse(
    centre: (f64, f64),
    c: &crate::map::Covariance,
    ax: usize,
    ay: usize,
) -> Vec<(f64, f64)> {
    let m = nalgebra::Matrix2::new(c[ax][ax], c[ax][ay], c[ay][ax], c[ay][ay]);
    let eig = m.symmetric_eigen();
    // chi-square, 2 degrees of freedom, 95 %.
    let k = 5.991_f64.sqrt();
    (0..=48)
        .map(|i| {
            let a = std::f64::consts::TAU * i as f64 / 48.0;
            let (u, v) = (
                k * eig.eigenvalues[0].max(0.0).sqrt() * a.cos(),
                k * eig.eigenvalues[1].max(0.0).sqrt() * a.sin(),
            );
            let e = eig.eigenvectors;
            (
                centre.0 + e[(0, 0)] * u + e[(0, 1)] * v,
                centre.1 + e[(1, 0)] * u + e[(1, 1)] * v,
            )
        })
        .collect()
}

/// [`plot`] with the 95 % position ellipses of answers drawn in the top view: `(pose,
/// covariance, refined)` each, REFINED ones in the first series' colour, coarse ones grey.
pub fn plot_with_uncertainty(
    path: &Path,
    truth: &[Pose],
    predicted: &[(&str, &[Pose])],
    uncertainty: &[(Pose, crate::map::Covariance, bool)],
) -> Result<(), PlotError> {
    use plotters::prelude::*;
    let err = |e: &dyn std::fmt::Display| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    let text = register_font();
    let root = BitMapBackend::new(path, (1400, 640)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let (left, right) = root.split_horizontally(700);
    let colors = [
        RGBColor(214, 39, 40),
        RGBColor(31, 119, 180),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
    ];

    let extent = |axis: usize| {
        let v = truth.iter().map(|p| p.position[axis]);
        v.clone().fold(f64::MIN, f64::max) - v.fold(f64::MAX, f64::min)
    };
    let vertical = (0..3)
        .min_by(|&a, &b| extent(a).total_cmp(&extent(b)))
        .unwrap_or(1);
    let (ax, ay) = match vertical {
        0 => (1, 2),
        1 => (0, 2),
        _ => (0, 1),
    };
    let names = ["x", "y", "z"];
    // Top view: equal scale on both axes so the trajectory is not distorted.
    let all = truth
        .iter()
        .chain(predicted.iter().flat_map(|(_, p)| p.iter()));
    let (mut x0, mut x1, mut y0, mut y1) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
    for p in all {
        x0 = x0.min(p.position[ax]);
        x1 = x1.max(p.position[ax]);
        y0 = y0.min(p.position[ay]);
        y1 = y1.max(p.position[ay]);
    }
    let span = (x1 - x0).max(y1 - y0).max(0.1) * 0.55;
    let (cx, cy) = (0.5 * (x0 + x1), 0.5 * (y0 + y1));
    let mut builder = ChartBuilder::on(&left);
    builder.margin(20);
    if text {
        builder
            .caption(
                if uncertainty.is_empty() {
                    format!(
                        "test trajectory, top view ({}, {} in metres)",
                        names[ax], names[ay]
                    )
                } else {
                    format!(
                        "test trajectory, top view ({}, {} in metres), 95 % ellipses",
                        names[ax], names[ay]
                    )
                },
                ("sans-serif", 22),
            )
            .x_label_area_size(35)
            .y_label_area_size(50);
    }
    let mut chart = builder
        .build_cartesian_2d(cx - span..cx + span, cy - span..cy + span)
        .map_err(|e| err(&e))?;
    let mut mesh = chart.configure_mesh();
    if !text {
        mesh.disable_x_axis().disable_y_axis();
    }
    mesh.draw().map_err(|e| err(&e))?;
    let line = |poses: &[Pose]| {
        poses
            .iter()
            .map(|p| (p.position[ax], p.position[ay]))
            .collect::<Vec<_>>()
    };
    for (pose, cov, refined) in uncertainty {
        let style = if *refined {
            colors[0].mix(0.9).stroke_width(1)
        } else {
            RGBColor(150, 150, 150).mix(0.5).stroke_width(1)
        };
        let outline = ellipse((pose.position[ax], pose.position[ay]), cov, ax, ay);
        chart
            .draw_series(std::iter::once(PathElement::new(outline, style)))
            .map_err(|e| err(&e))?;
    }
    let series = chart
        .draw_series(LineSeries::new(line(truth), BLACK.stroke_width(2)))
        .map_err(|e| err(&e))?;
    if text {
        series
            .label("ground truth")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK));
    }
    for (i, (name, poses)) in predicted.iter().enumerate() {
        let c = colors[i % colors.len()];
        let s = chart
            .draw_series(
                poses
                    .iter()
                    .map(|p| Circle::new((p.position[ax], p.position[ay]), 2, c.filled())),
            )
            .map_err(|e| err(&e))?;
        if text {
            s.label(*name)
                .legend(move |(x, y)| Circle::new((x + 10, y), 4, c.filled()));
        }
    }
    if text {
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&e))?;
    }

    // Cumulative distribution of translation error.
    let curves: Vec<(&str, Vec<f64>)> = predicted
        .iter()
        .map(|(name, p)| {
            let mut e: Vec<f64> = errors(p, truth).into_iter().map(|x| x.0).collect();
            e.sort_by(f64::total_cmp);
            (*name, e)
        })
        .collect();
    let max_err = curves
        .iter()
        .filter_map(|(_, e)| e.get(e.len() * 95 / 100).copied())
        .fold(0.1, f64::max);
    let mut builder = ChartBuilder::on(&right);
    builder.margin(20);
    if text {
        builder
            .caption("cumulative translation error", ("sans-serif", 22))
            .x_label_area_size(35)
            .y_label_area_size(50);
    }
    let mut chart = builder
        .build_cartesian_2d(0.0..max_err, 0.0..1.0)
        .map_err(|e| err(&e))?;
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc("error (m)").y_desc("fraction of test images");
    } else {
        mesh.disable_x_axis().disable_y_axis();
    }
    mesh.draw().map_err(|e| err(&e))?;
    for (i, (name, e)) in curves.iter().enumerate() {
        let c = colors[i % colors.len()];
        let n = e.len().max(1) as f64;
        let pts: Vec<(f64, f64)> = e
            .iter()
            .enumerate()
            .map(|(j, &v)| (v, (j + 1) as f64 / n))
            .collect();
        let s = chart
            .draw_series(LineSeries::new(pts, c.stroke_width(2)))
            .map_err(|e| err(&e))?;
        if text {
            s.label(*name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
        }
    }
    if text {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// One line of [`plot_lines`]: a name, its points, and whether it is drawn dashed (baselines).
pub struct Line<'a> {
    /// Legend entry.
    pub name: &'a str,
    /// (x, y) points, in x order.
    pub points: Vec<(f64, f64)>,
    /// Drawn dashed, with no markers.
    pub dashed: bool,
}

/// Draws lines over a logarithmic x axis (the study's error-against-K figure).
pub fn plot_lines(
    path: &Path,
    title: &str,
    x_desc: &str,
    y_desc: &str,
    lines: &[Line<'_>],
) -> Result<(), PlotError> {
    use plotters::prelude::*;
    let err = |e: &dyn std::fmt::Display| PlotError {
        path: path.display().to_string(),
        message: e.to_string(),
    };
    let text = register_font();
    let root = BitMapBackend::new(path, (900, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let colors = [
        RGBColor(214, 39, 40),
        RGBColor(31, 119, 180),
        RGBColor(44, 160, 44),
        RGBColor(148, 103, 189),
        RGBColor(255, 127, 14),
        RGBColor(140, 86, 75),
    ];
    let pts = lines.iter().flat_map(|l| l.points.iter());
    let (x0, x1) = pts
        .clone()
        .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
    let y1 = pts.fold(0.0f64, |a, p| a.max(p.1)) * 1.1;
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20);
    if text {
        builder
            .caption(title, ("sans-serif", 22))
            .x_label_area_size(40)
            .y_label_area_size(55);
    }
    let mut chart = builder
        .build_cartesian_2d(
            (x0.max(1e-3)..x1.max(x0 * 1.01)).log_scale(),
            0.0..y1.max(0.01),
        )
        .map_err(|e| err(&e))?;
    let mut mesh = chart.configure_mesh();
    if text {
        mesh.x_desc(x_desc).y_desc(y_desc);
    } else {
        mesh.disable_x_axis().disable_y_axis();
    }
    mesh.draw().map_err(|e| err(&e))?;
    for (i, line) in lines.iter().enumerate() {
        let c = colors[i % colors.len()];
        let style = c.stroke_width(if line.dashed { 1 } else { 2 });
        let s = if line.dashed {
            chart
                .draw_series(DashedLineSeries::new(line.points.clone(), 8, 6, style))
                .map_err(|e| err(&e))?
        } else {
            chart
                .draw_series(LineSeries::new(line.points.clone(), style))
                .map_err(|e| err(&e))?;
            chart
                .draw_series(line.points.iter().map(|&p| Circle::new(p, 4, c.filled())))
                .map_err(|e| err(&e))?
        };
        if text {
            s.label(line.name)
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c));
        }
    }
    if text {
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// The queries of an evaluation.
#[derive(Debug, Clone, Copy)]
pub struct EvalQueries<'a> {
    /// Pooled features, row-major (queries x the map's dimension).
    pub features: &'a [f32],
    /// Feature-map cells, for a graph-pose map.
    pub cells: Option<&'a [f32]>,
    /// Each query's keypoints, for the geometric stage (refinement runs when given and the
    /// map has geometry).
    pub local: Option<&'a [LocalFeatures]>,
    /// The queries' camera (default: the map's, scaled to each image).
    pub camera: Option<Camera>,
    /// Overrides of the map's refinement settings.
    pub settings: Option<RefineSettings>,
}

impl<'a> EvalQueries<'a> {
    /// Coarse-only queries.
    pub fn coarse(features: &'a [f32], cells: Option<&'a [f32]>) -> Self {
        Self {
            features,
            cells,
            local: None,
            camera: None,
            settings: None,
        }
    }
}

/// Predictions of the model, both baselines and (where it ran) the geometric stage for a set
/// of queries.
pub struct Evaluation {
    /// Metrics of all of them.
    pub report: Report,
    /// The GNN's (coarse) poses.
    pub model: Vec<Pose>,
    /// The nearest-neighbour baseline's poses.
    pub nearest_neighbor: Vec<Pose>,
    /// The MLP baseline's poses.
    pub mlp: Vec<Pose>,
    /// Every query's whole answer (status, evidence, timings), through [`Map::localize`].
    pub answers: Vec<Answer>,
}

/// Localizes every query through [`Map::localize`] (the served path) and both baselines.
pub fn evaluate(map: &Map, q: &EvalQueries<'_>, truth: &[Pose]) -> Result<Evaluation, MapError> {
    let dim = map.index().dim();
    let n = q.features.len() / dim.max(1);
    let cells_per = map.cells_per_image().map(|c| c * dim);
    let refine = q.local.is_some() && map.points().is_some();
    let answers = (0..n)
        .map(|i| {
            let query = Query {
                features: &q.features[i * dim..(i + 1) * dim],
                cells: q
                    .cells
                    .zip(cells_per)
                    .map(|(c, per)| &c[i * per..(i + 1) * per]),
                local: q.local.map(|l| &l[i]),
                camera: q.camera,
                options: QueryOptions {
                    k: None,
                    refine,
                    settings: q.settings,
                },
            };
            map.localize(&query)
        })
        .collect::<Result<Vec<_>, _>>()?;
    let model: Vec<Pose> = answers.iter().map(|a| a.coarse.pose).collect();
    let nearest_neighbor = q
        .features
        .chunks_exact(dim)
        .map(|f| map.nearest_neighbor(f).map(|l| l.pose))
        .collect::<Result<Vec<_>, _>>()?;
    let mlp = map.mlp(q.features)?;
    let refined = refine.then(|| refined_report(&answers, truth));
    let report = Report {
        model: Metrics::new(&model, truth),
        baselines: Baselines {
            nearest_neighbor: Metrics::new(&nearest_neighbor, truth),
            mlp: Metrics::new(&mlp, truth),
        },
        refined,
    };
    Ok(Evaluation {
        report,
        model,
        nearest_neighbor,
        mlp,
        answers,
    })
}

/// The geometric stage's report over answers and their ground truth.
pub fn refined_report(answers: &[Answer], truth: &[Pose]) -> RefinedReport {
    let served: Vec<Pose> = answers.iter().map(|a| a.pose).collect();
    let (refined, refined_truth): (Vec<Pose>, Vec<Pose>) = answers
        .iter()
        .zip(truth)
        .filter(|(a, _)| a.status.is_refined())
        .map(|(a, t)| (a.pose, *t))
        .unzip();
    let e = errors(&refined, &refined_truth);
    let mut statuses = std::collections::BTreeMap::new();
    for a in answers {
        *statuses.entry(a.status.name().to_string()).or_insert(0) += 1;
    }
    let mut inliers: Vec<f64> = answers
        .iter()
        .filter_map(|a| {
            a.evidence
                .as_ref()
                .filter(|e| e.pose.is_some())
                .map(|e| e.inliers as f64)
        })
        .collect();
    let mut matches: Vec<f64> = answers
        .iter()
        .filter_map(|a| a.evidence.as_ref().map(|e| e.matches as f64))
        .collect();
    let worse = e.iter().filter(|x| x.0 > 0.10 || x.1 > 5.0).count();
    let mean_ms = |f: fn(&Answer) -> std::time::Duration| {
        answers.iter().map(|a| f(a).as_secs_f64()).sum::<f64>() * 1e3 / answers.len().max(1) as f64
    };
    RefinedReport {
        mean_matching_ms: mean_ms(|a| a.timings.matching),
        mean_pose_ms: mean_ms(|a| a.timings.pose),
        refined_worse_10cm_5deg: worse as f64 / e.len().max(1) as f64,
        covariance: covariance_report(answers, truth),
        answer: Metrics::new(&served, truth),
        refined_only: Metrics::new(&refined, &refined_truth),
        refined_p95_translation_m: quantile(&mut e.iter().map(|x| x.0).collect::<Vec<_>>(), 0.95),
        refined_p95_rotation_deg: quantile(&mut e.iter().map(|x| x.1).collect::<Vec<_>>(), 0.95),
        share_refined: refined.len() as f64 / answers.len().max(1) as f64,
        statuses,
        median_inliers: crate::metrics::median(&mut inliers),
        median_matches: crate::metrics::median(&mut matches),
    }
}

/// Checks each answer's covariance against its true error (see [`CovarianceReport`]).
pub fn covariance_report(answers: &[Answer], truth: &[Pose]) -> CovarianceReport {
    use crate::geometry::covariance::{CHI2_6_95, mahalanobis2, pose_error};
    let matrix = |c: &crate::map::Covariance| nalgebra::Matrix6::from_fn(|i, j| c[i][j]);
    let mut z: Vec<[f64; 6]> = Vec::new();
    let (mut inside, mut coarse, mut coarse_inside) = (0usize, 0usize, 0usize);
    let (mut unverified, mut unverified_inside) = (0usize, 0usize);
    for (a, t) in answers.iter().zip(truth) {
        let e = pose_error(&a.pose, t);
        let m = matrix(&a.covariance);
        let d2 = mahalanobis2(&e, &m);
        if a.status.is_refined() {
            z.push(std::array::from_fn(|i| e[i] / m[(i, i)].sqrt()));
            inside += usize::from(d2.is_some_and(|d| d < CHI2_6_95));
        } else if a.unverified_served() {
            unverified += 1;
            unverified_inside += usize::from(d2.is_some_and(|d| d < CHI2_6_95));
        } else {
            coarse += 1;
            coarse_inside += usize::from(d2.is_some_and(|d| d < CHI2_6_95));
        }
    }
    let axis = |i: usize| -> Vec<f64> { z.iter().map(|v| v[i]).collect() };
    CovarianceReport {
        refined: z.len(),
        refined_inside_95: inside as f64 / z.len().max(1) as f64,
        refined_z_rms: std::array::from_fn(|i| {
            let v = axis(i);
            (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
        }),
        refined_z_median_abs: std::array::from_fn(|i| {
            crate::metrics::median(&mut axis(i).iter().map(|x| x.abs()).collect::<Vec<_>>())
        }),
        coarse,
        coarse_inside_95: coarse_inside as f64 / coarse.max(1) as f64,
        unverified,
        unverified_inside_95: unverified_inside as f64 / unverified.max(1) as f64,
    }
}

/// One query's answer against its truth: a line of `posegnn-eval --per-query`, for finding
/// the frames an aggregate hides.
#[derive(Debug, Clone, serde::Serialize)]
pub struct QueryRow {
    /// The frame's id in the dataset (`seq-01/frame-000000`).
    pub frame: String,
    /// [`crate::map::Status::name`] of the answer.
    pub status: &'static str,
    /// The served pose's camera-centre distance to the truth, metres.
    pub served_m: f64,
    /// The served pose's rotation error, degrees.
    pub served_deg: f64,
    /// The coarse (GNN) pose's camera-centre distance, metres.
    pub coarse_m: f64,
    /// The coarse pose's rotation error, degrees.
    pub coarse_deg: f64,
    /// The geometric pose's camera-centre distance, where refinement found one (served or
    /// not), metres.
    pub geometric_m: Option<f64>,
    /// The geometric pose's rotation error, degrees.
    pub geometric_deg: Option<f64>,
    /// Inliers of the final pass, where refinement ran.
    pub inliers: Option<usize>,
    /// Inliers of the first pass (against the retrieved images).
    pub first_inliers: Option<usize>,
    /// The geometric pose's distance to the map's nearest view (m + deg / 100).
    pub view_distance_m: Option<f64>,
    /// The served error's squared Mahalanobis distance under the served covariance (inside
    /// the 95 % ellipsoid below 12.59); none where the covariance is not positive definite.
    pub mahalanobis2: Option<f64>,
}

/// Every answer as a [`QueryRow`], in the order of `frames` (their ids).
pub fn query_rows(frames: &[&str], answers: &[Answer], truth: &[Pose]) -> Vec<QueryRow> {
    use crate::geometry::covariance::{mahalanobis2, pose_error};
    frames
        .iter()
        .zip(answers)
        .zip(truth)
        .map(|((frame, a), t)| {
            let m = nalgebra::Matrix6::from_fn(|i, j| a.covariance[i][j]);
            let e = a.evidence.as_ref();
            let geometric = e.and_then(|e| e.pose);
            QueryRow {
                frame: (*frame).to_string(),
                status: a.status.name(),
                served_m: a.pose.translation_error(t),
                served_deg: a.pose.rotation_error_deg(t),
                coarse_m: a.coarse.pose.translation_error(t),
                coarse_deg: a.coarse.pose.rotation_error_deg(t),
                geometric_m: geometric.map(|p| p.translation_error(t)),
                geometric_deg: geometric.map(|p| p.rotation_error_deg(t)),
                inliers: e.map(|e| e.inliers),
                first_inliers: e.map(|e| e.first_inliers),
                view_distance_m: e.map(|e| e.view_distance_m).filter(|d| d.is_finite()),
                mahalanobis2: mahalanobis2(&pose_error(&a.pose, t), &m),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_line_plot_is_a_png_with_every_line() {
        let dir = std::env::temp_dir().join(format!("posegnn-lines-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("k.png");
        let lines = [
            Line {
                name: "a",
                points: vec![(1.0, 0.5), (10.0, 0.3), (50.0, 0.4)],
                dashed: false,
            },
            Line {
                name: "baseline",
                points: vec![(1.0, 0.45), (50.0, 0.45)],
                dashed: true,
            },
        ];
        plot_lines(&path, "t", "K", "m", &lines).unwrap();
        let img = image::open(&path).unwrap().to_rgb8();
        assert_eq!(img.dimensions(), (900, 600));
        // Both colours were drawn: red for the first line, blue for the dashed one.
        let has = |c: [u8; 3]| img.pixels().any(|p| p.0 == c);
        assert!(has([214, 39, 40]) && has([31, 119, 180]));
        let _ = std::fs::remove_dir_all(&dir);
    }
}
