//! The docking interface and the action head against literal references (docs/design.md §5.2, §5.3).

use checkpoint::{Init, WeightError, WeightSource, WithPrecision};
use head_worker::heads::action::{ActionConfig, ActionHead};
use kernels::reference::{
    attention, f64s, gelu, layer_norm_modulated, linear, max_rel, rms_norm, rope_1d, rope_3d, silu,
};
use kernels::rope::RopeTable;
use models::fusion::full::{Dock, DockConfig, Fusion};
use models::fusion::lite::{CameraLayout, KeyAggregationOrder, PositionInterface, Readout};
use models::Precision;
use shm_types::{rope3d_split, KvCacheView, KvDtype, KvHeader, KvShape, KvValues};

/// Random values for every tensor (norm weights around 1), so that no weight is trivially uniform.
struct RandomSource(u64);

impl WeightSource for RandomSource {
    fn tensor(
        &mut self,
        name: &str,
        shape: &[usize],
        _init: Init,
    ) -> Result<Vec<f32>, WeightError> {
        let mut rng = checkpoint::Seeded::new(self.0).rng(name);
        let n: usize = shape.iter().product();
        let fan_in = if shape.len() >= 2 {
            *shape.last().unwrap()
        } else {
            1
        };
        Ok((0..n)
            .map(|_| {
                let u = rng.next_f64() * 2.0 - 1.0;
                (if name.contains("norm") {
                    1.0 + 0.3 * u
                } else if name.ends_with("modulation") || name.ends_with("layer_mix") {
                    0.5 * u
                } else if shape.len() >= 2 {
                    u / (fan_in as f64).sqrt()
                } else {
                    0.2 * u
                }) as f32
            })
            .collect())
    }
    fn contains(&self, _: &str) -> bool {
        true
    }
    fn describe(&self) -> String {
        "random".into()
    }
}

fn hub_shape(grid: [u32; 3], layers: u32) -> KvShape {
    KvShape::wan(layers, grid, (2, 12), (3, 16)).unwrap()
}

/// The same cache rounded to bf16 (`pipeline.kv_dtype = "bf16"`), with its own header.
fn as_bf16(shape: &KvShape, h: &KvHeader, payload: &[f32]) -> (KvHeader, Vec<u16>) {
    let mut hb = *h;
    hb.write_shape(&shape, KvDtype::Bf16);
    let bits = payload
        .iter()
        .map(|&v| shm_types::dtype::to_bf16(v))
        .collect();
    (hb, bits)
}

/// `got` (from a bf16 cache) within 2e-2 of `want` (the same head from the f32 cache, docs/design.md
/// §11); at f32 precision also not equal to it: the head read the rounded values. (At bf16
/// precision a product may round its input to the same bf16 values: a one-hot layer mix does.)
fn assert_close_to_f32_cache(got: &[f32], want: &[f32], precision: Precision, what: &str) {
    let e = max_rel(got, &f64s(want));
    assert!(
        e <= 2e-2,
        "{what}: actions from the bf16 cache differ from the f32 cache's by {e:e}"
    );
    if precision == Precision::F32 {
        assert!(e > 0.0, "{what}: the bf16 cache changed nothing");
    }
}

fn random_kv(shape: &KvShape, seed: u64) -> (KvHeader, Vec<f32>) {
    let mut h = KvHeader::default();
    h.write_shape(&shape, KvDtype::F32);
    h.kv_source = 1;
    let mut rng = checkpoint::Seeded::new(seed).rng("kv");
    let payload = (0..shape.layout().total_len())
        .map(|_| rng.next_normal() as f32)
        .collect();
    (h, payload)
}

fn dock_cfg(fusion: Fusion, rope_align: bool, layers: usize) -> DockConfig {
    DockConfig {
        num_heads: 2,
        head_dim: 8,
        num_layers: layers,
        fusion,
        rope_align,
        eps: 1e-6,
        rope_theta: 10000.0,
    }
}

#[test]
fn fast_docking_equals_the_literal_definition_for_every_variant() {
    // D'_a = 16 differs from D'_v = 24; L_a = 2; two frames so that b_j moves.
    let hub = hub_shape([2, 2, 3], 4);
    let (h, payload) = random_kv(&hub, 1);
    let (hb, bits) = as_bf16(&hub, &h, &payload);
    let views = [
        KvCacheView::new(&h, hub.layout(), KvValues::F32(&payload)).unwrap(),
        KvCacheView::new(&hb, hub.layout(), KvValues::Bf16(&bits)).unwrap(),
    ];
    for (fusion, view) in [Fusion::KvFusion, Fusion::FinalLayer]
        .into_iter()
        .flat_map(|f| views.iter().map(move |v| (f, v)))
    {
        for rope_align in [true, false] {
            for threads in [1, 2] {
                let mut dock = Dock::load(
                    &mut RandomSource(9),
                    dock_cfg(fusion, rope_align, 2),
                    hub,
                    threads,
                )
                .unwrap();
                let n = dock.fused_len();
                let (mut fk, mut fv) = (vec![0.0; n], vec![0.0; n]);
                let (mut lk, mut lv) = (vec![0.0; n], vec![0.0; n]);
                dock.fuse(view, &mut fk, &mut fv);
                dock.fuse_literal(view, &mut lk, &mut lv);
                let (ek, ev) = (max_rel(&fk, &f64s(&lk)), max_rel(&fv, &f64s(&lv)));
                assert!(
                    ek <= 1e-4 && ev <= 1e-4,
                    "{fusion:?} rope_align={rope_align}, {} cache: K {ek:e}, V {ev:e}",
                    view.dtype()
                );
            }
        }
    }
}

#[test]
fn final_layer_fusion_uses_only_the_last_hub_layer() {
    let hub = hub_shape([1, 2, 2], 3);
    let (h, mut payload) = random_kv(&hub, 2);
    let mut dock = Dock::load(
        &mut RandomSource(3),
        dock_cfg(Fusion::FinalLayer, true, 1),
        hub,
        1,
    )
    .unwrap();
    let n = dock.fused_len();
    let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
    let view = KvCacheView::new(&h, hub.layout(), KvValues::F32(&payload)).unwrap();
    dock.fuse(&view, &mut a, &mut b);
    // Scrambling layers 0 and 1 changes nothing.
    let l = hub.layout();
    let scrambled =
        l.section(0, shm_types::KvPart::K).start..l.section(1, shm_types::KvPart::V).end;
    for v in &mut payload[scrambled] {
        *v *= -3.0;
    }
    let (mut c, mut d) = (vec![0.0; n], vec![0.0; n]);
    let view = KvCacheView::new(&h, hub.layout(), KvValues::F32(&payload)).unwrap();
    dock.fuse(&view, &mut c, &mut d);
    assert_eq!(a, c);
    assert_eq!(b, d);
}

