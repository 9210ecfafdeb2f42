//! `head-worker once`: one KV file in, the head's output file out, without shared memory
//! (docs/design.md §8): the parity checks against the authors' code run through it.

use crate::heads::action::{from_entry, ActionHead};
use anyhow::{anyhow, Result};
use checkpoint::weights::save_safetensors;
use checkpoint::{Checkpoint, Init, WeightSource};
use shm_types::{KvBuffer, KvCacheView, KvDtype, KvHeader, KvLayout, KvPart, KvShape};
use std::path::{Path, PathBuf};
use wam_runtime::config::{HeadEntry, PipelineConfig};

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
    let cfg = PipelineConfig::load(&args.config)?;
    let entry = head_entry(args, &cfg)?;
    let cache = KvFile::read(&args.kv, cfg.head_expected_kv_shape(&entry)?)?;
    let mut header = KvHeader::default();
    header.write_shape(&cache.shape, cache.payload.dtype());
    // The file is a model's cache (`hub-worker once`), not the synthetic pattern.
    header.kv_source = 1;
    let view = KvCacheView::new(&header, cache.shape.layout(), cache.payload.values())
        .ok_or_else(|| anyhow!("KV payload does not match its layout"))?;
    tracing::info!("{}: a {} cache", args.kv.display(), cache.payload.dtype());
    let tensors = run_head(&entry, cache.shape, &view, args.noise.as_deref())?;
    save_safetensors(&args.output, &tensors, false, None)?;
    let written: Vec<String> = tensors
        .iter()
        .map(|(n, s, _)| format!("{n} {s:?}"))
        .collect();
    tracing::info!("wrote {} ({})", args.output.display(), written.join(", "));
    Ok(())
}

/// The `[heads.NAME]` table with `--weights` and `--seed` set in it.
fn head_entry(args: &OnceArgs, cfg: &PipelineConfig) -> Result<HeadEntry> {
    let name = &args.head;
    let mut entry = cfg
        .head(name)
        .ok_or_else(|| anyhow!("{} has no [heads.{name}] table", args.config.display()))?
        .clone();
    if let Some(w) = &args.weights {
        let abs =
            std::fs::canonicalize(w).map_err(|e| anyhow!("--weights {}: {e}", w.display()))?;
        entry.table.insert(
            "weights".into(),
            toml::Value::String(abs.display().to_string()),
        );
    }
    if let Some(seed) = args.seed {
        let seed =
            i64::try_from(seed).map_err(|_| anyhow!("--seed {seed}: at most {}", i64::MAX))?;
        entry
            .table
            .insert("seed".into(), toml::Value::Integer(seed));
    }
    Ok(entry)
}

/// A KV file (`hub-worker once`'s: `k`, `v [L_v, S_v, D'_v]`, `context [rows, text_dim]`,
/// optionally `raw_k`, and `grid = "f,h,w"` metadata) as the payload a hub would publish.
struct KvFile {
    shape: KvShape,
    payload: KvBuffer,
}

impl KvFile {
    /// Reads `path` into the layout of `shape` (the head's expected shape), whose layers, grid
    /// and context come from the file.
    fn read(path: &Path, shape: KvShape) -> Result<Self> {
        let mut file = Checkpoint::open(path)?;
        let (kshape, k) = file.tensor_any_shape("k")?;
        let (vshape, v) = file.tensor_any_shape("v")?;
        let (cshape, context) = file.tensor_any_shape("context")?;
        if kshape.len() != 3 || vshape != kshape || cshape.len() != 2 {
            return Err(anyhow!("{}: k, v must be [L_v, S_v, D'_v] and context [rows, text_dim]; found {kshape:?}, {vshape:?}, {cshape:?}", path.display()));
        }
        let raw = match file.shape("raw_k") {
            None => None,
            Some(rs) if rs == &kshape[..] => Some(rs.to_vec()),
            Some(rs) => {
                return Err(anyhow!(
                    "{}: raw_k is {rs:?}, k is {kshape:?}: they must match",
                    path.display()
                ))
            }
        };
        let shape = Self::shape(path, &file, shape, (&kshape, &cshape), raw.is_some())?;
        // The cache in the file's own dtype: BF16 tensors (`hub-worker once` of a bf16
        // pipeline) are read bit for bit, so that the head runs its bf16 read path; anything
        // else as f32.
        let names = ["k", "v", "context"];
        let bf16 =
            names.iter().all(|n| file.is_bf16(n)) && (raw.is_none() || file.is_bf16("raw_k"));
        let dtype = if bf16 { KvDtype::Bf16 } else { KvDtype::F32 };
        let layout = shape.layout();
        let mut payload = KvBuffer::zeros(dtype, layout.total_len());
        match &mut payload {
            KvBuffer::F32(p) => {
                let raw_k = match &raw {
                    Some(rs) => Some(file.tensor("raw_k", rs, Init::Const(0.0))?),
                    None => None,
                };
                assemble(&layout, (&k, &v, &context), raw_k.as_deref(), p)
            }
            KvBuffer::Bf16(p) => {
                let mut bits =
                    |name: &str, shape: &[usize]| file.tensor_bf16(name, shape, Init::Const(0.0));
                let (k, v) = (bits("k", &kshape)?, bits("v", &vshape)?);
                let context = bits("context", &cshape)?;
                let raw_k = match &raw {
                    Some(rs) => Some(bits("raw_k", rs)?),
                    None => None,
                };
                assemble(&layout, (&k, &v, &context), raw_k.as_deref(), p);
            }
        }
        Ok(Self { shape, payload })
    }

