//! Measures whether a query's two networks, the backbone (global features) and XFeat (local
//! features), answer sooner side by side than one after the other (issue 29: "fewer passes over
//! the image at concurrency 1"). Both read only the decoded image, so nothing orders them.
//!
//! `cargo run --release --example side_by_side -- BACKBONE WEIGHTS XFEAT_WEIGHTS IMAGE [REPS]`
//!
//! Four arrangements of the same work on one frame, taken in turn within every repetition so
//! the host's load falls on all of them alike; medians (and the fastest) in ms, one JSON line:
//! - `serial`: the backbone, then XFeat, each on the whole pool (what the server does at
//!   concurrency 1);
//! - `shared`: both at once, each from its own thread, on the same pool (what the server's two
//!   model threads do when requests overlap);
//! - `a_thread_each`: both at once, each on a pool of one thread;
//! - `backbone_1t`, `xfeat_1t`: each alone on one thread, for the arithmetic of the above;
//! - `backbone_pool`, `xfeat_pool`: each alone on the whole pool (`xfeat_pool` is what a refined
//!   query would cost if its first map images came from its own XFeat pass instead of the
//!   backbone's features: refine_study's retrieval part measures whether they can).
//!
//! The backbone's time includes its resize and normalisation, XFeat's its detection.

use std::time::Instant;

use anyhow::{Context, Result, bail};
use posegnn::backbone::{self, BackboneKind};
use posegnn::image::{DecodeLimits, decode};
use posegnn::local::{DetectOptions, Extractor};

fn median_and_best(mut ms: Vec<f64>) -> (f64, f64) {
    ms.sort_by(f64::total_cmp);
    (ms[ms.len() / 2], ms[0])
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let (kind, weights, xfeat, image, reps) = match args.as_slice() {
        [k, w, x, i] => (k, w, x, i, "20"),
        [k, w, x, i, r] => (k, w, x, i, r.as_str()),
        _ => bail!("usage: side_by_side BACKBONE WEIGHTS XFEAT_WEIGHTS IMAGE [REPS]"),
    };
    let kind: BackboneKind = kind.parse()?;
    let reps: usize = reps.parse().context("REPS")?;
    if reps == 0 {
        bail!("REPS must be positive");
    }
    let net = backbone::load(kind, weights.as_ref())?;
    let extractor = Extractor::load(xfeat.as_ref(), DetectOptions::default())?;
    let img = decode(
        &std::fs::read(image).with_context(|| image.to_string())?,
        DecodeLimits::default(),
    )?;
    let pre = net.preprocess();
    let global = || -> Result<()> {
        let x = pre.batch(std::slice::from_ref(&img))?;
        std::hint::black_box(net.forward(&x)?);
        Ok(())
    };
    let local = || -> Result<()> {
        std::hint::black_box(extractor.extract(std::slice::from_ref(&img))?);
        Ok(())
    };
    let one = || rayon::ThreadPoolBuilder::new().num_threads(1).build();
    let (pool_a, pool_b) = (one()?, one()?);
    let timed = |f: &dyn Fn() -> Result<()>| -> Result<f64> {
        let t = Instant::now();
        f()?;
        Ok(t.elapsed().as_secs_f64() * 1e3)
    };
    let both = |run_a: &(dyn Fn() -> Result<()> + Sync),
                run_b: &(dyn Fn() -> Result<()> + Sync)| {
        std::thread::scope(|s| {
            let a = s.spawn(run_a);
            let b = s.spawn(run_b);
            let ra = a
                .join()
                .map_err(|_| anyhow::anyhow!("backbone thread panicked"));
            let rb = b
                .join()
                .map_err(|_| anyhow::anyhow!("XFeat thread panicked"));
            ra??;
            rb?
        })
    };
    let serial = || -> Result<()> {
        global()?;
        local()
    };
    let shared = || both(&global, &local);
    let a_thread_each = || both(&|| pool_a.install(global), &|| pool_b.install(local));
    let backbone_1t = || pool_a.install(global);
    let xfeat_1t = || pool_b.install(local);
    let arms: [(&str, &dyn Fn() -> Result<()>); 7] = [
        ("serial", &serial),
        ("shared", &shared),
        ("a_thread_each", &a_thread_each),
        ("backbone_1t", &backbone_1t),
        ("xfeat_1t", &xfeat_1t),
        ("backbone_pool", &global),
        ("xfeat_pool", &local),
    ];
    for _ in 0..3 {
        for (_, f) in &arms {
            f()?;
        }
    }
    let mut times = vec![Vec::with_capacity(reps); arms.len()];
    for _ in 0..reps {
        for ((_, f), t) in arms.iter().zip(&mut times) {
            t.push(timed(*f)?);
        }
    }
    let fields: Vec<String> = arms
        .iter()
        .zip(times)
        .map(|((name, _), t)| {
            let (m, b) = median_and_best(t);
            format!("\"{name}_ms\": {m:.2}, \"{name}_fastest_ms\": {b:.2}")
        })
        .collect();
    println!(
        "{{\"backbone\": \"{kind}\", \"threads\": {}, \"reps\": {reps}, {}}}",
        rayon::current_num_threads(),
        fields.join(", ")
    );
    Ok(())
}
