//! `wamctl bench kv`: the bf16 cache against the f32 cache side by side: the hub's publish at the
//! paper shape and the fast docking from each (docs/design.md §11, `pipeline.kv_dtype`).

use super::harness::{time_alternating, write_json};
use super::head::full_dock;
use super::publish;
use anyhow::Result;
use models::Precision;
use shm_types::KvDtype;
use std::path::PathBuf;

/// The bf16 cache against the f32 cache, each pair of runs back to back: the hub's publish at the
/// paper shape ([`publish::publish_by_dtype`]) and the action head's fast docking from the
/// paper cache in each dtype, at both precisions.
pub(super) fn run(threads: usize, out: &PathBuf) -> Result<()> {
    use head_worker::heads::action::{ActionConfig, ActionHead};
    println!("bench kv: the bf16 KV cache against the f32 one, side by side");
    let publish = publish::publish_by_dtype()?;
    println!("{}", publish.summary());
    let case = head_worker::paper::PaperCase::new();
    let cfg: ActionConfig = case.head_table("action").try_into()?;
    // The paper's full KV-Fusion docking (docs/design.md §5.2), whose stages these rows time.
    let cfg = ActionConfig {
        readout: Some(models::fusion::lite::Readout::KvFusion),
        ..cfg
    };
    let views = KvDtype::ALL.map(|d| case.view(d));
    let mut docking = serde_json::Map::new();
    for precision in [Precision::F32, Precision::Bf16] {
        let mut seeded = checkpoint::Seeded::new(0);
        let mut w = checkpoint::WithPrecision::new(&mut seeded, precision);
        let mut head = ActionHead::load(&mut w, cfg.clone(), case.kv, threads)?;
        let n = head.dock.fused_len();
        let (mut fk, mut fv) = (vec![0.0; n], vec![0.0; n]);
        let (from_f32, from_bf16, ratio) =
            time_alternating(3, 20, |i| head.dock.fuse(&views[i], &mut fk, &mut fv));
        println!(
            "{precision} weights: the fast docking from the f32 cache median {:.1} ms, from the bf16 cache {:.1} ms: {ratio:.2}x over the run pairs (target <= 0.6x)",
            from_f32.median_ms, from_bf16.median_ms
        );
        // Its first step alone, the only one that reads the cache.
        let (mix_f32, mix_bf16, mix_ratio) =
            time_alternating(3, 20, |i| full_dock(&mut head.dock).mix(&views[i]));
        println!(
            "{precision} weights: of it the layer mix (the one step that reads the cache) from the f32 cache {:.1} ms, from the bf16 cache {:.1} ms: {mix_ratio:.2}x",
            mix_f32.median_ms, mix_bf16.median_ms
        );
        docking.insert(
            precision.to_string(),
            serde_json::json!({"f32_cache_ms": from_f32.median_ms, "bf16_cache_ms": from_bf16.median_ms, "bf16_over_f32": ratio,
                "mix_f32_cache_ms": mix_f32.median_ms, "mix_bf16_cache_ms": mix_bf16.median_ms, "mix_bf16_over_f32": mix_ratio}),
        );
    }
    write_json(
        out,
        serde_json::json!({"suite": "kv", "threads": threads, "publish": publish, "docking": docking}),
    )
}
