//! The paper-shape case that `wamctl bench head` and the `head_profile` example run: the `paper`
//! preset's head tables over a seeded KV cache of the paper's hub (L_v = 30, S_v = 98 on a
//! 1 × 7 × 14 grid, D'_v = 3072, 129 context rows), in f32 and the same values rounded to bf16.

use shm_types::{KvBuffer, KvCacheView, KvDtype, KvHeader, KvShape};

/// The preset's tables, the cache's shape, and the cache itself.
pub struct PaperCase {
    /// The `paper` preset (its `[heads.*]` tables are the heads of the case).
    pub table: toml::Table,
    pub kv: KvShape,
    /// Per dtype (f32, bf16) the header and the payload.
    caches: [(KvHeader, KvBuffer); 2],
}

impl PaperCase {
    /// Builds the case from the built-in preset (its data is part of the binary, so a failure
    /// here is a bug, not an input error).
    pub fn new() -> Self {
        let preset = wam_runtime::config::PRESETS
            .iter()
            .find(|(n, _)| *n == "paper")
            .expect("built-in paper preset")
            .1;
        let table: toml::Table = preset.parse().expect("the built-in paper preset parses");
        let model = wam_runtime::config::preset_hub_model("paper").expect("built-in preset");
        let kv = KvShape {
            num_layers: model.num_layers as u32,
            grid: [1, 7, 14],
            num_heads: model.num_heads as u32,
            head_dim: model.head_dim as u32,
            rope_split: shm_types::rope3d_split(model.head_dim as u32)
                .expect("the paper head_dim has a 3D RoPE split"),
            rope_theta: model.rope_theta,
            context_rows: 129,
            text_dim: model.text_dim as u32,
            raw_keys: false,
        };
        let mut rng = checkpoint::Seeded::new(1).rng("kv");
        let payload: Vec<f32> = (0..kv.layout().total_len())
            .map(|_| rng.next_normal() as f32 * 0.5)
            .collect();
        let caches = KvDtype::ALL.map(|dtype| {
            let mut header = KvHeader::default();
            header.write_shape(&kv, dtype);
            (header, KvBuffer::from_f32(dtype, &payload))
        });
        Self { table, kv, caches }
    }

    /// `[heads.NAME]` of the preset.
    pub fn head_table(&self, name: &str) -> toml::Value {
        self.table["heads"][name].clone()
    }

    /// The cache in `dtype` as a docked head sees it.
    pub fn view(&self, dtype: KvDtype) -> KvCacheView<'_> {
        let (header, payload) = &self.caches[dtype as usize];
        KvCacheView::new(header, self.kv.layout(), payload.values())
            .expect("the payload is sized from the layout")
    }
}

impl Default for PaperCase {
    fn default() -> Self {
        Self::new()
    }
}
