//! `hub-worker serve`: the hub process of a pipeline (started by `wamctl run`, or by hand).

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use hub_worker::engine::{load_model, KvEngine};
use hub_worker::frame::FrameSpec;
use hub_worker::receive::{receive_frames, Handoff, HubFrames, Receiving};
use shm_types::abi::{bytes_as_f32, FRAME_REJECTED};
use shm_types::qos::{self, ChannelQos};
use shm_types::{FrameHeader, KvHeader};
use std::path::{Path, PathBuf};
use std::time::Duration;
use wam_runtime::config::KvSource;
use wam_runtime::{monotonic_ns, process, SeqTracker, ServeArgs, Telemetry, Worker};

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
        /// The DiT's checkpoint; several `--weights` are merged (e.g. a Wan2.2 DiT and a
        /// proprio encoder); none: seeded.
        #[arg(long)]
        weights: Vec<PathBuf>,
        /// The VAE's weights, for an `image` input (config with [hub.vae]); unset: seeded.
        #[arg(long)]
        vae_weights: Option<PathBuf>,
        #[arg(long)]
        input: PathBuf,
        #[arg(long)]
        output: PathBuf,
    },
}

fn main() {
    process::init_logging("hub");
    let cli = Cli::parse();
    // The kernel table, chosen once from the CPU and WAM_KERNEL, logged before any work.
    if let Err(e) = kernels::table::log() {
        tracing::error!("{e}");
        std::process::exit(1);
    }
    let result = match cli.cmd {
        Cmd::Serve(args) => serve(&args),
        Cmd::Once {
            config,
            weights,
            input,
            output,
            vae_weights,
        } => once(&config, &weights, vae_weights.as_deref(), &input, &output),
    };
    if let Err(e) = result {
        tracing::error!("{}", wam_runtime::process::error_line(e.as_ref()));
        std::process::exit(1);
    }
}