    /// `shape` with the file's layers, grid, context and raw keys, checked against k's tokens
    /// and width.
    fn shape(
        path: &Path,
        file: &Checkpoint,
        mut shape: KvShape,
        (kshape, cshape): (&[usize], &[usize]),
        raw_keys: bool,
    ) -> Result<KvShape> {
        let grid_text = file
            .metadata()
            .get("grid")
            .ok_or_else(|| anyhow!("{}: no `grid = \"f,h,w\"` metadata", path.display()))?;
        let grid: Vec<u32> = grid_text
            .split(',')
            .map(|x| x.trim().parse::<u32>())
            .collect::<Result<_, _>>()
            .map_err(|e| anyhow!("{}: bad grid metadata {grid_text:?}: {e}", path.display()))?;
        let [f, h, w] = grid[..] else {
            return Err(anyhow!(
                "{}: grid metadata {grid_text:?} has {} values, not the three of \"f,h,w\"",
                path.display(),
                grid.len()
            ));
        };
        shape.num_layers = kshape[0] as u32;
        shape.grid = [f, h, w];
        shape.context_rows = cshape[0] as u32;
        shape.text_dim = cshape[1] as u32;
        shape.raw_keys = raw_keys;
        if shape.num_tokens() as usize != kshape[1] || shape.kv_dim() as usize != kshape[2] {
            return Err(anyhow!(
                "{}: k is {kshape:?}, but grid {grid:?} and the hub's {} x {} heads imply [_, {}, {}]",
                path.display(),
                shape.num_heads,
                shape.head_dim,
                shape.num_tokens(),
                shape.kv_dim()
            ));
        }
        Ok(shape)
    }
}

/// The file's `[L_v, S_v, D'_v]` tensors into the payload's layer-interleaved layout.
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

/// The tensors `once` writes: `(name, shape, values)`.
type Tensors = Vec<(String, Vec<usize>, Vec<f32>)>;

/// The noise `[H, action_dim]` of a sampling head: `--noise`, else the head's own for frame 0.
fn noise_for(
    noise: Option<&Path>,
    (hz, a): (usize, usize),
    seeded: &dyn Fn(&mut [f32]),
) -> Result<Vec<f32>> {
    let Some(p) = noise else {
        let mut x0 = vec![0.0f32; hz * a];
        seeded(&mut x0);
        return Ok(x0);
    };
    let (ns, n) = Checkpoint::open(p)?.tensor_any_shape("noise")?;
    if ns != [hz, a] {
        return Err(anyhow!(
            "{}: `noise` is {ns:?}, the head needs [{hz}, {a}]",
            p.display()
        ));
    }
    Ok(n)
}

/// The head of `entry` on the cache: the action head writes its fused K̃, Ṽ, its actions and
/// (with statistics) the actions in dataset units; the MoT head its actions; any other head
/// its output.
fn run_head(
    entry: &HeadEntry,
    shape: KvShape,
    view: &KvCacheView<'_>,
    noise: Option<&Path>,
) -> Result<Tensors> {
    Ok(match entry.kind.as_str() {
        "action" => {
            let mut head: ActionHead = from_entry(entry, shape)?;
            let (hz, a) = (head.cfg.horizon, head.cfg.action_dim);
            let x0 = noise_for(noise, (hz, a), &|x| head.noise(0, x))?;
            let mut actions = vec![0.0f32; hz * a];
            head.run(view, &x0, &mut actions);
            let (la, s, da) = (
                head.cfg.num_layers,
                shape.num_tokens() as usize,
                head.dock.width(),
            );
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
            let mut head = crate::heads::mot::from_entry(entry, shape)?;
            let (hz, a) = (head.cfg.horizon, head.cfg.action_dim);
            let x0 = noise_for(noise, (hz, a), &|x| head.noise(0, x))?;
            let mut actions = vec![0.0f32; hz * a];
            head.run(view, &x0, &mut actions);
            vec![("actions".into(), vec![hz, a], actions)]
        }
        kind => {
            let name = &entry.name;
            if let Some(p) = noise {
                return Err(anyhow!(
                    "--noise {}: heads.{name} is a {kind:?} head, which draws no noise",
                    p.display()
                ));
            }
            let mut head = crate::registry::build_head(entry, shape)?;
            let mut out = vec![0.0f32; head.output_len()];
            head.forward(view, &mut out)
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
    })
}