/// Query at position a, fused key of a token at frame t: with `rope_align` the logit depends only
/// on t − a. Two frames hold the same content (before the hub's rotation); query a vs frame 0 must
/// equal query a + 1 vs frame 1.
#[test]
fn realigned_logits_depend_only_on_the_position_difference() {
    let hub = hub_shape([2, 1, 1], 2);
    let layout = hub.layout();
    let mut rng = checkpoint::Seeded::new(4).rng("content");
    let mut payload = vec![0.0f32; layout.total_len()];
    let rope3d = RopeTable::rope_3d([2, 1, 1], 12, 10000.0).unwrap();
    for l in 0..2 {
        for part in [shm_types::KvPart::K, shm_types::KvPart::V] {
            let sec = layout.section(l, part);
            let content: Vec<f32> = (0..24).map(|_| rng.next_normal() as f32).collect();
            payload[sec.start..sec.start + 24].copy_from_slice(&content);
            payload[sec.start + 24..sec.start + 48].copy_from_slice(&content);
            if part == shm_types::KvPart::K {
                rope3d.apply(&mut payload[sec.clone()], 2); // what the hub caches: K̂
            }
        }
    }
    let mut h = KvHeader::default();
    h.write_shape(&hub, KvDtype::F32);
    let view = KvCacheView::new(&h, layout, KvValues::F32(&payload)).unwrap();
    let q: Vec<f32> = (0..16).map(|_| rng.next_normal() as f32).collect();
    let logit_gap = |rope_align: bool| -> f64 {
        let mut dock = Dock::load(
            &mut RandomSource(5),
            dock_cfg(Fusion::KvFusion, rope_align, 1),
            hub,
            1,
        )
        .unwrap();
        let n = dock.fused_len();
        let (mut fk, mut fv) = (vec![0.0; n], vec![0.0; n]);
        dock.fuse(&view, &mut fk, &mut fv);
        let mut worst = 0.0f64;
        for a in [0.0, 3.0, 17.0] {
            let mut qs = [q.clone(), q.clone()].concat();
            RopeTable::rope_1d(&[a, a + 1.0], 8, 10000.0).apply(&mut qs, 2);
            for head in 0..2 {
                let dot = |qi: &[f32], k: &[f32]| -> f64 {
                    (0..8)
                        .map(|c| f64::from(qi[head * 8 + c]) * f64::from(k[head * 8 + c]))
                        .sum()
                };
                let l0 = dot(&qs[..16], &fk[..16]);
                let l1 = dot(&qs[16..], &fk[16..32]);
                worst = worst.max((l0 - l1).abs());
            }
        }
        worst
    };
    assert!(logit_gap(true) < 1e-4, "aligned: {}", logit_gap(true));
    assert!(
        logit_gap(false) > 1e-3,
        "without realignment the 3D basis leaks in: {}",
        logit_gap(false)
    );
}

fn tiny_action(fusion: Fusion, rope_align: bool) -> ActionConfig {
    ActionConfig {
        dim: 16,
        ffn_dim: 32,
        num_heads: 2,
        head_dim: 8,
        num_layers: 2,
        action_dim: 3,
        horizon: 4,
        freq_dim: 256,
        eps: 1e-6,
        steps: 3,
        shift: 5.0,
        readout: Some(models::fusion::lite::Readout::KvFusion),
        key_aggregation_order: None,
        position_interface: None,
        action_text_cross_attn: None,
        camera_layout: None,
        fusion,
        rope_align,
        noise: Default::default(),
        weights: None,
        stats: None,
        normalization: Default::default(),
        stepwise_action_norm: false,
        seed: 7,
        threads: None,
    }
}

// ---- the literal f64 reference of the whole head ------------------------------------------------

fn t(w: &mut RandomSource, name: &str, shape: &[usize]) -> Vec<f64> {
    w.tensor(name, shape, Init::Const(0.0))
        .unwrap()
        .iter()
        .map(|&v| f64::from(v))
        .collect()
}

fn lin(w: &mut RandomSource, x: &[f64], rows: usize, name: &str, i: usize, o: usize) -> Vec<f64> {
    let wt = t(w, &format!("{name}.weight"), &[o, i]);
    let b = t(w, &format!("{name}.bias"), &[o]);
    linear(x, rows, &wt, &b, o)
}

/// The action queries' and keys' rotation `x [H, heads·hd]` in f64: 1D at positions 0..H−1,
/// or with `lifted_3d` docs/design.md §13's per-head angles on the hub's `grid`, written out here.
fn action_rope(x: &mut [f64], c: &ActionConfig, grid: [usize; 3]) {
    let (heads, hd) = (c.num_heads, c.head_dim);
    if c.position_interface != Some(PositionInterface::Lifted3d) {
        let pos: Vec<f64> = (0..c.horizon).map(|i| i as f64).collect();
        return rope_1d(x, &pos, heads, hd, 10000.0);
    }
    let anchors: &[(f64, f64)] = match c.camera_layout.unwrap_or_default() {
        CameraLayout::Robotwin => &[(1.0 / 3.0, 0.5), (5.0 / 6.0, 0.25), (5.0 / 6.0, 0.75)],
        CameraLayout::Center => panic!("lifted_3d has no single-view layout"),
        _ => &[(0.5, 0.25), (0.5, 0.75)],
    };
    let views = anchors.len();
    let orders = [
        [0, 1, 2],
        [0, 2, 1],
        [1, 2, 0],
        [1, 0, 2],
        [2, 0, 1],
        [2, 1, 0],
    ];
    let d_hw = hd / 3;
    let d_t = hd - 2 * d_hw;
    for i in 0..c.horizon {
        for h in 0..heads {
            for p in 0..hd / 2 {
                let angle = if p < d_t / 2 {
                    i as f64 * 10000f64.powf(-2.0 * p as f64 / d_t as f64)
                } else {
                    let r = (p - d_t / 2) % (d_hw / 2);
                    let view = if views == 3 {
                        orders[h % 6][r % 3]
                    } else {
                        (r + h) % views
                    };
                    let (a_h, a_w) = anchors[view];
                    let at = if p < d_t / 2 + d_hw / 2 {
                        a_h * grid[1] as f64 - 0.5
                    } else {
                        a_w * grid[2] as f64 - 0.5
                    };
                    at * 10000f64.powf(-2.0 * r as f64 / d_hw as f64)
                };
                let c0 = (i * heads + h) * hd + 2 * p;
                let (a, b) = (x[c0], x[c0 + 1]);
                let (sn, cs) = angle.sin_cos();
                x[c0] = a * cs - b * sn;
                x[c0 + 1] = a * sn + b * cs;
            }
        }
    }
}