fn serve(args: &ServeArgs) -> Result<()> {
    let Worker {
        takeover: _,
        cfg,
        names,
        stop,
        run_dir,
        node,
    } = args.start("hub", |cfg| cfg.hub.cores.clone())?;
    let config = &args.config;
    let shape = cfg.hub_kv_shape()?;
    let layout = shape.layout();
    let kv_dtype = cfg.pipeline.kv_dtype;
    let kv_words = kv_dtype.words(layout.total_len());
    let threads = cfg.hub.threads.unwrap_or_else(|| {
        args.cores
            .as_ref()
            .or(cfg.hub.cores.as_ref())
            .map_or_else(|| process::available_cores().len(), Vec::len)
    });
    // Every thread the model spawns (rayon's pool) inherits this process's core mask.
    let _ = rayon::ThreadPoolBuilder::new()
        .num_threads(threads.max(1))
        .build_global();
    let mut engine = match cfg.hub.source {
        KvSource::Synthetic => KvEngine::Synthetic,
        KvSource::Model => {
            KvEngine::Model(Box::new(load_model(&cfg, threads).with_context(|| {
                format!("cannot load the hub model of {}", config.display())
            })?))
        }
    };
    if kv_words > u32::MAX as usize {
        bail!("a KV payload of {} values ({kv_words} storage words) exceeds the 2^32 words a sample may hold; shrink the model or the frame", layout.total_len());
    }
    let warmup = cfg.pipeline.warmup_frames;
    let spec = FrameSpec {
        latent: cfg.latent_shape(),
        proprio_dim: cfg.hub.model.proprio_dim,
        image: cfg.image_size(),
    };
    if cfg.hub.vae.is_some() && cfg.hub.source != KvSource::Model {
        bail!("[hub.vae] needs `source = \"model\"`: the synthetic KV source does not read frames");
    }
    let delivery = cfg.pipeline.delivery;

    let frames_qos = ChannelQos::frames(delivery);
    let frames = qos::open_channel::<u8, FrameHeader>(&node, &names.frames(), &frames_qos)?;
    let frame_sub = qos::subscriber(&frames, &names.frames(), &frames_qos)?;
    let frame_listener = qos::listener(&node, &names.frames())?;

    let kv_qos = ChannelQos::new(delivery, cfg.heads.len());
    let kv = qos::open_channel::<f32, KvHeader>(&node, &names.kv(), &kv_qos)?;
    let kv_pub = qos::publisher(&kv, &names.kv(), kv_words, &kv_qos, stop.shared())?;
    let kv_notifier = qos::notifier(&node, &names.kv())?;

    let mut tm = Telemetry::new(Some(&run_dir), "hub")?;
    // A producer on another host stamps with another clock: `link.transport[NAME]` covers it.
    let hop_transport =
        (cfg.producer_host() == cfg.hub_host()).then(|| tm.hops.hop("frame.transport"));
    let hop_queue = tm.hops.hop("hub.queue");
    let hop_compute = tm.hops.hop("hub.compute");
    // With the VAE, hub.compute splits into hub.vae (encode) and hub.dit (the transformer).
    let vae_hops = spec
        .image
        .map(|_| (tm.hops.hop("hub.vae"), tm.hops.hop("hub.dit")));
    let mut frame_seq = SeqTracker::default();
    let mut kv_seq: u64 = 0;
    let mut rejected_logged = 0u64;

    tracing::info!(
        namespace = names.namespace(),
        delivery = delivery.name(),
        kv_mb = layout.total_bytes(kv_dtype) as f64 / 1e6,
        kv_dtype = kv_dtype.name(),
        pool_samples = kv_qos.pool_samples(),
        threads,
        "hub ready: {} KV source, {shape}",
        engine.name()
    );
    process::mark_ready(&run_dir, "hub")?;

    // Frames are received on a thread of their own while this (compute) thread is busy, and
    // taken by this thread itself while it is idle (hub_worker::receive).
    let (frame_tx, frame_rx) = crossbeam_channel::bounded::<Handoff>(1);
    let frame_sub = std::sync::Arc::new(frame_sub);
    let shared = std::sync::Arc::new(Receiving::default());
    let frame_event = qos::listener(&node, &names.frames())?;
    let stand_aside = cfg.pipeline.wakeup == wam_runtime::Wakeup::Waitset;
    let pull = if stand_aside {
        let pulled = qos::listener(&node, &names.hub_receive())?;
        Some((qos::notifier(&node, &names.hub_receive())?, pulled))
    } else {
        None
    };
    let (pull_notifier, pulled) = pull.unzip();
    let receiver = {
        let (stop, wakeup, back) = (stop.clone(), cfg.pipeline.wakeup, frame_rx.clone());
        let (sub, shared) = (frame_sub.clone(), shared.clone());
        std::thread::Builder::new()
            .name("hub-receive".into())
            .spawn(move || {
                receive_frames(
                    &sub,
                    &frame_listener,
                    pulled.as_ref(),
                    &shared,
                    wakeup,
                    &stop,
                    delivery,
                    &frame_tx,
                    &back,
                )
            })?
    };
    let receive_thread = receiver.thread().clone();
    let mut frames = HubFrames::new(
        &frame_rx,
        &frame_sub,
        &shared,
        &frame_event,
        pull_notifier.as_ref().map(|n| (n, &receive_thread)),
    );
    // The producer's configured rate: the first frames' windows, before their own period is learnt.
    let expected_period = Duration::from_secs_f64(1.0 / cfg.pipeline.rate_hz);
    // The frames' clock goes by their publish stamps where the producer shares this host's clock:
    // a receive stamp is late by the receive thread's wake-up whenever a frame missed the window,
    // and the next window would be late by as much.
    let same_clock = hop_transport.is_some();
    let mut frame_wait = hub_worker::handoff::FrameWait::new(
        move |h: &Handoff| {
            if same_clock {
                h.0.user_header().t_publish_ns
            } else {
                h.1
            }
        },
        cfg.hub.poll_window_us,
        Some(expected_period),
    );
    let result = (|| -> Result<()> {
        while !stop.is_set() {
            tm.tick();
            let (frame, t_receive) = match frame_wait.recv(&mut frames, Duration::from_millis(200))
            {
                Ok(handoff) => handoff,
                Err(crossbeam_channel::RecvTimeoutError::Timeout) => continue,
                // The receive thread ended: its result says why.
                Err(crossbeam_channel::RecvTimeoutError::Disconnected) => break,
            };
            // The frame is in the compute thread's hands: what follows, its checks included, is
            // hub.compute.
            let t_start = monotonic_ns();
            frames.resume_receiving(frame_wait.next_wake(t_start));
            {
                let h: FrameHeader = *frame.user_header();
                let measured = h.seq >= warmup;
                if measured {
                    tm.stats.received += 1;
                    if let Some(hop) = hop_transport {
                        tm.hops.record_span(hop, h.t_publish_ns, t_receive);
                    }
                }
                // Warm-up frames leave every counter, drops included: of the frames skipped
                // before this one, only those at or after the first measured one count.
                let skipped = frame_seq.observe(h.seq).min(h.seq.saturating_sub(warmup));
                if skipped > 0 && measured {
                    *tm.stats.drops.entry("frame.transport".into()).or_default() += skipped;
                }
                let verdict = spec.check(&h, frame.payload().len()).and_then(|()| {
                    if spec.image.is_some() {
                        // RGB8 has no non-finite values; its proprio may.
                        return spec.check_values(&h, &[]);
                    }
                    match bytes_as_f32(frame.payload()) {
                        Some(latent) => spec.check_values(&h, latent),
                        None => Ok(()), // misaligned: the engine refuses it with its own error
                    }
                });
                if measured && verdict.is_ok() {
                    tm.hops.record_span(hop_queue, t_receive, t_start);
                }
                // The KV is written straight into the loaned shared memory: no intermediate buffer.
                let mut sample = kv_pub
                    .loan_slice_uninit(kv_words)
                    .map_err(|e| anyhow::anyhow!("cannot loan a KV sample: {e:?}"))?;
                let mut vae_done = None;
                let refusal = match verdict {
                    Err(e) => Some(e.to_string()),
                    Ok(()) => match engine.fill(
                        &h,
                        frame.payload(),
                        sample.payload_mut(),
                        kv_dtype,
                        layout.total_len(),
                    ) {
                        Ok(t) => {
                            vae_done = t;
                            None
                        }
                        Err(e) => Some(e.to_string()),
                    },
                };
                drop(frame);
                // SAFETY: either `fill` returned Ok and wrote every element, or the sample is flagged
                // FRAME_REJECTED and no head reads its payload (which lies in shared memory the OS
                // handed out zero-filled and that only ever holds f32 values).
                let mut sample = unsafe { sample.assume_init() };
                if let Some(e) = &refusal {
                    tm.stats.rejected += 1;
                    // Say the first few, then every hundredth: a flood of bad frames must not flood the log.
                    if rejected_logged < 5 || tm.stats.rejected % 100 == 0 {
                        tracing::warn!(rejected = tm.stats.rejected, "refused: {e}");
                        rejected_logged += 1;
                    }
                }
                // A refused frame is still published, flagged, so that every head answers it with a
                // flagged output instead of silence.
                let out: &mut KvHeader = sample.user_header_mut();
                out.write_shape(&shape, kv_dtype);
                out.seq = h.seq;
                out.kv_seq = kv_seq;
                out.frame_id = h.frame_id;
                out.t_intended_ns = h.t_intended_ns;
                out.t_frame_publish_ns = h.t_publish_ns;
                out.t_hub_receive_ns = t_receive;
                out.t_hub_start_ns = t_start;
                out.kv_source = engine.source_id();
                out.frame_flags = if refusal.is_some() { FRAME_REJECTED } else { 0 };
                out.prompt_sha256 = h.prompt_sha256;
                let t_publish = monotonic_ns();
                out.t_kv_publish_ns = t_publish;
                match sample.send() {
                    Ok(_) => {
                        kv_seq += 1;
                        if measured && refusal.is_none() {
                            tm.stats.published += 1;
                            tm.hops.record_span(hop_compute, t_start, t_publish);
                            if let (Some((vae, dit)), Some(t)) = (vae_hops, vae_done) {
                                tm.hops.record_span(vae, t_start, t);
                                tm.hops.record_span(dit, t, t_publish);
                            }
                        }
                        if let Err(e) = kv_notifier.notify() {
                            tracing::warn!("cannot wake the heads: {e:?}");
                        }
                    }
                    Err(e) => tracing::warn!(seq = h.seq, "publishing KV failed: {e:?}"),
                }
            }
        }
        Ok(())
    })();
    // The receive thread stops with the flag, or once this side hung up.
    stop.set();
    receive_thread.unpark();
    drop(frame_rx);
    let received = match receiver.join() {
        Ok(r) => r,
        Err(_) => Err(anyhow::anyhow!("the hub's receive thread panicked")),
    };
    let result = result.and(received);
    let error = result.as_ref().err().map(|e| format!("{e:#}"));
    tm.finish(error);
    tracing::info!(
        received = tm.stats.received,
        published = tm.stats.published,
        rejected = tm.stats.rejected,
        "hub stopped"
    );
    result
}

