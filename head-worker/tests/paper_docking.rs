//! The docking at the paper shape (L_v = 30, S_v = 98, D'_v = 3072; the action head's 24 x 128,
//! L_a = 1), fast path against the literal definition of docs/design.md §5.2, in both precisions: f32 to
//! 1e-4 (the fast path reorders exact linear maps), bf16 to 2e-2 (docs/design.md §11; the two paths
//! round different intermediates: the mixed rows on the fast path, each layer's rows on the
//! literal one); each from an f32 and from a bf16 cache (the same values rounded: both paths
//! read the bf16 values exactly, so the tolerances stay).

use checkpoint::{Seeded, WithPrecision};
use head_worker::paper::PaperCase;
use kernels::reference::{f64s, max_rel};
use models::fusion::full::{Dock, DockConfig, Fusion};
use models::Precision;
use shm_types::KvDtype;

#[test]
fn paper_shape_fast_docking_matches_the_literal_path_in_both_precisions() {
    let case = PaperCase::new();
    let head = case.head_table("action");
    let num = |k: &str| head[k].as_integer().unwrap() as usize;
    let cfg = DockConfig {
        num_heads: num("num_heads"),
        head_dim: num("head_dim"),
        num_layers: num("num_layers"),
        fusion: Fusion::KvFusion,
        rope_align: true,
        eps: 1e-6,
        rope_theta: 10000.0,
    };
    let cases = [(Precision::F32, 1e-4), (Precision::Bf16, 2e-2)]
        .into_iter()
        .flat_map(|p| KvDtype::ALL.map(|d| (p, d)));
    for ((precision, tol), kv_dtype) in cases {
        let view = case.view(kv_dtype);
        let mut seeded = Seeded::new(5);
        let mut w = WithPrecision::new(&mut seeded, precision);
        let mut dock = Dock::load(&mut w, cfg, case.kv, 2).unwrap();
        let n = dock.fused_len();
        let (mut fk, mut fv) = (vec![0.0; n], vec![0.0; n]);
        let (mut lk, mut lv) = (vec![0.0; n], vec![0.0; n]);
        dock.fuse(&view, &mut fk, &mut fv);
        dock.fuse_literal(&view, &mut lk, &mut lv);
        let (ek, ev) = (max_rel(&fk, &f64s(&lk)), max_rel(&fv, &f64s(&lv)));
        eprintln!(
            "{precision}, {kv_dtype} cache: fast vs literal docking at the paper shape: K {ek:.2e}, V {ev:.2e}"
        );
        assert!(
            ek <= tol && ev <= tol,
            "{precision}, {kv_dtype} cache: K {ek:e}, V {ev:e} (tolerance {tol:e})"
        );
    }
}
