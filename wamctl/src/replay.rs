//! `wamctl replay DIR`: runs a recorded pipeline again on its recorded inputs and compares every
//! head's outputs with the recorded ones.
//!
//! Two sources: the recorded frames, which the producer publishes to a hub in place of its own
//! (`producer serve --replay DIR`), or with `--kv` the recorded KV caches, which wamctl publishes
//! straight to the heads with no hub running. Either way this run records its heads' outputs
//! into `<run_dir>/recording` and compares them frame by frame (by sequence number) with the
//! recording's. The heads' noise derives from their seed and the frame's sequence number, so the
//! same weights and seed give bit-identical outputs.

use crate::compare::{diff, outputs, Diff};
use crate::launch::{Launcher, RunArgs};
use crate::recorder::Recorder;
use anyhow::{anyhow, bail, Context, Result};
use iceoryx2::service::port_factory::PortFactory;
use shm_types::qos::{self, ChannelQos};
use shm_types::{KvHeader, ServiceNames};
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use wam_runtime::recording::{f32s, FrameMeta, Indexed, KvMeta, Recording, FRAMES, KV};
use wam_runtime::{monotonic_ns, PipelineConfig, StopFlag};

/// What a replay publishes.
#[derive(Debug, Clone)]
pub struct Source {
    pub dir: PathBuf,
    /// The recorded KV caches straight to the heads (no hub) instead of the frames to a hub.
    pub kv: bool,
    /// Times the recorded rate; `None`: as fast as the pipeline takes them.
    pub speed: Option<f64>,
    /// The samples to publish.
    pub frames: u64,
}

impl Source {
    /// The producer's arguments for a frame replay.
    pub fn producer_args(&self) -> Vec<String> {
        let mut a = vec!["--replay".into(), self.dir.display().to_string()];
        match self.speed {
            Some(s) => a.extend(["--speed".into(), s.to_string()]),
            None => a.push("--as-fast-as-possible".into()),
        }
        a
    }
}

#[derive(clap::Args)]
pub struct ReplayArgs {
    /// A directory written by `wamctl run --record`.
    pub dir: PathBuf,
    /// Run this pipeline instead of the recorded one (other heads, other weights).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Times the recorded rate.
    #[arg(long, default_value_t = 1.0, conflicts_with = "as_fast_as_possible")]
    pub speed: f64,
    /// Publish as fast as the pipeline takes the samples (with `latest` delivery the hub then
    /// skips frames; skipped frames are not compared).
    #[arg(long)]
    pub as_fast_as_possible: bool,
    /// Publish the recorded KV caches to the heads, with no hub.
    #[arg(long)]
    pub kv: bool,
    /// Largest max|a − b| / max|b| of a frame's outputs that still passes (0: bit-identical).
    #[arg(long, default_value_t = 0.0)]
    pub tolerance: f64,
    #[arg(long)]
    pub run_dir: Option<PathBuf>,
    #[arg(long)]
    pub ns: Option<String>,
}

impl ReplayArgs {
    /// Times the recorded rate, or none: as fast as possible.
    fn rate(&self) -> Option<f64> {
        (!self.as_fast_as_possible).then_some(self.speed)
    }
}