/// docs/design.md §5.3 step by step, on fused K̃, Ṽ taken from the (already verified) literal docking.
fn reference_actions(
    c: &ActionConfig,
    fused_k: &[f32],
    fused_v: &[f32],
    grid: [usize; 3],
    view: &KvCacheView<'_>,
    noise: &[f32],
) -> Vec<f64> {
    let s = grid.iter().product::<usize>();
    let mut w = RandomSource(11);
    let (d, width, hz, a_dim) = (c.dim, c.num_heads * c.head_dim, c.horizon, c.action_dim);
    let (heads, hd) = (c.num_heads, c.head_dim);
    // With action_text_cross_attn: the MoT head's cross-attention over the context section.
    let cross = (c.action_text_cross_attn == Some(true))
        .then(|| reference_context(&mut w, view, d, width, c.num_layers, c.eps));
    let sig: Vec<f64> = (0..=c.steps)
        .map(|k| {
            let u = 1.0 - k as f64 / c.steps as f64;
            c.shift * u / (1.0 + (c.shift - 1.0) * u)
        })
        .collect();
    let mut x: Vec<f64> = noise.iter().map(|&v| f64::from(v)).collect();
    for k in 0..c.steps {
        let tau = 1000.0 * sig[k];
        let half = c.freq_dim / 2;
        let mut f = vec![0.0; c.freq_dim];
        for i in 0..half {
            let fr = 10000f64.powf(-(i as f64) / half as f64);
            f[i] = (tau * fr).cos();
            f[half + i] = (tau * fr).sin();
        }
        let te: Vec<f64> = lin(&mut w, &f, 1, "time_embedding.0", c.freq_dim, d)
            .into_iter()
            .map(silu)
            .collect();
        let te = lin(&mut w, &te, 1, "time_embedding.2", d, d);
        let tm = lin(
            &mut w,
            &te.into_iter().map(silu).collect::<Vec<_>>(),
            1,
            "time_projection.1",
            d,
            6 * d,
        );
        let mut a = lin(&mut w, &x, hz, "action_encoder", a_dim, d);
        for j in 0..c.num_layers {
            let p = format!("blocks.{j}");
            let m = t(&mut w, &format!("{p}.modulation"), &[1, 6, d]);
            let e: Vec<f64> = (0..6 * d).map(|i| m[i] + tm[i]).collect();
            let ch = |i: usize| e[i * d..(i + 1) * d].to_vec();
            let h = layer_norm_modulated(&a, d, c.eps, &ch(0), &ch(1));
            let mut q = lin(&mut w, &h, hz, &format!("{p}.self_attn.q"), d, width);
            rms_norm(
                &mut q,
                width,
                c.eps,
                &t(&mut w, &format!("{p}.self_attn.norm_q.weight"), &[width]),
            );
            let mut kk = lin(&mut w, &h, hz, &format!("{p}.self_attn.k"), d, width);
            rms_norm(
                &mut kk,
                width,
                c.eps,
                &t(&mut w, &format!("{p}.self_attn.norm_k.weight"), &[width]),
            );
            let vv = lin(&mut w, &h, hz, &format!("{p}.self_attn.v"), d, width);
            action_rope(&mut q, c, grid);
            action_rope(&mut kk, c, grid);
            // Mixed-context keys and values: [k; K̃_j], [v; Ṽ_j].
            let fk: Vec<f64> = fused_k[j * s * width..(j + 1) * s * width]
                .iter()
                .map(|&v| f64::from(v))
                .collect();
            let fv: Vec<f64> = fused_v[j * s * width..(j + 1) * s * width]
                .iter()
                .map(|&v| f64::from(v))
                .collect();
            let keys = [kk, fk].concat();
            let vals = [vv, fv].concat();
            let n = hz + s;
            let mut att = vec![0.0; hz * width];
            for hh in 0..heads {
                for i in 0..hz {
                    let lg: Vec<f64> = (0..n)
                        .map(|r| {
                            (0..hd)
                                .map(|cc| {
                                    q[i * width + hh * hd + cc] * keys[r * width + hh * hd + cc]
                                })
                                .sum::<f64>()
                                / (hd as f64).sqrt()
                        })
                        .collect();
                    let mx = lg.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                    let ex: Vec<f64> = lg.iter().map(|l| (l - mx).exp()).collect();
                    let sum: f64 = ex.iter().sum();
                    for cc in 0..hd {
                        att[i * width + hh * hd + cc] = (0..n)
                            .map(|r| ex[r] / sum * vals[r * width + hh * hd + cc])
                            .sum();
                    }
                }
            }
            let o = lin(&mut w, &att, hz, &format!("{p}.self_attn.o"), width, d);
            for i in 0..hz * d {
                a[i] += ch(2)[i % d] * o[i];
            }
            if let Some((ck, cv)) = &cross {
                let rows = view.layout.context_rows;
                reference_cross(
                    &mut w,
                    &p,
                    &mut a,
                    (&ck[j], &cv[j]),
                    rows,
                    (d, heads, hd),
                    c.eps,
                );
            }
            let h2 = layer_norm_modulated(&a, d, c.eps, &ch(3), &ch(4));
            let f1: Vec<f64> = lin(&mut w, &h2, hz, &format!("{p}.ffn.0"), d, c.ffn_dim)
                .into_iter()
                .map(gelu)
                .collect();
            let f2 = lin(&mut w, &f1, hz, &format!("{p}.ffn.2"), c.ffn_dim, d);
            for i in 0..hz * d {
                a[i] += ch(5)[i % d] * f2[i];
            }
        }
        let v = lin(&mut w, &a, hz, "head", d, a_dim);
        for i in 0..x.len() {
            x[i] += v[i] * (sig[k + 1] - sig[k]);
        }
    }
    x
}

