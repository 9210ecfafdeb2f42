//! Tensor namings of the published checkpoints (docs/design.md §12): Wan2.2's native names, which every
//! loader here asks for, and the Diffusers release's (`WanTransformer3DModel`,
//! `AutoencoderKLWan`), mapped onto them name by name. The mappings run both ways so that a test
//! can check them against the full published tensor lists.

/// Which naming a set of tensor names uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Naming {
    /// Wan2.2's own (`blocks.N.self_attn.q.weight`, `encoder.downsamples...`).
    Native,
    /// Diffusers' (`blocks.N.attn1.to_q.weight`, `encoder.down_blocks...`).
    Diffusers,
}

impl Naming {
    pub fn name(self) -> &'static str {
        match self {
            Naming::Native => "native Wan2.2",
            Naming::Diffusers => "diffusers",
        }
    }
}

/// Detecting a checkpoint's naming ([`dit_naming`], [`vae_naming`]) failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NameError {
    /// The tensors of one checkpoint (`model`: `DiT` or `VAE`) use both namings; `native` and
    /// `diffusers` are the first name of each.
    #[error("the {model} tensors mix native Wan2.2 names ({native:?}) and diffusers names ({diffusers:?}); give one checkpoint in one naming")]
    Mixed {
        model: &'static str,
        native: String,
        diffusers: String,
    },
}

fn dit_marker(name: &str) -> Option<Naming> {
    const DIFFUSERS: [&str; 6] = [
        ".condition_embedder.",
        ".attn1.",
        ".attn2.",
        ".scale_shift_table",
        ".proj_out.",
        ".ffn.net.",
    ];
    const NATIVE: [&str; 8] = [
        ".self_attn.",
        ".cross_attn.",
        ".time_embedding.",
        ".text_embedding.",
        ".time_projection.",
        ".modulation",
        ".head.head.",
        ".norm3.",
    ];
    let dotted = format!(".{name}");
    if DIFFUSERS.iter().any(|m| dotted.contains(m)) {
        Some(Naming::Diffusers)
    } else if NATIVE.iter().any(|m| dotted.contains(m)) {
        Some(Naming::Native)
    } else {
        None
    }
}

fn vae_marker(name: &str) -> Option<Naming> {
    if name.starts_with("encoder.down_blocks.")
        || name.starts_with("encoder.mid_block.")
        || name.starts_with("encoder.conv_in.")
        || name.starts_with("quant_conv.")
    {
        Some(Naming::Diffusers)
    } else if name.starts_with("encoder.downsamples.")
        || name.starts_with("encoder.middle.")
        || name.starts_with("encoder.conv1.")
        || name.starts_with("conv1.")
    {
        Some(Naming::Native)
    } else {
        None
    }
}

fn detect<'a>(
    names: impl IntoIterator<Item = &'a str>,
    marker: fn(&str) -> Option<Naming>,
    model: &'static str,
) -> Result<Option<Naming>, NameError> {
    let (mut native, mut diffusers) = (None, None);
    for n in names {
        match marker(n) {
            Some(Naming::Native) => native = native.or(Some(n)),
            Some(Naming::Diffusers) => diffusers = diffusers.or(Some(n)),
            None => {}
        }
    }
    match (native, diffusers) {
        (Some(native), Some(diffusers)) => Err(NameError::Mixed {
            model,
            native: native.to_string(),
            diffusers: diffusers.to_string(),
        }),
        (Some(_), None) => Ok(Some(Naming::Native)),
        (None, Some(_)) => Ok(Some(Naming::Diffusers)),
        (None, None) => Ok(None),
    }
}

/// The naming of a DiT checkpoint's names (`None`: no name tells, e.g. only `proprio_encoder.*`);
/// an error when both appear.
pub fn dit_naming<'a>(
    names: impl IntoIterator<Item = &'a str>,
) -> Result<Option<Naming>, NameError> {
    detect(names, dit_marker, "DiT")
}

/// The naming of a VAE checkpoint's names; an error when both appear.
pub fn vae_naming<'a>(
    names: impl IntoIterator<Item = &'a str>,
) -> Result<Option<Naming>, NameError> {
    detect(names, vae_marker, "VAE")
}

