//! The models' configuration as plain data: the `[hub.model]`, `[hub.vae]` and `[text_encoder]` tables and the
//! precision a process computes in. The pipeline's config (`wam-runtime`) reads these without
//! linking any of the math; the models build themselves from them.

pub mod umt5;
pub mod vae;
pub mod wan;

/// How a process holds its weights and multiplies (docs/design.md §11; `[hub] precision`,
/// `[heads.NAME] precision`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// Weights as bf16 (a BF16 file's values as they are, others rounded once while loading);
    /// products with bf16 operands and f32 sums; everything between products in f32.
    #[default]
    Bf16,
    /// Weights and products in f32.
    F32,
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Precision::Bf16 => "bf16",
            Precision::F32 => "f32",
        })
    }
}