#[test]
fn the_whole_head_matches_a_literal_f64_reference() {
    let hub = hub_shape([2, 2, 2], 3);
    let (h, payload) = random_kv(&hub, 6);
    let view = KvCacheView::new(&h, hub.layout(), KvValues::F32(&payload)).unwrap();
    let (hb, bits) = as_bf16(&hub, &h, &payload);
    let view_bf16 = KvCacheView::new(&hb, hub.layout(), KvValues::Bf16(&bits)).unwrap();
    // Another frame first: nothing of it (the packed video keys) may leak into the next.
    let (h0, payload0) = random_kv(&hub, 7);
    let earlier = KvCacheView::new(&h0, hub.layout(), KvValues::F32(&payload0)).unwrap();
    // docs/design.md §11: f32 within 1e-4 of the f64 reference, bf16 within 2e-2.
    let cases = [(Fusion::KvFusion, true), (Fusion::FinalLayer, false)]
        .into_iter()
        .flat_map(|c| [1, 2].map(|t| (c, t)))
        .flat_map(|c| [(Precision::F32, 1e-4), (Precision::Bf16, 2e-2)].map(|p| (c, p)));
    for (((fusion, rope_align), threads), (precision, tol)) in cases {
        let cfg = tiny_action(fusion, rope_align);
        let mut source = RandomSource(11);
        let mut w = WithPrecision::new(&mut source, precision);
        let mut head = ActionHead::load(&mut w, cfg.clone(), hub, threads).unwrap();
        let noise: Vec<f32> = (0..12).map(|i| ((i as f32) * 0.7).sin()).collect();
        let mut actions = vec![0.0; 12];
        head.run(&earlier, &noise, &mut actions);
        head.run(&view, &noise, &mut actions);
        // The reference docks literally, then samples in f64.
        let n = head.dock.fused_len();
        let (mut lk, mut lv) = (vec![0.0; n], vec![0.0; n]);
        head.dock
            .full()
            .expect("readout = kv_fusion")
            .fuse_literal(&view, &mut lk, &mut lv);
        let ef = max_rel(&head.fused_k, &f64s(&lk));
        assert!(ef <= tol, "{precision} fast vs literal docking: {ef:e}");
        let want = reference_actions(&cfg, &lk, &lv, [2, 2, 2], &view, &noise);
        let e = max_rel(&actions, &want);
        assert!(
            e <= tol,
            "{precision} {fusion:?}, {threads} threads: actions differ from the reference by {e:e}: {actions:?} vs {want:?}"
        );
        assert_eq!(head.timesteps().len(), 3);
        let mut from_bf16 = vec![0.0; 12];
        head.run(&view_bf16, &noise, &mut from_bf16);
        assert_close_to_f32_cache(
            &from_bf16,
            &actions,
            precision,
            &format!("{precision} {fusion:?}"),
        );
    }
}

#[test]
fn the_same_seed_and_frame_give_bit_identical_actions() {
    use head_worker::head::DockedHead;
    let hub = hub_shape([1, 2, 2], 2);
    let (mut h, payload) = random_kv(&hub, 8);
    let run = |seq: u64, h: &mut KvHeader| -> Vec<f32> {
        h.seq = seq;
        let mut head = ActionHead::load(
            &mut checkpoint::Seeded::new(3),
            tiny_action(Fusion::KvFusion, true),
            hub,
            1,
        )
        .unwrap();
        let view = KvCacheView::new(h, hub.layout(), KvValues::F32(&payload)).unwrap();
        let mut out = vec![0.0; head.output_len()];
        head.forward(&view, &mut out).unwrap();
        out
    };
    let a = run(5, &mut h);
    let b = run(5, &mut h);
    assert!(a.iter().zip(&b).all(|(x, y)| x.to_bits() == y.to_bits()));
    assert!(a.iter().all(|v| v.is_finite()));
    assert_ne!(a, run(6, &mut h), "another frame draws other noise");
}

// ---- the MoT baseline head (docs/design.md §5.4) against its literal f64 reference -----------------------

fn noise_mot() -> Vec<f32> {
    (0..12).map(|i| ((i as f32) * 0.9).cos()).collect()
}

/// `text_embedding` of the cache's context section, then every block's cross-attention K
/// (RMS-normed) and V, in f64.
fn reference_context(
    w: &mut RandomSource,
    view: &KvCacheView<'_>,
    d: usize,
    width: usize,
    layers: usize,
    eps: f64,
) -> (Vec<Vec<f64>>, Vec<Vec<f64>>) {
    let (rows, td) = (view.layout.context_rows, view.layout.text_dim);
    let raw: Vec<f64> = view.context().iter().map(f64::from).collect();
    let ctx: Vec<f64> = lin(w, &raw, rows, "text_embedding.0", td, d)
        .into_iter()
        .map(gelu)
        .collect();
    let ctx = lin(w, &ctx, rows, "text_embedding.2", d, d);
    let (mut ck, mut cv) = (Vec::new(), Vec::new());
    for i in 0..layers {
        let mut k = lin(w, &ctx, rows, &format!("blocks.{i}.cross_attn.k"), d, width);
        let norm = t(w, &format!("blocks.{i}.cross_attn.norm_k.weight"), &[width]);
        rms_norm(&mut k, width, eps, &norm);
        ck.push(k);
        cv.push(lin(
            w,
            &ctx,
            rows,
            &format!("blocks.{i}.cross_attn.v"),
            d,
            width,
        ));
    }
    (ck, cv)
}

/// Block `p`'s cross-attention over the context's `(K, V)` of `rows` rows, ungated, added to
/// `a [H, d]` (after the self-attention, before the FFN).
fn reference_cross(
    w: &mut RandomSource,
    p: &str,
    a: &mut [f64],
    (ck, cv): (&[f64], &[f64]),
    rows: usize,
    (d, heads, hd): (usize, usize, usize),
    eps: f64,
) {
    let width = heads * hd;
    let hz = a.len() / d;
    let n3 = layer_norm_modulated(a, d, eps, &vec![0.0; d], &vec![0.0; d]);
    let (nw, nb) = (
        t(w, &format!("{p}.norm3.weight"), &[d]),
        t(w, &format!("{p}.norm3.bias"), &[d]),
    );
    let hn: Vec<f64> = (0..hz * d).map(|j| n3[j] * nw[j % d] + nb[j % d]).collect();
    let mut cq = lin(w, &hn, hz, &format!("{p}.cross_attn.q"), d, width);
    let norm = t(w, &format!("{p}.cross_attn.norm_q.weight"), &[width]);
    rms_norm(&mut cq, width, eps, &norm);
    let ca = attention(&cq, ck, cv, hz, rows, heads, hd);
    let co = lin(w, &ca, hz, &format!("{p}.cross_attn.o"), width, d);
    for (x, o) in a.iter_mut().zip(co) {
        *x += o;
    }
}