/// Native → diffusers pieces of the DiT, in docs/design.md §12's order (applied to dotted segments).
const DIT_PAIRS: [(&str, &str); 18] = [
    (
        "time_embedding.0.",
        "condition_embedder.time_embedder.linear_1.",
    ),
    (
        "time_embedding.2.",
        "condition_embedder.time_embedder.linear_2.",
    ),
    (
        "text_embedding.0.",
        "condition_embedder.text_embedder.linear_1.",
    ),
    (
        "text_embedding.2.",
        "condition_embedder.text_embedder.linear_2.",
    ),
    ("time_projection.1.", "condition_embedder.time_proj."),
    ("head.head.", "proj_out."),
    (".ffn.0.", ".ffn.net.0.proj."),
    (".ffn.2.", ".ffn.net.2."),
    (".norm3.", ".norm2."),
    (".self_attn.q.", ".attn1.to_q."),
    (".self_attn.k.", ".attn1.to_k."),
    (".self_attn.v.", ".attn1.to_v."),
    (".self_attn.o.", ".attn1.to_out.0."),
    (".self_attn.", ".attn1."),
    (".cross_attn.q.", ".attn2.to_q."),
    (".cross_attn.k.", ".attn2.to_k."),
    (".cross_attn.v.", ".attn2.to_v."),
    (".cross_attn.o.", ".attn2.to_out.0."),
];

fn replace_first(name: &str, pairs: &[(&str, &str)], forward: bool) -> String {
    // Names are compared with a leading dot so that a piece matches whole segments only.
    let dotted = format!(".{name}");
    for &(a, b) in pairs {
        let (from, to) = if forward { (a, b) } else { (b, a) };
        let from = if from.starts_with('.') {
            from.to_string()
        } else {
            format!(".{from}")
        };
        let to = if to.starts_with('.') {
            to.to_string()
        } else {
            format!(".{to}")
        };
        if let Some(i) = dotted.find(&from) {
            let out = format!("{}{}{}", &dotted[..i], to, &dotted[i + from.len()..]);
            return out[1..].to_string();
        }
    }
    name.to_string()
}

/// A DiT tensor's diffusers name from its native one.
pub fn dit_to_diffusers(native: &str) -> String {
    match native {
        "head.modulation" => return "scale_shift_table".into(),
        n if n.ends_with(".modulation") => {
            return format!("{}.scale_shift_table", &n[..n.len() - ".modulation".len()])
        }
        _ => {}
    }
    let n = replace_first(native, &DIT_PAIRS, true);
    // cross_attn's norms map with the attention itself.
    n.replace(".cross_attn.", ".attn2.")
}

/// A DiT tensor's native name from its diffusers one (names no mapping covers are kept).
pub fn dit_from_diffusers(diffusers: &str) -> String {
    match diffusers {
        "scale_shift_table" => return "head.modulation".into(),
        n if n.ends_with(".scale_shift_table") => {
            return format!("{}.modulation", &n[..n.len() - ".scale_shift_table".len()])
        }
        _ => {}
    }
    let n = replace_first(diffusers, &DIT_PAIRS, false);
    n.replace(".attn2.", ".cross_attn.")
}

/// The VAE's top-level pieces, native → diffusers.
const VAE_TOP: [(&str, &str); 5] = [
    ("encoder.conv1.", "encoder.conv_in."),
    ("encoder.head.0.", "encoder.norm_out."),
    ("encoder.head.2.", "encoder.conv_out."),
    ("conv1.", "quant_conv."),
    ("conv2.", "post_quant_conv."),
];

/// A resnet's pieces, native `residual.*` → diffusers.
const RESNET_PAIRS: [(&str, &str); 5] = [
    ("residual.0.", "norm1."),
    ("residual.2.", "conv1."),
    ("residual.3.", "norm2."),
    ("residual.6.", "conv2."),
    ("shortcut.", "conv_shortcut."),
];

fn map_piece(rest: &str, pairs: &[(&str, &str)], forward: bool) -> Option<String> {
    pairs.iter().find_map(|&(a, b)| {
        let (from, to) = if forward { (a, b) } else { (b, a) };
        rest.strip_prefix(from).map(|r| format!("{to}{r}"))
    })
}

/// Splits `"<i>.<rest>"`.
fn index_and_rest(s: &str) -> Option<(usize, &str)> {
    let (i, rest) = s.split_once('.')?;
    Some((i.parse().ok()?, rest))
}