/// `hub-worker once`: one observation file in, one KV file out (docs/design.md §8).
fn once(
    config: &Path,
    weights: &[PathBuf],
    vae_weights: Option<&Path>,
    input: &Path,
    output: &Path,
) -> Result<()> {
    use checkpoint::weights::save_safetensors_as;
    use checkpoint::{Checkpoint, Seeded};
    use models::wan::WanHub;
    use shm_types::KvPart;
    let model = wam_runtime::config::load_hub_model(config)?;
    let obs = Checkpoint::open(input)?;
    let threads = process::available_cores().len();
    // `image [3, H, W]` in [−1, 1] instead of `latent` when the config has a [hub.vae].
    let mut encoded = None;
    let (lshape, latent) = if obs.shape("image").is_some() {
        let Some(vcfg) = wam_runtime::config::load_hub_vae(config)? else {
            bail!(
                "{}: `image` needs a [hub.vae] table in {} (or give `latent` instead)",
                input.display(),
                config.display()
            );
        };
        let (ishape, image) = obs.tensor_any_shape("image")?;
        hub_worker::frame::check_finite(0, "image", &image)
            .with_context(|| format!("{}", input.display()))?;
        if ishape.len() != 3 || ishape[0] != 3 {
            bail!(
                "{}: `image` has shape {ishape:?}, expected [3, H, W]",
                input.display()
            );
        }
        let size = (ishape[1], ishape[2]);
        let (mut source, from_file): (Box<dyn checkpoint::WeightSource>, bool) = match vae_weights {
            Some(p) => (Box::new(checkpoint::published::open_vae(p)?), true),
            None => {
                tracing::info!("no --vae-weights: seeded-random VAE (seed 0)");
                (Box::new(Seeded::new(0)), false)
            }
        };
        let precision = wam_runtime::config::load_hub_precision(config)?;
        let mut w = checkpoint::WithPrecision::new(source.as_mut(), precision);
        let mut vae = models::vae::VaeEncoder::load(&mut w, &vcfg, size, from_file, threads)?;
        let (lh, lw) = vae.latent_size();
        let mut z = vec![0.0; vcfg.z_dim * lh * lw];
        vae.encode_image(&image, &mut z)?;
        encoded = Some((vec![vcfg.z_dim, 1, lh, lw], z.clone()));
        (vec![vcfg.z_dim, 1, lh, lw], z)
    } else {
        obs.tensor_any_shape("latent")?
    };
    if lshape.len() != 4 || lshape[0] != model.in_dim {
        bail!(
            "{}: `latent` has shape {lshape:?}, expected [{}, F, H_l, W_l]",
            input.display(),
            model.in_dim
        );
    }
    let (cshape, context) = obs.tensor_any_shape("context")?;
    if cshape.len() != 2 || cshape[1] != model.text_dim {
        bail!(
            "{}: `context` has shape {cshape:?}, expected [L_t, {}]",
            input.display(),
            model.text_dim
        );
    }
    let proprio = if model.proprio_dim > 0 {
        let (pshape, p) = obs.tensor_any_shape("proprio")?;
        if pshape != [model.proprio_dim] {
            bail!(
                "{}: `proprio` has shape {pshape:?}, expected [{}]",
                input.display(),
                model.proprio_dim
            );
        }
        p
    } else {
        Vec::new()
    };
    // The pipeline's value checks: no NaN or infinity reaches the model.
    for (what, values) in [
        ("latent", &latent[..]),
        ("context", &context[..]),
        ("proprio", &proprio[..]),
    ] {
        hub_worker::frame::check_finite(0, what, values)
            .with_context(|| format!("{}", input.display()))?;
    }
    let latent_size = [lshape[1], lshape[2], lshape[3]];
    let mut source: Box<dyn checkpoint::WeightSource> = if weights.is_empty() {
        tracing::info!("no --weights: seeded-random init (seed 0)");
        Box::new(Seeded::new(0))
    } else {
        Box::new(checkpoint::published::open_dit(weights)?)
    };
    let precision = wam_runtime::config::load_hub_precision(config)?;
    tracing::info!("hub precision: {precision}");
    let mut w = checkpoint::WithPrecision::new(source.as_mut(), precision);
    let mut hub = WanHub::load(&mut w, &model, latent_size, cshape[0], threads)?;
    if wam_runtime::config::load_raw_keys(config)? {
        hub.publish_raw_keys();
    }
    let mut prompt = hub.prepare_prompt([0; 32], context)?;
    let layout = hub.layout();
    let kv_dtype = wam_runtime::config::load_kv_dtype(config)?;
    let mut kv = shm_types::KvBuffer::zeros(kv_dtype, layout.total_len());
    hub.forward(&latent, &proprio, &mut prompt, kv.values_mut())?;
    // The file holds the cache's own values: BF16 tensors for a bf16 cache (widened here and
    // rounded again by the writer, which is exact), F32 for an f32 one.
    let kv = kv.values().to_f32_vec();
    let (l, s, d) = (layout.num_layers, layout.num_tokens, layout.kv_dim);
    let gather = |part: KvPart| -> Vec<f32> {
        (0..l)
            .flat_map(|i| kv[layout.section(i, part)].iter().copied())
            .collect()
    };
    let [gf, gh, gw] = hub.grid;
    let meta = std::collections::HashMap::from([("grid".to_string(), format!("{gf},{gh},{gw}"))]);
    let mut tensors = vec![
        ("k".into(), vec![l, s, d], gather(KvPart::K)),
        ("v".into(), vec![l, s, d], gather(KvPart::V)),
        (
            "context".into(),
            vec![layout.context_rows, layout.text_dim],
            kv[layout.context()].to_vec(),
        ),
    ];
    if layout.raw_keys {
        let raw = (0..l).flat_map(|i| kv[layout.raw_k(i)].iter().copied());
        tensors.push(("raw_k".into(), vec![l, s, d], raw.collect()));
    }
    if let Some((shape, z)) = encoded {
        tensors.push(("latent".into(), shape, z));
    }
    // The encoded latent stays F32 whatever the cache's dtype.
    let bf16 = kv_dtype == shm_types::KvDtype::Bf16;
    save_safetensors_as(
        output,
        &tensors,
        |name| bf16 && name != "latent",
        Some(meta),
    )?;
    tracing::info!(
        "wrote {} ({kv_dtype} k, v [{l}, {s}, {d}], context [{}, {}], grid {gf},{gh},{gw})",
        output.display(),
        layout.context_rows,
        layout.text_dim
    );
    Ok(())
}
