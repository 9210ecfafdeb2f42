//! `wamctl bench text`: a 20-token instruction through UMT5-XXL's encoder at its full width
//! (dim 4096, dim_ffn 10240, 64 heads) with seeded weights, in f32 and bf16, against the time to
//! stream the layers' weights once at the bandwidth measured in the same run. One layer of the 24
//! is timed: every layer is the same work on weights of the same size, so the ratio to the
//! streaming time is the whole encoder's, and the whole encoder's time is 24 times the layer's
//! (the embedding lookup and the final norm are 20 rows).

use super::harness::{print_rows, row, time, write_json, write_plot, Roofline};
use anyhow::Result;
use models::umt5::{Config, Umt5Encoder};
use models::Precision;
use std::path::PathBuf;

/// Tokens of the instruction: Fast-WAM's template is 21 of umt5's on its own; 20 is a short one.
const TOKENS: usize = 20;

pub(super) fn run(threads: usize, out: &PathBuf) -> Result<()> {
    println!("bench text");
    let roof = Roofline::measure(threads);
    let cfg = Config {
        vocab: 1024,
        num_layers: 1,
        ..Config::umt5_xxl()
    };
    let ids: Vec<u32> = (0..TOKENS as u32)
        .map(|i| (i * 37 + 5) % 1000 + 2)
        .collect();
    let mut rows = Vec::new();
    for precision in [Precision::F32, Precision::Bf16] {
        let mut seeded = checkpoint::Seeded::new(0);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut enc = Umt5Encoder::load(&mut w, cfg.clone(), threads)?;
        let mut outv = vec![0.0f32; TOKENS * cfg.dim];
        let t = time(2, 10, || {
            enc.encode(&ids, &mut outv)
                .expect("ids within the vocabulary");
        });
        let layers = Config::umt5_xxl().num_layers;
        println!(
            "{precision}: the whole encoder ({layers} layers) of a {TOKENS}-token instruction: {:.0} ms (24 x the layer's median)",
            t.median_ms * layers as f64
        );
        rows.push(row(
            ("UMT5-XXL encoder, one layer of 24, 20 tokens", precision),
            enc.flops(TOKENS),
            enc.weight_bytes() as f64,
            t,
            roof,
        ));
    }
    print_rows(&rows);
    write_plot(out, &rows, "UMT5-XXL layer: time by percentile")?;
    write_json(
        out,
        serde_json::json!({"suite": "text", "threads": threads, "tokens": TOKENS, "roofline": roof, "rows": rows}),
    )
}