pub fn replay(args: ReplayArgs) -> Result<i32> {
    let rate = args.rate();
    let rec = Recording::open(&args.dir)
        .with_context(|| format!("{} is not a recording", args.dir.display()))?;
    // The recorded pipeline file where it was (its relative paths resolve there), else its copy.
    let config = match args.config {
        Some(c) => c,
        None if rec.manifest.config_source.exists() => rec.manifest.config_source.clone(),
        None => args.dir.join("config.toml"),
    };
    // The sequence numbers this replay publishes, one per recorded sample.
    let seqs: Vec<u64> = if args.kv {
        if !rec.has(KV) {
            bail!(
                "{}: recorded without its KV caches: record with `[pipeline] record_kv = true` to replay with --kv",
                args.dir.display()
            );
        }
        rec.index::<KvMeta>(KV)?
            .iter()
            .map(|l| l.meta.seq)
            .collect()
    } else {
        if !rec.has(FRAMES) {
            bail!("{}: no recorded frames", args.dir.display());
        }
        rec.index::<FrameMeta>(FRAMES)?
            .iter()
            .map(|l| l.meta.seq)
            .collect()
    };
    let frames = seqs.len() as u64;
    if frames == 0 {
        bail!("{}: the recording holds no samples", args.dir.display());
    }
    let cfg = PipelineConfig::load(&config)?;
    println!(
        "replaying {} ({frames} {} {}) through {}",
        args.dir.display(),
        if args.kv { "KV caches" } else { "frames" },
        match rate {
            Some(s) => format!("at {s}x the recorded rate"),
            None => "as fast as possible".into(),
        },
        config.display()
    );
    let outcome = crate::launch::run_pipeline(RunArgs {
        config,
        frames: None,
        run_dir: args.run_dir,
        ns: args.ns,
        record: None,
        replay: Some(Source {
            dir: args.dir.clone(),
            kv: args.kv,
            speed: rate,
            frames,
        }),
        host: None,
    })?;
    let Some(replayed) = outcome.recording else {
        bail!("the replay recorded nothing");
    };
    let replayed = Recording::open(&replayed)?;
    let inputs: std::collections::BTreeSet<u64> = seqs.into_iter().collect();
    let lossless = cfg.pipeline.delivery == shm_types::Delivery::Lossless;
    let mut ok = outcome.code == 0;
    println!("outputs against {}:", args.dir.display());
    for h in &cfg.heads {
        let d = compare_head(&rec, &replayed, &h.name, &inputs)?;
        println!("  {}", d.line());
        ok &= d.passes(args.tolerance, lossless);
    }
    Ok(if ok { 0 } else { 1 })
}

/// One head's outputs in a replay against the recording.
#[derive(Debug, Clone, PartialEq)]
pub struct HeadDiff {
    pub head: String,
    /// The head is not in the recording (a new head): nothing to compare.
    pub new_head: bool,
    pub diff: Diff,
}

impl HeadDiff {
    pub fn line(&self) -> String {
        let d = &self.diff;
        if self.new_head {
            return format!(
                "{}: not in the recording ({} outputs)",
                self.head, d.compared
            );
        }
        let missing = if d.missing > 0 {
            format!(", {} recorded outputs missing", d.missing)
        } else {
            String::new()
        };
        match d.first_differing {
            None => format!("{}: identical ({} frames{missing})", self.head, d.compared),
            Some(first) => format!(
                "{}: {} of {} frames differ, max abs {:.3e}, rel {:.3e}, first differing frame {first}{missing}",
                self.head, d.differing, d.compared, d.max_abs, d.max_rel
            ),
        }
    }

    /// Identical, or within `tolerance` (relative); in lossless delivery nothing missing.
    pub fn passes(&self, tolerance: f64, lossless: bool) -> bool {
        let d = &self.diff;
        if self.new_head {
            return true;
        }
        let close = d.first_differing.is_none() || d.max_rel <= tolerance;
        close && d.compared > 0 && !(lossless && d.missing > 0)
    }
}

pub fn compare_head(
    recorded: &Recording,
    replayed: &Recording,
    head: &str,
    inputs: &std::collections::BTreeSet<u64>,
) -> Result<HeadDiff> {
    let new = outputs(replayed, head)?.unwrap_or_default();
    Ok(match outputs(recorded, head)? {
        None => HeadDiff {
            head: head.into(),
            new_head: true,
            diff: Diff {
                compared: new.len() as u64,
                ..Diff::default()
            },
        },
        Some(old) => HeadDiff {
            head: head.into(),
            new_head: false,
            diff: diff(&old, &new, |s| inputs.contains(&s)),
        },
    })
}