fn reference_mot(
    c: &head_worker::heads::mot::MotConfig,
    view: &KvCacheView<'_>,
    noise: &[f32],
) -> Vec<f64> {
    let mut w = RandomSource(13);
    let (d, width, hz, a_dim) = (c.dim, c.num_heads * c.head_dim, c.horizon, c.action_dim);
    let (heads, hd) = (c.num_heads, c.head_dim);
    let (s, rows) = (view.layout.num_tokens, view.layout.context_rows);
    let (ck, cv) = reference_context(&mut w, view, d, width, c.num_layers, c.eps);
    let sig: Vec<f64> = (0..=c.steps)
        .map(|k| {
            let u = 1.0 - k as f64 / c.steps as f64;
            c.shift * u / (1.0 + (c.shift - 1.0) * u)
        })
        .collect();
    let mut x: Vec<f64> = noise.iter().map(|&v| f64::from(v)).collect();
    for k in 0..c.steps {
        let half = c.freq_dim / 2;
        let mut f = vec![0.0; c.freq_dim];
        for i in 0..half {
            let fr = 10000f64.powf(-(i as f64) / half as f64);
            f[i] = (1000.0 * sig[k] * fr).cos();
            f[half + i] = (1000.0 * sig[k] * fr).sin();
        }
        let te: Vec<f64> = lin(&mut w, &f, 1, "time_embedding.0", c.freq_dim, d)
            .into_iter()
            .map(silu)
            .collect();
        let te = lin(&mut w, &te, 1, "time_embedding.2", d, d);
        let tm = lin(
            &mut w,
            &te.into_iter().map(silu).collect::<Vec<_>>(),
            1,
            "time_projection.1",
            d,
            6 * d,
        );
        let mut a = lin(&mut w, &x, hz, "action_encoder", a_dim, d);
        for i in 0..c.num_layers {
            let p = format!("blocks.{i}");
            let m = t(&mut w, &format!("{p}.modulation"), &[1, 6, d]);
            let e: Vec<f64> = (0..6 * d).map(|j| m[j] + tm[j]).collect();
            let ch = |j: usize| e[j * d..(j + 1) * d].to_vec();
            let h = layer_norm_modulated(&a, d, c.eps, &ch(0), &ch(1));
            let mut q = lin(&mut w, &h, hz, &format!("{p}.self_attn.q"), d, width);
            rms_norm(
                &mut q,
                width,
                c.eps,
                &t(&mut w, &format!("{p}.self_attn.norm_q.weight"), &[width]),
            );
            let mut kk = lin(&mut w, &h, hz, &format!("{p}.self_attn.k"), d, width);
            rms_norm(
                &mut kk,
                width,
                c.eps,
                &t(&mut w, &format!("{p}.self_attn.norm_k.weight"), &[width]),
            );
            let vv = lin(&mut w, &h, hz, &format!("{p}.self_attn.v"), d, width);
            let pos: Vec<f64> = (0..hz).map(|j| j as f64).collect();
            rope_1d(&mut q, &pos, heads, hd, 10000.0);
            rope_1d(&mut kk, &pos, heads, hd, 10000.0);
            // Hub layer i's keys as they are (3D-rotated), and its values.
            let hub_k: Vec<f64> = view.k(i).iter().map(f64::from).collect();
            let hub_v: Vec<f64> = view.v(i).iter().map(f64::from).collect();
            let att = attention(
                &q,
                &[kk, hub_k].concat(),
                &[vv, hub_v].concat(),
                hz,
                hz + s,
                heads,
                hd,
            );
            let o = lin(&mut w, &att, hz, &format!("{p}.self_attn.o"), width, d);
            for j in 0..hz * d {
                a[j] += ch(2)[j % d] * o[j];
            }
            reference_cross(
                &mut w,
                &p,
                &mut a,
                (&ck[i], &cv[i]),
                rows,
                (d, heads, hd),
                c.eps,
            );
            let h2 = layer_norm_modulated(&a, d, c.eps, &ch(3), &ch(4));
            let f1: Vec<f64> = lin(&mut w, &h2, hz, &format!("{p}.ffn.0"), d, c.ffn_dim)
                .into_iter()
                .map(gelu)
                .collect();
            let f2 = lin(&mut w, &f1, hz, &format!("{p}.ffn.2"), c.ffn_dim, d);
            for j in 0..hz * d {
                a[j] += ch(5)[j % d] * f2[j];
            }
        }
        let v = lin(&mut w, &a, hz, "head", d, a_dim);
        for j in 0..x.len() {
            x[j] += v[j] * (sig[k + 1] - sig[k]);
        }
    }
    x
}

#[test]
fn the_mot_head_matches_a_literal_f64_reference() {
    use head_worker::heads::mot::{MotConfig, MotHead};
    let hub = hub_shape([1, 2, 2], 3);
    let (h, payload) = random_kv(&hub, 12);
    let view = KvCacheView::new(&h, hub.layout(), KvValues::F32(&payload)).unwrap();
    let (hb, bits) = as_bf16(&hub, &h, &payload);
    let view_bf16 = KvCacheView::new(&hb, hub.layout(), KvValues::Bf16(&bits)).unwrap();
    let cfg = MotConfig {
        dim: 16,
        ffn_dim: 32,
        num_heads: 2,
        head_dim: 12,
        num_layers: 3,
        action_dim: 3,
        horizon: 4,
        freq_dim: 256,
        eps: 1e-6,
        steps: 3,
        shift: 5.0,
        weights: None,
        stats: None,
        normalization: Default::default(),
        stepwise_action_norm: false,
        seed: 0,
        threads: None,
    };
    let want = reference_mot(&cfg, &view, &noise_mot());
    for threads in [1, 2] {
        for (precision, tol) in [(Precision::F32, 1e-4), (Precision::Bf16, 2e-2)] {
            let mut source = RandomSource(13);
            let mut w = WithPrecision::new(&mut source, precision);
            let mut head = MotHead::load(&mut w, cfg.clone(), hub, threads).unwrap();
            let mut actions = vec![0.0; 12];
            head.run(&view, &noise_mot(), &mut actions);
            let e = max_rel(&actions, &want);
            assert!(
                e <= tol,
                "{precision} MoT differs from the reference by {e:e}: {actions:?} vs {want:?}"
            );
            let mut from_bf16 = vec![0.0; 12];
            head.run(&view_bf16, &noise_mot(), &mut from_bf16);
            assert_close_to_f32_cache(&from_bf16, &actions, precision, &format!("{precision} MoT"));
        }
    }
    // It uses the hub's layers, heads and head_dim as they are: anything else is refused.
    let wrong = MotConfig {
        num_layers: 2,
        ..cfg
    };
    let e = MotHead::load(&mut RandomSource(13), wrong, hub, 1)
        .err()
        .unwrap();
    assert!(
        matches!(e, head_worker::head::HeadLoadError::Table(_)),
        "{e:?}"
    );
    let e = e.to_string();
    assert!(e.contains("2 x 2 x 12") && e.contains("3 x 2 x 12"), "{e}");
}

