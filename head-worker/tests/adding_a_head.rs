//! The README's walk-through "Adding a docked head", followed as a newcomer would: one file (this
//! one: a config struct with `head_table!`, the head, `from_entry` through the one construction
//! path), one registry entry (here appended to `REGISTRY` in a table of the test's own, as
//! `src/registry.rs` would hold it) and one config table. The head then builds from its table,
//! with weights opened at its precision, refuses bad tables naming the key, and computes.

use head_worker::construct::{at_least_one, construct};
use head_worker::head::{DockedHead, HeadBuildError, HeadError, HeadLoadError, HeadOutcome};
use head_worker::registry::{build_head_in, check_head_in, Kind, REGISTRY};
use serde::Deserialize;
use shm_types::{KvCacheView, KvDtype, KvHeader, KvShape, KvValues, OutputStatus};
use std::path::{Path, PathBuf};
use wam_runtime::config::HeadEntry;

// ---- 1. One file: `head-worker/src/heads/mean.rs` ----

/// `[heads.NAME]` of a `mean` head.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeanConfig {
    /// Which hub layer's V it averages.
    pub layer: usize,
    #[serde(default)]
    pub weights: Option<PathBuf>,
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub threads: Option<usize>,
}

impl MeanConfig {
    fn check_table(&self, kv: &KvShape) -> Result<(), String> {
        at_least_one(&[("layer + 1", self.layer + 1)])?;
        if self.layer >= kv.num_layers as usize {
            return Err(format!(
                "layer = {}: the hub has {} layers",
                self.layer, kv.num_layers
            ));
        }
        Ok(())
    }
}

head_worker::head_table!(MeanConfig);

/// `mean.scale [1]` times the mean of one layer's V.
pub struct MeanHead {
    kv: KvShape,
    layer: usize,
    scale: f32,
}

impl MeanHead {
    pub fn from_entry(entry: &HeadEntry, kv: KvShape) -> Result<Self, HeadBuildError> {
        construct(entry, kv, |w, cfg: MeanConfig, kv, _threads| {
            let scale = w.tensor("mean.scale", &[1], checkpoint::Init::Const(1.0))?[0];
            if !scale.is_finite() {
                return Err(HeadLoadError::Table(format!("mean.scale = {scale}")));
            }
            Ok(Self {
                kv,
                layer: cfg.layer,
                scale,
            })
        })
    }
}

impl DockedHead for MeanHead {
    fn kind(&self) -> &'static str {
        "mean"
    }
    fn expected_kv(&self) -> &KvShape {
        &self.kv
    }
    fn output_shape(&self) -> &[u32] {
        &[1]
    }
    fn forward(&mut self, kv: &KvCacheView<'_>, out: &mut [f32]) -> Result<HeadOutcome, HeadError> {
        let v = kv.v(self.layer);
        out[0] = self.scale * (v.iter().map(f64::from).sum::<f64>() / v.len() as f64) as f32;
        Ok(HeadOutcome {
            status: OutputStatus::Ok,
            kv_bytes_read: v.bytes() as u64,
        })
    }
}

// ---- 2. One registry entry ----

fn registry() -> Vec<Kind> {
    let mut kinds = REGISTRY.to_vec();
    kinds.push(Kind {
        name: "mean",
        build: |e, kv| Ok(Box::new(MeanHead::from_entry(e, kv)?)),
        check: |e, kv| head_worker::construct::parse::<MeanConfig>(e, &kv).map(drop),
    });
    kinds
}

// ---- 3. One config table ----

fn pipeline(dir: &Path, table: &str) -> wam_runtime::PipelineConfig {
    let text = format!(
        "[hub]\nsource = \"model\"\npreset = \"tiny\"\ntext_len = 2\n[frames]\nlatent_size = [1, 4, 4]\n[heads.m]\nkind = \"mean\"\n{table}"
    );
    let path = dir.join("pipeline.toml");
    std::fs::write(&path, text).unwrap();
    wam_runtime::PipelineConfig::load(&path).unwrap()
}

#[test]
fn a_head_added_as_the_readme_says_builds_checks_and_computes() {
    let dir = std::env::temp_dir().join(format!("adding-a-head-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let kinds = registry();
    // Its weights file, relative to the pipeline file as every head's `weights`.
    checkpoint::weights::save_safetensors(
        &dir.join("mean.safetensors"),
        &[("mean.scale".into(), vec![1], vec![2.0])],
        false,
        None,
    )
    .unwrap();
    let cfg = pipeline(
        &dir,
        "layer = 1\nweights = \"mean.safetensors\"\nprecision = \"f32\"\n",
    );
    let entry = cfg.head("m").unwrap();
    let kv = cfg.head_expected_kv_shape(entry).unwrap();
    check_head_in(&kinds, entry, kv).unwrap();
    let mut head = build_head_in(&kinds, entry, kv).unwrap();
    assert_eq!(head.kind(), "mean");

    let mut h = KvHeader::default();
    h.write_shape(&kv, KvDtype::F32);
    let layout = kv.layout();
    let payload: Vec<f32> = (0..layout.total_len()).map(|i| (i % 7) as f32).collect();
    let view = KvCacheView::new(&h, layout, KvValues::F32(&payload)).unwrap();
    let mut out = [0.0f32];
    head.forward(&view, &mut out).unwrap();
    let v = view.v(1);
    let want = 2.0 * v.iter().map(f64::from).sum::<f64>() / v.len() as f64;
    assert!(
        (f64::from(out[0]) - want).abs() < 1e-5,
        "{} vs {want}",
        out[0]
    );

    // Its table is checked like every head's: unknown keys and bad values name the key.
    let bad = pipeline(&dir, "layer = 9\n");
    let e = check_head_in(&kinds, bad.head("m").unwrap(), kv)
        .unwrap_err()
        .to_string();
    assert!(e.contains("heads.m") && e.contains("layer = 9"), "{e}");
    let typo = pipeline(&dir, "layer = 0\nlayr = 1\n");
    let e = check_head_in(&kinds, typo.head("m").unwrap(), kv)
        .unwrap_err()
        .to_string();
    assert!(e.contains("layr"), "{e}");
    // The shipped registry does not know it (the entry is what adds it).
    let e = head_worker::registry::check_head(entry, kv)
        .unwrap_err()
        .to_string();
    assert!(e.contains("unknown kind \"mean\""), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}
