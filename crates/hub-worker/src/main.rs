//! `hub-worker serve`: the hub process of a pipeline (started by `wamctl run`, or by hand).

use anyhow::{bail, Result};
use clap::{Parser, Subcommand};
use hub_worker::frame::FrameSpec;
use hub_worker::synthetic::synthetic_kv;
use shm_types::qos::{self, ChannelQos};
use shm_types::{FrameHeader, KvHeader};
use std::path::PathBuf;
use std::time::Duration;
use wam_runtime::config::KvSource;
use wam_runtime::{
    monotonic_ns, process, serve_loop, SeqTracker, ServeArgs, Step, Telemetry, Worker,
};

#[derive(Parser)]
#[command(
    name = "hub-worker",
    about = "The WAM hub: frames in, every layer's KV cache out (shared memory)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Serve frames from `<ns>/frames`, publish KV on `<ns>/kv` until SIGINT/SIGTERM.
    Serve(ServeArgs),
    /// One input without shared memory (parity checks against reference implementations).
    Once {
        #[arg(long)]
        config: PathBuf,
        #[arg(long)]
        weights: Option<PathBuf>,
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        output: PathBuf,
    },
}

fn main() {
    process::init_logging("hub");
    let cli = Cli::parse();
    let result = match cli.cmd {
        Cmd::Serve(args) => serve(&args),
        Cmd::Once { .. } => Err(anyhow::anyhow!(
            "`hub-worker once` needs the Wan2.2 model, which is not built yet; only the synthetic KV source exists so far"
        )),
    };
    if let Err(e) = result {
        tracing::error!("{e:#}");
        std::process::exit(1);
    }
}

fn serve(args: &ServeArgs) -> Result<()> {
    let Worker {
        cfg,
        names,
        stop,
        run_dir,
        node,
    } = args.start("hub", |cfg| cfg.hub.cores.clone())?;
    let config = &args.config;
    let shape = cfg.hub_kv_shape()?;
    let layout = shape.layout();
    if cfg.hub.source == KvSource::Model {
        bail!(
            "[hub] source = \"model\": the Wan2.2 model KV source is not built yet; set source = \"synthetic\" in {}",
            config.display()
        );
    }
    if layout.total_len() > u32::MAX as usize {
        bail!("a KV payload of {} values exceeds the 2^32 a sample may hold; shrink the model or the frame", layout.total_len());
    }
    let warmup = cfg.pipeline.warmup_frames;
    let spec = FrameSpec {
        latent: cfg.latent_shape(),
        proprio_dim: cfg.hub.model.proprio_dim,
    };
    let delivery = cfg.pipeline.delivery;

    let frames_qos = ChannelQos::new(delivery, 1);
    let frames = qos::open_channel::<u8, FrameHeader>(&node, &names.frames(), &frames_qos)?;
    let frame_sub = qos::subscriber(&frames, &names.frames(), &frames_qos)?;
    let frame_listener = qos::listener(&node, &names.frames())?;

    let kv_qos = ChannelQos::new(delivery, cfg.heads.len());
    let kv = qos::open_channel::<f32, KvHeader>(&node, &names.kv(), &kv_qos)?;
    let kv_pub = qos::publisher(&kv, &names.kv(), layout.total_len(), &kv_qos, stop.shared())?;
    let kv_notifier = qos::notifier(&node, &names.kv())?;

    let mut tm = Telemetry::new(Some(&run_dir), "hub")?;
    let hop_transport = tm.recorder.hop("frame.transport");
    let hop_queue = tm.recorder.hop("hub.queue");
    let hop_compute = tm.recorder.hop("hub.compute");
    let mut frame_seq = SeqTracker::default();
    let mut kv_seq: u64 = 0;
    let mut rejected_logged = 0u64;

    tracing::info!(
        namespace = names.namespace(),
        delivery = delivery.name(),
        kv_mb = layout.total_bytes() as f64 / 1e6,
        pool_samples = kv_qos.pool_samples(),
        "hub ready: synthetic KV source, {shape}"
    );
    process::mark_ready(&run_dir, "hub")?;

    let result = serve_loop(
        &[&frame_listener],
        cfg.pipeline.wakeup,
        &stop,
        || -> Result<Step> {
            while let Some(frame) = frame_sub
                .receive()
                .map_err(|e| anyhow::anyhow!("receiving a frame failed: {e:?}"))?
            {
                let t_receive = monotonic_ns();
                let h: FrameHeader = *frame.user_header();
                let measured = h.seq >= warmup;
                if measured {
                    tm.stats.received += 1;
                    tm.recorder
                        .record_span(hop_transport, h.t_publish_ns, t_receive);
                }
                let skipped = frame_seq.observe(h.seq);
                if skipped > 0 {
                    *tm.stats.drops.entry("frame.transport".into()).or_default() += skipped;
                }
                if let Err(e) = spec.check(&h, frame.payload().len()) {
                    tm.stats.rejected += 1;
                    // Say the first few, then every hundredth: a flood of bad frames must not flood the log.
                    if rejected_logged < 5 || tm.stats.rejected % 100 == 0 {
                        tracing::warn!(rejected = tm.stats.rejected, "refused: {e}");
                        rejected_logged += 1;
                    }
                    continue;
                }
                let t_start = monotonic_ns();
                if measured {
                    tm.recorder.record_span(hop_queue, t_receive, t_start);
                }
                let sample = kv_pub
                    .loan_slice_uninit(layout.total_len())
                    .map_err(|e| anyhow::anyhow!("cannot loan a KV sample: {e:?}"))?;
                // The KV is written straight into the loaned shared memory: no intermediate buffer.
                let mut sample = sample.write_from_fn(synthetic_kv(h.seq));
                drop(frame);
                let out: &mut KvHeader = sample.user_header_mut();
                shape.write_header(out);
                out.seq = h.seq;
                out.kv_seq = kv_seq;
                out.frame_id = h.frame_id;
                out.t_intended_ns = h.t_intended_ns;
                out.t_frame_publish_ns = h.t_publish_ns;
                out.t_hub_receive_ns = t_receive;
                out.t_hub_start_ns = t_start;
                out.kv_source = 0;
                out.prompt_sha256 = h.prompt_sha256;
                let t_publish = monotonic_ns();
                out.t_kv_publish_ns = t_publish;
                match sample.send() {
                    Ok(_) => {
                        kv_seq += 1;
                        if measured {
                            tm.stats.published += 1;
                            tm.recorder.record_span(hop_compute, t_start, t_publish);
                        }
                        if let Err(e) = kv_notifier.notify() {
                            tracing::warn!("cannot wake the heads: {e:?}");
                        }
                    }
                    Err(e) => tracing::warn!(seq = h.seq, "publishing KV failed: {e:?}"),
                }
            }
            tm.tick();
            Ok(Step::Wait(Duration::from_millis(200)))
        },
    );
    let error = result.as_ref().err().map(|e| format!("{e:#}"));
    tm.finish(error);
    tracing::info!(
        received = tm.stats.received,
        published = tm.stats.published,
        rejected = tm.stats.rejected,
        "hub stopped"
    );
    result.map_err(|e| anyhow::anyhow!("{e}"))
}