/// `--kv`: publishes the recorded caches on the KV channel at the recorded pace times `speed`
/// (or as fast as the heads take them), while the supervisor keeps watching the heads. Returns
/// the number published.
pub(crate) fn publish_kv(
    src: &Source,
    cfg: &PipelineConfig,
    ns: &str,
    stop: &StopFlag,
    l: &mut Launcher,
) -> Result<u64> {
    let rec = Recording::open(&src.dir)?;
    let index: Vec<Indexed<KvMeta>> = rec.index(KV)?;
    let mut payloads = rec.payloads(KV)?;
    let names = ServiceNames::new(ns)?;
    let node = wam_runtime::process::create_node("wamctl-replay")?;
    let q = ChannelQos::new(cfg.pipeline.delivery, cfg.heads.len());
    let channel = qos::open_channel::<f32, KvHeader>(&node, &names.kv(), &q)?;
    let max_words = index.iter().map(|l| l.bytes / 4).max().unwrap_or(1) as usize;
    let publisher = qos::publisher(&channel, &names.kv(), max_words, &q, stop.shared())?;
    let notifier = qos::notifier(&node, &names.kv())?;
    // Every head subscribes before the first cache goes out (lossless: none missed).
    let deadline = Instant::now() + Duration::from_secs_f64(cfg.pipeline.ready_timeout_s);
    while channel.dynamic_config().number_of_subscribers() < cfg.heads.len() {
        if stop.is_set() || Instant::now() > deadline || l.poll() {
            bail!("the heads did not subscribe to the KV channel");
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    let mut bytes = Vec::new();
    let mut words: Vec<f32> = Vec::with_capacity(max_words);
    let t0 = monotonic_ns();
    let first_ns = index.first().map_or(0, |l| l.meta.t_kv_publish_ns);
    let mut published = 0u64;
    for (k, line) in index.iter().enumerate() {
        if stop.is_set() || l.poll() {
            break;
        }
        payloads.read(line, &mut bytes)?;
        words.clear();
        words.extend(f32s(&bytes));
        let due = match src.speed {
            Some(speed) => {
                t0 + ((line.meta.t_kv_publish_ns.saturating_sub(first_ns)) as f64 / speed) as u64
            }
            None => t0,
        };
        let now = monotonic_ns();
        if due > now {
            std::thread::sleep(Duration::from_nanos(due - now));
        }
        let sample = publisher
            .loan_slice_uninit(words.len())
            .map_err(|e| anyhow!("cannot loan a KV sample: {e:?}"))?;
        let mut sample = sample.write_from_slice(&words);
        let h = sample.user_header_mut();
        *h = line.meta.header();
        let now = monotonic_ns();
        h.kv_seq = k as u64;
        h.t_intended_ns = due.min(now);
        h.t_frame_publish_ns = now;
        h.t_hub_receive_ns = now;
        h.t_hub_start_ns = now;
        h.t_kv_publish_ns = now;
        sample
            .send()
            .map_err(|e| anyhow!("publishing recorded KV {k} failed: {e:?}"))?;
        notifier
            .notify()
            .map_err(|e| anyhow!("cannot wake the heads: {e:?}"))?;
        published += 1;
    }
    Ok(published)
}

/// Waits until every head's outputs for the `published` caches are recorded, or the drain timeout.
pub(crate) fn drain_outputs(
    rec: &Recorder,
    published: u64,
    cfg: &PipelineConfig,
    stop: &StopFlag,
    l: &mut Launcher,
) {
    let deadline = Instant::now() + Duration::from_secs_f64(cfg.pipeline.drain_timeout_s);
    while Instant::now() < deadline && !stop.is_set() && !l.poll() {
        if rec
            .outputs_received
            .values()
            .all(|n| n.load(Ordering::Relaxed) >= published)
        {
            return;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
}