/// A VAE tensor's diffusers name from its native one; `resnets` is the number of residual
/// blocks per down block (2 in Wan2.2), after which a block's entry is its downsampler.
/// Decoder names and names no mapping covers come back unchanged.
pub fn vae_to_diffusers(native: &str, resnets: usize) -> String {
    if let Some(n) = map_piece(native, &VAE_TOP, true) {
        return n;
    }
    if let Some(rest) = native.strip_prefix("encoder.middle.") {
        if let Some((i, r)) = index_and_rest(rest) {
            match i {
                1 => return format!("encoder.mid_block.attentions.0.{r}"),
                0 | 2 => {
                    if let Some(r) = map_piece(r, &RESNET_PAIRS, true) {
                        return format!("encoder.mid_block.resnets.{}.{r}", i / 2);
                    }
                }
                _ => {}
            }
        }
    }
    if let Some(rest) = native.strip_prefix("encoder.downsamples.") {
        if let Some((i, r)) = index_and_rest(rest) {
            if let Some((j, r)) = r.strip_prefix("downsamples.").and_then(index_and_rest) {
                if j == resnets {
                    return format!("encoder.down_blocks.{i}.downsampler.{r}");
                }
                if let Some(r) = map_piece(r, &RESNET_PAIRS, true) {
                    return format!("encoder.down_blocks.{i}.resnets.{j}.{r}");
                }
            }
        }
    }
    native.to_string()
}

/// A VAE tensor's native name from its diffusers one ([`vae_to_diffusers`] undone).
pub fn vae_from_diffusers(diffusers: &str, resnets: usize) -> String {
    if let Some(n) = map_piece(diffusers, &VAE_TOP, false) {
        return n;
    }
    if let Some(r) = diffusers.strip_prefix("encoder.mid_block.attentions.0.") {
        return format!("encoder.middle.1.{r}");
    }
    if let Some((i, r)) = diffusers
        .strip_prefix("encoder.mid_block.resnets.")
        .and_then(index_and_rest)
    {
        if let (true, Some(r)) = (i < 2, map_piece(r, &RESNET_PAIRS, false)) {
            return format!("encoder.middle.{}.{r}", 2 * i);
        }
    }
    if let Some((i, r)) = diffusers
        .strip_prefix("encoder.down_blocks.")
        .and_then(index_and_rest)
    {
        if let Some(r) = r.strip_prefix("downsampler.") {
            return format!("encoder.downsamples.{i}.downsamples.{resnets}.{r}");
        }
        if let Some((j, r)) = r.strip_prefix("resnets.").and_then(index_and_rest) {
            if let Some(r) = map_piece(r, &RESNET_PAIRS, false) {
                return format!("encoder.downsamples.{i}.downsamples.{j}.{r}");
            }
        }
    }
    diffusers.to_string()
}

/// The residual blocks per down block of a diffusers VAE's names (the highest
/// `resnets.<j>` + 1; Wan2.2's 2 when none is named).
pub fn vae_resnets_per_block<'a>(names: impl IntoIterator<Item = &'a str>) -> usize {
    names
        .into_iter()
        .filter_map(|n| {
            let r = n.strip_prefix("encoder.down_blocks.")?;
            let (_, r) = index_and_rest(r)?;
            let (j, _) = index_and_rest(r.strip_prefix("resnets.")?)?;
            Some(j + 1)
        })
        .max()
        .unwrap_or(2)
}