// ---- the authors' readouts (docs/design.md §13) against a literal f64 reference -------------------------

/// The released head's table at the tiny hub's heads (2 x 12), three steps, two action layers.
fn tiny_released(readout: Readout, position: PositionInterface) -> ActionConfig {
    ActionConfig {
        head_dim: 12,
        readout: Some(readout),
        position_interface: Some(position),
        action_text_cross_attn: Some(false),
        key_aggregation_order: Some(models::fusion::lite::KeyAggregationOrder::NormRopeThenFuse),
        ..tiny_action(Fusion::KvFusion, true)
    }
}

/// The 3D rotation of docs/design.md §4 undone in f64 on every `[S_v, D']` row block of `k`.
fn undo_rope3d(k: &mut [f64], hub: &KvShape) {
    let [gf, gh, gw] = hub.grid.map(|g| g as usize);
    let (heads, d) = (hub.num_heads as usize, hub.head_dim as usize);
    let [d_t, d_h, _] = rope3d_split(hub.head_dim).unwrap().map(|x| x as usize);
    let width = heads * d;
    let s = gf * gh * gw;
    for (row, x) in k.chunks_exact_mut(width).enumerate() {
        let t = row % s;
        let pos = [
            (t / (gh * gw)) as f64,
            (t / gw % gh) as f64,
            (t % gw) as f64,
        ];
        for p in 0..d / 2 {
            let (axis, r, dim) = if p < d_t / 2 {
                (0, p, d_t)
            } else if p < (d_t + d_h) / 2 {
                (1, p - d_t / 2, d_h)
            } else {
                (2, p - (d_t + d_h) / 2, d - d_t - d_h)
            };
            let angle = pos[axis] * hub.rope_theta.powf(-2.0 * r as f64 / dim as f64);
            let (sn, cs) = angle.sin_cos();
            for h in 0..heads {
                let c = h * d + 2 * p;
                let (a, b) = (x[c], x[c + 1]);
                x[c] = a * cs + b * sn;
                x[c + 1] = b * cs - a * sn;
            }
        }
    }
}

/// The readout of docs/design.md §13 written out: per head the softmax over the layers of
/// `lite_kv_fusion_logits[h, ℓ, j]` (in f64, each weight rounded as the precision holds it),
/// the mix of K̂ and V, the retraction; or the last layer as it is.
fn reference_readout(
    cfg: &ActionConfig,
    hub: &KvShape,
    view: &KvCacheView<'_>,
    precision: Precision,
) -> (Vec<f64>, Vec<f64>) {
    let (heads, lv) = (hub.num_heads as usize, hub.num_layers as usize);
    let mut w = RandomSource(11);
    let logits = t(
        &mut w,
        "lite_kv_fusion_logits",
        &[heads, lv, cfg.num_layers],
    );
    reference_readout_of(cfg, &logits, hub, view, precision)
}

/// [`reference_readout`] of given `lite_kv_fusion_logits [H, L_v, L_a]`.
fn reference_readout_of(
    cfg: &ActionConfig,
    logits: &[f64],
    hub: &KvShape,
    view: &KvCacheView<'_>,
    precision: Precision,
) -> (Vec<f64>, Vec<f64>) {
    let (heads, d, lv) = (
        hub.num_heads as usize,
        hub.head_dim as usize,
        hub.num_layers as usize,
    );
    let (s, la, width) = (hub.num_tokens() as usize, cfg.num_layers, heads * d);
    let weight = |h: usize, l: usize, j: usize| -> f64 {
        if cfg.readout == Some(Readout::FinalLayer) {
            return f64::from(u8::from(l == lv - 1));
        }
        let z: Vec<f64> = (0..lv).map(|m| logits[(h * lv + m) * la + j]).collect();
        let max = z.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let sum: f64 = z.iter().map(|v| (v - max).exp()).sum();
        let w = (z[l] - max).exp() / sum;
        match precision {
            Precision::F32 => w,
            Precision::Bf16 => f64::from(shm_types::dtype::from_bf16(shm_types::dtype::to_bf16(
                w as f32,
            ))),
        }
    };
    let fuse_raw = cfg.key_aggregation_order == Some(KeyAggregationOrder::FuseThenNormRope);
    let (mut fk, mut fv) = (vec![0.0; la * s * width], vec![0.0; la * s * width]);
    for l in 0..lv {
        // F→N+R mixes the hub's keys before their norm and RoPE.
        let k = if fuse_raw {
            view.raw_k(l).expect("a cache with raw keys").to_f32_vec()
        } else {
            view.k(l).to_f32_vec()
        };
        let v = view.v(l).to_f32_vec();
        for j in 0..la {
            for tok in 0..s {
                for c in 0..width {
                    let wl = weight(c / d, l, j);
                    fk[(j * s + tok) * width + c] += wl * f64::from(k[tok * width + c]);
                    fv[(j * s + tok) * width + c] += wl * f64::from(v[tok * width + c]);
                }
            }
        }
    }
    if cfg.readout == Some(Readout::LiteKvFusion)
        && cfg.position_interface == Some(PositionInterface::Retracted1d)
    {
        undo_rope3d(&mut fk, hub);
    }
    if fuse_raw {
        // k_fused_norm.{j} over the full width, then the hub's 3D rotation.
        let mut w = RandomSource(11);
        let grid = hub.grid.map(|g| g as usize);
        for (j, kj) in fk.chunks_exact_mut(s * width).enumerate() {
            let norm = t(&mut w, &format!("k_fused_norm.{j}.weight"), &[width]);
            rms_norm(kj, width, cfg.eps, &norm);
            rope_3d(kj, grid, heads, d, hub.rope_theta);
        }
    }
    (fk, fv)
}

