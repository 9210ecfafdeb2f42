//! The loaders' tensor names and shapes at `preset = "paper"` against the full published tensor
//! lists of Wan2.2-TI2V-5B (`tests/data/checkpoints/manifests/`: made from the public Wan2.2 code
//! on PyTorch's meta device; docs/design.md §12), in native and in diffusers names, without the 20 GB
//! of weights: the hub is loaded with one block (every block asks for the same names under its
//! own index), the VAE encoder whole, from a source that records each request.

use checkpoint::names::{
    dit_from_diffusers, dit_to_diffusers, vae_from_diffusers, vae_to_diffusers,
};
use checkpoint::{Init, WeightError, WeightSource};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// Records every (name, shape) asked for and answers zeros; with `published`, a published
/// tensor asked for in another shape is refused as a file would refuse it (loaders that accept
/// several layouts of one tensor then try the next).
#[derive(Default)]
struct Requests {
    published: Option<Manifest>,
    asked: Vec<(String, Vec<usize>)>,
}

impl WeightSource for Requests {
    fn tensor(&mut self, name: &str, shape: &[usize], _: Init) -> Result<Vec<f32>, WeightError> {
        if let Some(found) = self.published.as_ref().and_then(|m| m.get(name)) {
            if found != shape {
                return Err(WeightError::Shape {
                    name: name.into(),
                    source_desc: "the manifest".into(),
                    expected: shape.to_vec(),
                    found: found.clone(),
                });
            }
        }
        self.asked.push((name.to_string(), shape.to_vec()));
        Ok(vec![0.0; shape.iter().product()])
    }
    fn contains(&self, _: &str) -> bool {
        false
    }
    fn describe(&self) -> String {
        "requests".into()
    }
}

type Manifest = BTreeMap<String, Vec<usize>>;

fn manifest(name: &str) -> Manifest {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../tests/data/checkpoints/manifests")
        .join(name);
    let v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    v["tensors"]
        .as_object()
        .unwrap()
        .iter()
        .map(|(k, t)| {
            let shape = t["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d.as_u64().unwrap() as usize)
                .collect();
            (k.clone(), shape)
        })
        .collect()
}

fn params(m: &Manifest) -> u64 {
    m.values().map(|s| s.iter().product::<usize>() as u64).sum()
}

#[test]
fn the_hub_asks_for_exactly_the_published_dit_tensors_in_both_namings() {
    let native = manifest("wan2.2-ti2v-5b.dit.native.json");
    let diffusers = manifest("wan2.2-ti2v-5b.dit.diffusers.json");
    assert_eq!(params(&native), 4_999_787_712);
    assert_eq!(params(&diffusers), 4_999_787_712);
    let mut model = wam_runtime::config::preset_hub_model("paper").unwrap();
    let layers = model.num_layers;
    assert_eq!(layers, 30);
    model.num_layers = 1;
    let mut w = Requests::default();
    let _hub = models::wan::WanHub::load(&mut w, &model, [1, 14, 28], 128, 1).unwrap();
    // The requests of 30 blocks: block 0's under every index.
    let mut expected = Manifest::new();
    for (name, shape) in &w.asked {
        match name.strip_prefix("blocks.0.") {
            Some(rest) => {
                for i in 0..layers {
                    expected.insert(format!("blocks.{i}.{rest}"), shape.clone());
                }
            }
            None => {
                expected.insert(name.clone(), shape.clone());
            }
        }
    }
    // The proprio encoder is in no Wan2.2 file (it comes from Fast-WAM or a file of its own).
    assert_eq!(
        expected.remove("proprio_encoder.weight"),
        Some(vec![4096, 8])
    );
    assert_eq!(expected.remove("proprio_encoder.bias"), Some(vec![4096]));
    for (name, shape) in &expected {
        assert_eq!(
            native.get(name),
            Some(shape),
            "{name}: the hub asks for {shape:?}"
        );
    }
    let unused: Vec<&String> = native
        .keys()
        .filter(|n| !expected.contains_key(*n))
        .collect();
    assert_eq!(
        unused,
        ["head.head.bias", "head.head.weight", "head.modulation"],
        "published tensors the hub does not read"
    );
    // Diffusers names: the mapping takes the published native list onto the published
    // diffusers list, shapes equal, and back.
    let mapped: Manifest = native
        .iter()
        .map(|(n, s)| (dit_to_diffusers(n), s.clone()))
        .collect();
    assert_eq!(mapped, diffusers);
    for n in diffusers.keys() {
        let back = dit_from_diffusers(n);
        assert!(native.contains_key(&back), "{n} -> {back}");
    }
}

#[test]
fn the_vae_encoder_asks_for_exactly_the_published_encoder_tensors_in_both_namings() {
    let native = manifest("wan2.2-ti2v-5b.vae.native.json");
    let diffusers = manifest("wan2.2-ti2v-5b.vae.diffusers.json");
    assert_eq!(params(&native), 704_688_668);
    let cfg = models::vae::Config::wan22();
    let mut w = Requests {
        published: Some(native.clone()),
        asked: Vec::new(),
    };
    let _vae = models::vae::VaeEncoder::load(&mut w, &cfg, (32, 32), false, 1).unwrap();
    let asked: Manifest = w.asked.into_iter().collect();
    let mut encoder: Manifest = native
        .iter()
        .filter(|(n, _)| n.starts_with("encoder.") || n.starts_with("conv1."))
        .map(|(n, s)| (n.clone(), s.clone()))
        .collect();
    // One frame never reaches the temporal downsampling convolutions (Wan2.2 applies them from
    // the second frame on): the encoder asks for every other published encoder tensor.
    let time_conv: Vec<String> = encoder
        .keys()
        .filter(|n| n.contains(".time_conv."))
        .cloned()
        .collect();
    assert_eq!(time_conv.len(), 4, "{time_conv:?}");
    time_conv.iter().for_each(|n| {
        encoder.remove(n);
    });
    assert_eq!(
        asked, encoder,
        "the encoder's requests against the published encoder"
    );
    let resnets = cfg.num_res_blocks;
    let mapped: Manifest = native
        .iter()
        .filter(|(n, _)| !n.starts_with("decoder."))
        .map(|(n, s)| (vae_to_diffusers(n, resnets), s.clone()))
        .collect();
    let published: Manifest = diffusers
        .iter()
        .filter(|(n, _)| !n.starts_with("decoder."))
        .map(|(n, s)| (n.clone(), s.clone()))
        .collect();
    assert_eq!(mapped, published);
    for n in published.keys() {
        let back = vae_from_diffusers(n, resnets);
        assert!(native.contains_key(&back), "{n} -> {back}");
    }
}