/// A UMT5 encoder tensor's Wan-native name (`wan/modules/t5.py`: `token_embedding`,
/// `blocks.N.{norm1, attn.{q,k,v,o}, pos_embedding.embedding, norm2, ffn.{gate.0, fc1, fc2}}`,
/// `norm`) from its transformers name (`UMT5EncoderModel`). `wi_0` is the GELU branch (Wan's
/// `gate.0`), `wi_1` the linear one (`fc1`). `encoder.embed_tokens.weight` is transformers'
/// tied copy of `shared.weight`: `None` (dropped) where the file has `shared.weight`, else the
/// embedding. Other names come back as they are.
pub fn umt5_from_transformers(name: &str, has_shared: bool) -> Option<String> {
    match name {
        "shared.weight" => return Some("token_embedding.weight".into()),
        "encoder.embed_tokens.weight" => {
            return (!has_shared).then(|| "token_embedding.weight".into())
        }
        "encoder.final_layer_norm.weight" => return Some("norm.weight".into()),
        _ => {}
    }
    let Some(rest) = name.strip_prefix("encoder.block.") else {
        return Some(name.to_string());
    };
    let Some((n, rest)) = rest.split_once('.') else {
        return Some(name.to_string());
    };
    let native = match rest {
        "layer.0.layer_norm.weight" => "norm1.weight",
        "layer.0.SelfAttention.q.weight" => "attn.q.weight",
        "layer.0.SelfAttention.k.weight" => "attn.k.weight",
        "layer.0.SelfAttention.v.weight" => "attn.v.weight",
        "layer.0.SelfAttention.o.weight" => "attn.o.weight",
        "layer.0.SelfAttention.relative_attention_bias.weight" => "pos_embedding.embedding.weight",
        "layer.1.layer_norm.weight" => "norm2.weight",
        "layer.1.DenseReluDense.wi_0.weight" => "ffn.gate.0.weight",
        "layer.1.DenseReluDense.wi_1.weight" => "ffn.fc1.weight",
        "layer.1.DenseReluDense.wo.weight" => "ffn.fc2.weight",
        _ => return Some(name.to_string()),
    };
    Some(format!("blocks.{n}.{native}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dit_names_map_both_ways() {
        for (n, d) in [
            ("blocks.3.self_attn.q.weight", "blocks.3.attn1.to_q.weight"),
            ("blocks.3.self_attn.o.bias", "blocks.3.attn1.to_out.0.bias"),
            (
                "blocks.3.self_attn.norm_k.weight",
                "blocks.3.attn1.norm_k.weight",
            ),
            (
                "blocks.0.cross_attn.norm_q.weight",
                "blocks.0.attn2.norm_q.weight",
            ),
            ("blocks.0.cross_attn.v.weight", "blocks.0.attn2.to_v.weight"),
            ("blocks.1.ffn.0.weight", "blocks.1.ffn.net.0.proj.weight"),
            ("blocks.1.ffn.2.bias", "blocks.1.ffn.net.2.bias"),
            ("blocks.1.norm3.weight", "blocks.1.norm2.weight"),
            ("blocks.1.modulation", "blocks.1.scale_shift_table"),
            ("head.modulation", "scale_shift_table"),
            ("head.head.weight", "proj_out.weight"),
            (
                "time_embedding.0.weight",
                "condition_embedder.time_embedder.linear_1.weight",
            ),
            (
                "text_embedding.2.bias",
                "condition_embedder.text_embedder.linear_2.bias",
            ),
            (
                "time_projection.1.weight",
                "condition_embedder.time_proj.weight",
            ),
            ("patch_embedding.weight", "patch_embedding.weight"),
            ("proprio_encoder.weight", "proprio_encoder.weight"),
        ] {
            assert_eq!(dit_to_diffusers(n), d);
            assert_eq!(dit_from_diffusers(d), n);
        }
        assert_eq!(
            dit_naming(["blocks.0.attn1.to_q.weight"]),
            Ok(Some(Naming::Diffusers))
        );
        assert_eq!(
            dit_naming(["head.head.bias", "patch_embedding.weight"]),
            Ok(Some(Naming::Native))
        );
        assert_eq!(dit_naming(["proprio_encoder.weight"]), Ok(None));
        let e =
            dit_naming(["blocks.0.attn1.to_q.weight", "blocks.0.self_attn.q.weight"]).unwrap_err();
        assert_eq!(
            e,
            NameError::Mixed {
                model: "DiT",
                native: "blocks.0.self_attn.q.weight".into(),
                diffusers: "blocks.0.attn1.to_q.weight".into(),
            }
        );
        let e = e.to_string();
        assert!(
            e.contains("blocks.0.attn1.to_q.weight") && e.contains("blocks.0.self_attn.q.weight"),
            "{e}"
        );
    }

    #[test]
    fn vae_names_map_both_ways() {
        for (n, d) in [
            ("encoder.conv1.weight", "encoder.conv_in.weight"),
            ("conv1.bias", "quant_conv.bias"),
            ("conv2.weight", "post_quant_conv.weight"),
            ("encoder.head.0.gamma", "encoder.norm_out.gamma"),
            ("encoder.head.2.bias", "encoder.conv_out.bias"),
            (
                "encoder.middle.0.residual.0.gamma",
                "encoder.mid_block.resnets.0.norm1.gamma",
            ),
            (
                "encoder.middle.2.residual.6.weight",
                "encoder.mid_block.resnets.1.conv2.weight",
            ),
            (
                "encoder.middle.1.to_qkv.weight",
                "encoder.mid_block.attentions.0.to_qkv.weight",
            ),
            (
                "encoder.downsamples.1.downsamples.0.shortcut.bias",
                "encoder.down_blocks.1.resnets.0.conv_shortcut.bias",
            ),
            (
                "encoder.downsamples.1.downsamples.1.residual.3.gamma",
                "encoder.down_blocks.1.resnets.1.norm2.gamma",
            ),
            (
                "encoder.downsamples.2.downsamples.2.time_conv.weight",
                "encoder.down_blocks.2.downsampler.time_conv.weight",
            ),
            (
                "encoder.downsamples.0.downsamples.2.resample.1.bias",
                "encoder.down_blocks.0.downsampler.resample.1.bias",
            ),
        ] {
            assert_eq!(vae_to_diffusers(n, 2), d);
            assert_eq!(vae_from_diffusers(d, 2), n);
        }
        assert_eq!(
            vae_resnets_per_block(["encoder.down_blocks.3.resnets.1.conv1.weight"]),
            2
        );
    }
}
