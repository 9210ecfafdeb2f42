//! `head-worker once`: one KV file in, the head's output file out, without shared memory
//! (docs/design.md §8): the parity checks against the authors' code run through it.

use anyhow::{anyhow, Result};
use std::path::PathBuf;

/// The arguments of `head-worker once`.
#[derive(clap::Args, Debug)]
pub struct OnceArgs {
    #[arg(long)]
    config: PathBuf,
    #[arg(long)]
    head: String,
    #[arg(long)]
    weights: Option<PathBuf>,
    #[arg(long)]
    kv: PathBuf,
    #[arg(long)]
    noise: Option<PathBuf>,
    /// The head's `seed` (its noise without `--noise`: with `noise = "torch"`, the
    /// authors' `torch.randn` from this seed).
    #[arg(long)]
    seed: Option<u64>,
    #[arg(long)]
    output: PathBuf,
}

/// `head-worker once`: one KV file in, the head's output file out (docs/design.md §8).
pub fn run(args: &OnceArgs) -> Result<()> {
    let OnceArgs {
        config,
        head: name,
        weights,
        kv,
        noise,
        seed,
        output,
    } = args;
    let (config, kv, output) = (config.as_path(), kv.as_path(), output.as_path());
    let (noise, seed, weights) = (noise.as_deref(), *seed, weights.clone());
    use crate::heads::action::{from_entry, ActionHead};
    use checkpoint::weights::save_safetensors;
    use checkpoint::Checkpoint;
    use checkpoint::WeightSource;
    use shm_types::{KvBuffer, KvCacheView, KvDtype, KvLayout, KvPart};
    let cfg = wam_runtime::PipelineConfig::load(config)?;
    let mut entry = cfg
        .head(name)
        .ok_or_else(|| anyhow!("{} has no [heads.{name}] table", config.display()))?
        .clone();
    if let Some(w) = weights {
        let abs =
            std::fs::canonicalize(&w).map_err(|e| anyhow!("--weights {}: {e}", w.display()))?;
        entry.table.insert(
            "weights".into(),
            toml::Value::String(abs.display().to_string()),
        );
    }
    if let Some(seed) = seed {
        let seed =
            i64::try_from(seed).map_err(|_| anyhow!("--seed {seed}: at most {}", i64::MAX))?;
        entry
            .table
            .insert("seed".into(), toml::Value::Integer(seed));
    }
    let mut file = Checkpoint::open(kv)?;
    let (kshape, k) = file.tensor_any_shape("k")?;
    let (vshape, v) = file.tensor_any_shape("v")?;
    let (cshape, context) = file.tensor_any_shape("context")?;
    if kshape.len() != 3 || vshape != kshape || cshape.len() != 2 {
        return Err(anyhow!("{}: k, v must be [L_v, S_v, D'_v] and context [rows, text_dim]; found {kshape:?}, {vshape:?}, {cshape:?}", kv.display()));
    }
    let grid_text = file
        .metadata()
        .get("grid")
        .ok_or_else(|| anyhow!("{}: no `grid = \"f,h,w\"` metadata", kv.display()))?;
    let grid: Vec<u32> = grid_text
        .split(',')
        .map(|x| x.trim().parse::<u32>())
        .collect::<Result<_, _>>()
        .map_err(|e| anyhow!("{}: bad grid metadata {grid_text:?}: {e}", kv.display()))?;
    if grid.len() != 3 {
        return Err(anyhow!(
            "{}: grid metadata {grid_text:?} has {} values, not the three of \"f,h,w\"",
            kv.display(),
            grid.len()
        ));
    }
    let mut shape = cfg.head_expected_kv_shape(&entry)?;
    shape.num_layers = kshape[0] as u32;
    shape.grid = [grid[0], grid[1], grid[2]];
    shape.context_rows = cshape[0] as u32;
    shape.text_dim = cshape[1] as u32;
    // `raw_k [L_v, S_v, D'_v]`: the keys before their norm and RoPE (a hub with raw keys).
    let raw = match file.shape("raw_k") {
        None => None,
        Some(rs) if rs == &kshape[..] => Some(rs.to_vec()),
        Some(rs) => {
            return Err(anyhow!(
                "{}: raw_k is {rs:?}, k is {kshape:?}: they must match",
                kv.display()
            ))
        }
    };
    shape.raw_keys = raw.is_some();
    if shape.num_tokens() as usize != kshape[1] || shape.kv_dim() as usize != kshape[2] {
        return Err(anyhow!(
            "{}: k is {kshape:?}, but grid {grid:?} and the hub's {} x {} heads imply [_, {}, {}]",
            kv.display(),
            shape.num_heads,
            shape.head_dim,
            shape.num_tokens(),
            shape.kv_dim()
        ));
    }
    // The cache in the file's own dtype: BF16 tensors (`hub-worker once` of a bf16 pipeline)
    // are read bit for bit, so that the head runs its bf16 read path; anything else as f32.
    let names = ["k", "v", "context"];
    let dtype = if names.iter().all(|n| file.is_bf16(n)) && (raw.is_none() || file.is_bf16("raw_k"))
    {
        KvDtype::Bf16
    } else {
        KvDtype::F32
    };
    let layout = shape.layout();
    let mut payload = KvBuffer::zeros(dtype, layout.total_len());
    // The file's [L_v, S_v, D'_v] tensors into the payload's layer-interleaved layout.
    fn assemble<T: Copy>(
        layout: &KvLayout,
        (k, v, context): (&[T], &[T], &[T]),
        raw_k: Option<&[T]>,
        out: &mut [T],
    ) {
        let sec = layout.section_len();
        for l in 0..layout.num_layers {
            out[layout.section(l, KvPart::K)].copy_from_slice(&k[l * sec..(l + 1) * sec]);
            out[layout.section(l, KvPart::V)].copy_from_slice(&v[l * sec..(l + 1) * sec]);
            if let Some(raw) = raw_k {
                out[layout.raw_k(l)].copy_from_slice(&raw[l * sec..(l + 1) * sec]);
            }
        }
        out[layout.context()].copy_from_slice(context);
    }
    match &mut payload {
        KvBuffer::F32(p) => {
            let raw_k = match &raw {
                Some(rs) => Some(file.tensor("raw_k", rs, checkpoint::Init::Const(0.0))?),
                None => None,
            };
            assemble(&layout, (&k, &v, &context), raw_k.as_deref(), p)
        }
        KvBuffer::Bf16(p) => {
            let mut bits = |name: &str, shape: &[usize]| {
                file.tensor_bf16(name, shape, checkpoint::Init::Const(0.0))
            };
            let (k, v) = (bits("k", &kshape)?, bits("v", &vshape)?);
            let context = bits("context", &cshape)?;
            let raw_k = match &raw {
                Some(rs) => Some(bits("raw_k", rs)?),
                None => None,
            };
            assemble(&layout, (&k, &v, &context), raw_k.as_deref(), p);
        }
    }
    let mut header = shm_types::KvHeader::default();
    header.write_shape(&shape, dtype);
    // The file is a model's cache (`hub-worker once`), not the synthetic pattern.
    header.kv_source = 1;
    let view = KvCacheView::new(&header, layout, payload.values())
        .ok_or_else(|| anyhow!("KV payload does not match its layout"))?;
    tracing::info!("{}: a {dtype} cache", kv.display());
    // The noise `[H, action_dim]` of the sampling heads: `--noise`, else the head's own seed for
    // frame 0.
    let noise_for = |hz: usize, a: usize, seeded: &dyn Fn(&mut [f32])| -> Result<Vec<f32>> {
        let mut x0 = vec![0.0f32; hz * a];
        match noise {
            Some(p) => {
                let (ns, n) = Checkpoint::open(p)?.tensor_any_shape("noise")?;
                if ns != [hz, a] {
                    return Err(anyhow!(
                        "{}: `noise` is {ns:?}, the head needs [{hz}, {a}]",
                        p.display()
                    ));
                }
                x0 = n;
            }
            None => seeded(&mut x0),
        }
        Ok(x0)
    };
    type Tensors = Vec<(String, Vec<usize>, Vec<f32>)>;
    let tensors: Tensors = match entry.kind.as_str() {
        "action" => {
            let mut head: ActionHead = from_entry(&entry, shape)?;
            let (hz, a) = (head.cfg.horizon, head.cfg.action_dim);
            let x0 = noise_for(hz, a, &|x| head.noise(0, x))?;
            let mut actions = vec![0.0f32; hz * a];
            head.run(&view, &x0, &mut actions);
            let (la, s, da) = (head.cfg.num_layers, layout.num_tokens, head.dock.width());
            let mut t: Tensors = vec![
                ("fused_k".into(), vec![la, s, da], head.fused_k.clone()),
                ("fused_v".into(), vec![la, s, da], head.fused_v.clone()),
            ];
            // With statistics: the chunk in dataset units too.
            if let Some(stats) = &head.stats {
                let mut units = vec![0.0f32; actions.len()];
                stats.denormalize(&actions, &mut units);
                t.push(("actions_denormalized".into(), vec![hz, a], units));
            }
            t.push(("actions".into(), vec![hz, a], actions));
            t
        }
        "mot" => {
            let mut head = crate::heads::mot::from_entry(&entry, shape)?;
            let (hz, a) = (head.cfg.horizon, head.cfg.action_dim);
            let x0 = noise_for(hz, a, &|x| head.noise(0, x))?;
            let mut actions = vec![0.0f32; hz * a];
            head.run(&view, &x0, &mut actions);
            vec![("actions".into(), vec![hz, a], actions)]
        }
        kind => {
            if let Some(p) = noise {
                return Err(anyhow!(
                    "--noise {}: heads.{name} is a {kind:?} head, which draws no noise",
                    p.display()
                ));
            }
            let mut head = crate::registry::build_head(&entry, shape)?;
            let mut out = vec![0.0f32; head.output_len()];
            head.forward(&view, &mut out)
                .map_err(|e| anyhow!("heads.{name}: {e}"))?;
            let dims = head.output_shape().iter().map(|&d| d as usize).collect();
            let tensor = match kind {
                "affordance" => "heatmap",
                "progress" => "progress",
                "checksum" => "check",
                _ => "output",
            };
            vec![(tensor.into(), dims, out)]
        }
    };
    save_safetensors(output, &tensors, false, None)?;
    let written: Vec<String> = tensors
        .iter()
        .map(|(n, s, _)| format!("{n} {s:?}"))
        .collect();
    tracing::info!("wrote {} ({})", output.display(), written.join(", "));
    Ok(())
}