#[test]
fn the_authors_readouts_match_a_literal_f64_reference() {
    // The cache as every readout reads it, and with the raw keys section (F→N+R).
    let hubs = [false, true].map(|raw_keys| KvShape {
        raw_keys,
        ..hub_shape([1, 2, 3], 3)
    });
    let caches = hubs.map(|hub| {
        let (h, payload) = random_kv(&hub, 21);
        let (hb, bits) = as_bf16(&hub, &h, &payload);
        (h, payload, hb, bits)
    });
    let views: Vec<[KvCacheView<'_>; 2]> = hubs
        .iter()
        .zip(&caches)
        .map(|(hub, (h, payload, hb, bits))| {
            [
                KvCacheView::new(h, hub.layout(), KvValues::F32(payload)).unwrap(),
                KvCacheView::new(hb, hub.layout(), KvValues::Bf16(bits)).unwrap(),
            ]
        })
        .collect();
    // Every row of the authors' table read through the cache: Faster-WAM, No TextCA, N+R→F,
    // Lifted 3D, F→N+R, Final-layer.
    let (nr_f, f_nr) = (
        KeyAggregationOrder::NormRopeThenFuse,
        KeyAggregationOrder::FuseThenNormRope,
    );
    let readouts = [
        (
            Readout::LiteKvFusion,
            nr_f,
            PositionInterface::Retracted1d,
            false,
        ),
        (
            Readout::LiteKvFusion,
            nr_f,
            PositionInterface::Native3d,
            false,
        ),
        (
            Readout::LiteKvFusion,
            nr_f,
            PositionInterface::Native3d,
            true,
        ),
        (
            Readout::LiteKvFusion,
            nr_f,
            PositionInterface::Lifted3d,
            false,
        ),
        (
            Readout::LiteKvFusion,
            f_nr,
            PositionInterface::Native3d,
            true,
        ),
        (Readout::FinalLayer, nr_f, PositionInterface::Native3d, true),
    ];
    let noise: Vec<f32> = (0..12).map(|i| ((i as f32) * 0.3).cos()).collect();
    for (readout, order, position, cross) in readouts {
        let raw = usize::from(order == f_nr);
        let hub = hubs[raw];
        for (precision, tol) in [(Precision::F32, 1e-4), (Precision::Bf16, 2e-2)] {
            for threads in [1, 2] {
                for (cache, v) in [("f32", &views[raw][0]), ("bf16", &views[raw][1])] {
                    let what = format!(
                        "{readout:?} {order:?} {position:?} TextCA {cross} {precision} {threads} threads, {cache} cache"
                    );
                    let cfg = ActionConfig {
                        action_text_cross_attn: Some(cross),
                        key_aggregation_order: Some(order),
                        ..tiny_released(readout, position)
                    };
                    let mut source = RandomSource(11);
                    let mut w = WithPrecision::new(&mut source, precision);
                    let mut head = ActionHead::load(&mut w, cfg.clone(), hub, threads).unwrap();
                    let mut actions = vec![0.0; 12];
                    head.run(v, &noise, &mut actions);
                    let (rk, rv) = reference_readout(&cfg, &hub, v, precision);
                    let ek = max_rel(&head.fused_k, &rk);
                    let ev = max_rel(&head.fused_v, &rv);
                    assert!(ek <= tol && ev <= tol, "{what}: fused K {ek:e}, V {ev:e}");
                    if readout == Readout::FinalLayer {
                        assert!(ek == 0.0 && ev == 0.0, "{what}: the last layer as it is");
                    }
                    let rk32: Vec<f32> = rk.iter().map(|&x| x as f32).collect();
                    let rv32: Vec<f32> = rv.iter().map(|&x| x as f32).collect();
                    let grid = hub.grid.map(|g| g as usize);
                    let want = reference_actions(&cfg, &rk32, &rv32, grid, v, &noise);
                    let e = max_rel(&actions, &want);
                    assert!(
                        e <= tol,
                        "{what}: actions differ from the reference by {e:e}"
                    );
                }
            }
        }
    }
}

#[test]
fn lite_docking_at_the_paper_shape_matches_the_reference() {
    // 30 layers, 98 tokens (7 x 14), 24 x 128.
    let hub = KvShape::wan(30, [1, 7, 14], (24, 128), (0, 0)).unwrap();
    let (h, payload) = random_kv(&hub, 5);
    let view = KvCacheView::new(&h, hub.layout(), KvValues::F32(&payload)).unwrap();
    let (hb, bits) = as_bf16(&hub, &h, &payload);
    let view_bf16 = KvCacheView::new(&hb, hub.layout(), KvValues::Bf16(&bits)).unwrap();
    let cfg = ActionConfig {
        num_heads: 24,
        head_dim: 128,
        num_layers: 1,
        ..tiny_released(Readout::LiteKvFusion, PositionInterface::Retracted1d)
    };
    for (precision, tol) in [(Precision::F32, 1e-4), (Precision::Bf16, 2e-2)] {
        let mut source = RandomSource(11);
        let mut w = WithPrecision::new(&mut source, precision);
        let mut head = ActionHead::load(&mut w, cfg.clone(), hub, 2).unwrap();
        let n = head.dock.fused_len();
        let (mut fk, mut fv) = (vec![0.0; n], vec![0.0; n]);
        for v in [&view, &view_bf16] {
            head.dock.fuse(v, &mut fk, &mut fv);
            let (rk, rv) = reference_readout(&cfg, &hub, v, precision);
            let (ek, ev) = (max_rel(&fk, &rk), max_rel(&fv, &rv));
            assert!(
                ek <= tol && ev <= tol,
                "{precision}: fused K {ek:e}, V {ev:e}"
            );
        }
    }
}

#[test]
fn lifted_positions_are_the_literal_anchors_of_every_layout() {
    // 6 heads of 12 (split 4 + 4 + 4) on a 3 x 4 grid: two and three views.
    let hub = KvShape {
        num_heads: 6,
        ..hub_shape([1, 3, 4], 2)
    };
    for layout in [
        CameraLayout::Horizontal,
        CameraLayout::Libero,
        CameraLayout::Robotwin,
    ] {
        let cfg = ActionConfig {
            num_heads: 6,
            camera_layout: Some(layout),
            ..tiny_released(Readout::LiteKvFusion, PositionInterface::Lifted3d)
        };
        let table = models::fusion::lite::lifted_action_rope(cfg.horizon, &hub, layout).unwrap();
        let width = 6 * 12;
        // Every head of a token alike: what differs after is the heads' anchors.
        let x: Vec<f32> = (0..cfg.horizon * width)
            .map(|i| ((i % 12) as f32 * 0.37 + (i / width) as f32).sin())
            .collect();
        let mut got = x.clone();
        table.apply(&mut got, 6);
        let mut want = f64s(&x);
        action_rope(&mut want, &cfg, [1, 3, 4]);
        let e = max_rel(&got, &want);
        assert!(e <= 1e-6, "{layout:?}: {e:e}");
        // Heads 0 and 1 sit at other views for every spatial pair; with two views, heads 0
        // and 2 at the same.
        assert_ne!(got[0..12], got[12..24], "{layout:?}");
        if layout != CameraLayout::Robotwin {
            assert_eq!(got[0..12], got[24..36], "{layout:?}");
        }
    }
    let e = models::fusion::lite::lifted_action_rope(4, &hub, CameraLayout::Center).unwrap_err();
    assert!(e.contains("several cameras"), "{e}");
}

#[test]
fn released_options_are_checked_against_the_hub_and_the_seven() {
    let hub = hub_shape([1, 2, 2], 3);
    let load = |cfg: ActionConfig| {
        let mut source = RandomSource(11);
        ActionHead::load(&mut source, cfg, hub, 1)
            .err()
            .map(|e| e.to_string())
    };
    // The hub's heads are 2 x 12; the paper's full form projects to 2 x 8, Lite cannot.
    let e = load(ActionConfig {
        readout: None,
        ..tiny_action(Fusion::KvFusion, true)
    })
    .unwrap();
    assert!(e.contains("2 x 8") && e.contains("the hub 2 x 12"), "{e}");
    let e = load(ActionConfig {
        position_interface: Some(PositionInterface::Native3d),
        action_text_cross_attn: Some(true),
        readout: Some(Readout::FinalLayer),
        key_aggregation_order: Some(models::fusion::lite::KeyAggregationOrder::FuseThenNormRope),
        ..tiny_released(Readout::FinalLayer, PositionInterface::Native3d)
    })
    .unwrap();
    assert!(
        e.contains("none of the authors' seven") && e.contains("Faster-WAM"),
        "{e}"
    );
    let e = load(ActionConfig {
        key_aggregation_order: Some(models::fusion::lite::KeyAggregationOrder::FuseThenNormRope),
        action_text_cross_attn: Some(true),
        ..tiny_released(Readout::LiteKvFusion, PositionInterface::Native3d)
    })
    .unwrap();
    assert!(
        e.contains("F→N+R") && e.contains("does not publish them") && e.contains("raw_keys"),
        "{e}"
    );
    // Lifted 3D needs several cameras, and three need the heads in sixes.
    for (layout, want) in [
        (CameraLayout::Center, "several cameras"),
        (CameraLayout::Robotwin, "not a multiple of 6"),
    ] {
        let e = load(ActionConfig {
            camera_layout: Some(layout),
            ..tiny_released(Readout::LiteKvFusion, PositionInterface::Lifted3d)
        })
        .unwrap();
        assert!(e.contains(want), "{layout:?}: {e}");
    }
    assert!(load(tiny_released(
        Readout::LiteKvFusion,
        PositionInterface::Retracted1d
    ))
    .is_none());
}

/// The released layout (docs/design.md §13) as it is: the fixture's Faster-WAM `.pt`, its action expert,
/// its logits and its `model_options`.
#[test]
fn the_released_checkpoint_loads_as_it_is() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/data/checkpoints/fasterwam");
    let pt = dir.join("faster_wam_tiny_f32.pt");
    let raw = checkpoint::Checkpoint::open(&pt).unwrap();
    assert_eq!(
        raw.metadata()
            .get("model_options.readout")
            .map(String::as_str),
        Some("lite_kv_fusion")
    );
    let (lshape, logits) = raw.tensor_any_shape("mot.lite_kv_fusion_logits").unwrap();
    assert_eq!(lshape, [2, 3, 2]);
    let shape = |n: &str| {
        raw.shape(&format!("mot.mixtures.action.{n}"))
            .unwrap()
            .to_vec()
    };
    let hub = KvShape::wan(3, [1, 2, 2], (2, 32), (0, 0)).unwrap();
    let cfg = ActionConfig {
        dim: shape("action_encoder.weight")[0],
        ffn_dim: shape("blocks.0.ffn.0.weight")[0],
        num_heads: 2,
        head_dim: 32,
        num_layers: 2,
        action_dim: shape("action_encoder.weight")[1],
        horizon: 8,
        freq_dim: shape("time_embedding.0.weight")[1],
        readout: None,
        position_interface: None,
        action_text_cross_attn: None,
        key_aggregation_order: None,
        ..tiny_action(Fusion::KvFusion, true)
    };
    let (h, payload) = random_kv(&hub, 3);
    let view = KvCacheView::new(&h, hub.layout(), KvValues::F32(&payload)).unwrap();
    let mut fused = Vec::new();
    for (file, precision, tol) in [
        ("faster_wam_tiny_f32.pt", Precision::F32, 1e-4),
        ("faster_wam_tiny_bf16.pt", Precision::Bf16, 2e-2),
    ] {
        let mut w = checkpoint::published::open_action_expert(&dir.join(file)).unwrap();
        let mut w = WithPrecision::new(&mut w, precision);
        let mut head = ActionHead::load(&mut w, cfg.clone(), hub, 1).unwrap();
        assert_eq!(
            head.options,
            models::fusion::lite::ModelOptions::default(),
            "{file}"
        );
        let (mut fk, mut fv) = (head.fused_k.clone(), head.fused_v.clone());
        head.dock.fuse(&view, &mut fk, &mut fv);
        // The file's logits through the reference: K_j = RoPE3D⁻¹(Σ softmax(z)·K̂_ℓ).
        let released = ActionConfig {
            readout: Some(Readout::LiteKvFusion),
            position_interface: Some(PositionInterface::Retracted1d),
            ..cfg.clone()
        };
        let (want, _) = reference_readout_of(&released, &f64s(&logits), &hub, &view, precision);
        let e = max_rel(&fk, &want);
        assert!(
            e <= tol,
            "{file}: fused K {e:e} from the reference of the file's logits"
        );
        let mut actions = vec![0.0; 8 * cfg.action_dim];
        let noise: Vec<f32> = (0..actions.len()).map(|i| (i as f32 * 0.1).sin()).collect();
        head.run(&view, &noise, &mut actions);
        assert!(actions.iter().all(|a| a.is_finite()), "{file}");
        fused.push(fk);
        // A table that contradicts the file is refused, naming both.
        let mut w = checkpoint::published::open_action_expert(&dir.join(file)).unwrap();
        let bad = ActionConfig {
            readout: Some(Readout::FinalLayer),
            ..cfg.clone()
        };
        let e = ActionHead::load(&mut w, bad, hub, 1)
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains("\"final_layer\" in the head's table") && e.contains("lite_kv_fusion"),
            "{e}"
        );
    }
    assert!(
        max_rel(&fused[1], &f64s(&fused[0])) <= 2e-2,
        "bf16 file vs f32 file"
    );
}
