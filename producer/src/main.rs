//! `producer serve`: publishes synthetic observations at a fixed rate and receives the output of
//! every configured head, timing `output.transport[head]` and `e2e[head]`.

use anyhow::{anyhow, Context, Result};
use clap::{Parser, Subcommand};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::subscriber::Subscriber;
use producer::schedule::Schedule;
use producer::source::{latent_value, proprio_value, RgbScene};
use shm_types::qos::{self, ChannelQos, Ipc};
use shm_types::{FrameEncoding, FrameHeader, HeadOutputHeader, OutputStatus, ABI_VERSION};
use std::io::Write;
use std::time::Duration;
use wam_runtime::{
    monotonic_ns, process, serve_loop, HopId, SeqTracker, ServeArgs, Step, Telemetry, Worker,
};

#[derive(Parser)]
#[command(
    name = "producer",
    about = "Fixed-rate WAM observation source and output sink"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Publish frames on `<ns>/frames` and collect every head's output, then exit.
    Serve {
        /// Frames to publish (default: [pipeline] frames or duration_s).
        #[arg(long)]
        frames: Option<u64>,
        /// Publish the frames of this recording (`wamctl run --record`) instead of our own.
        #[arg(long)]
        replay: Option<std::path::PathBuf>,
        /// With --replay: times the pipeline's rate.
        #[arg(long, default_value_t = 1.0)]
        speed: f64,
        /// With --replay: one frame right after the other (lossless delivery paces them).
        #[arg(long)]
        as_fast_as_possible: bool,
        #[command(flatten)]
        args: ServeArgs,
    },
}

struct HeadLink {
    name: String,
    sub: Subscriber<Ipc, [f32], HeadOutputHeader>,
    /// `output.transport[NAME]`, where the head shares this host's clock.
    hop_transport: Option<HopId>,
    hop_e2e: HopId,
    /// `link.transport[NAME]`, where the head's path crosses the link (see [`link_transport_ns`]).
    hop_link: Option<HopId>,
    seq: SeqTracker,
    received: u64,
    got_last: bool,
}

/// The transport of one head output's path (frame, KV and output hops together) from
/// differences of stamps of one clock each: the time from the frame's publish to the output's
/// arrival here (this host's clock), less the hub's time from receiving the frame to publishing
/// its KV (the hub's clock) and the head's from receiving the KV to publishing the output (the
/// head's clock). Hosts' clocks are not shared, so the one-way hops across a link cannot be
/// measured; their sum can. On one host it equals `frame.transport + kv.transport +
/// output.transport`.
fn link_transport_ns(h: &HeadOutputHeader, t_receive: u64) -> u64 {
    let path = t_receive.saturating_sub(h.t_frame_publish_ns);
    let hub = h.t_kv_publish_ns.saturating_sub(h.t_hub_receive_ns);
    let head = h.t_head_publish_ns.saturating_sub(h.t_head_receive_ns);
    path.saturating_sub(hub).saturating_sub(head)
}

/// Frames that reached no hub (none subscribed: it crashed or is restarting). Logged once when an
/// outage starts and once when it ends; the measured ones count as `frame.transport` drops.
#[derive(Default)]
struct Outage {
    /// First undelivered frame and when the outage began.
    since: Option<(u64, std::time::Instant)>,
    undelivered: u64,
}

impl Outage {
    fn observe(
        &mut self,
        k: u64,
        delivered: usize,
        measured: bool,
        stats: &mut wam_runtime::ProcessStats,
    ) {
        match (delivered, self.since) {
            (0, None) => {
                tracing::warn!(
                    frame = k,
                    "hub outage: no hub is subscribed to the frames; publishing on at the schedule and counting undelivered frames"
                );
                self.since = Some((k, std::time::Instant::now()));
                self.undelivered = 1;
            }
            (0, Some(_)) => self.undelivered += 1,
            (_, Some(_)) => self.finish(),
            (_, None) => {}
        }
        if delivered == 0 && measured {
            *stats.drops.entry("frame.transport".into()).or_default() += 1;
        }
    }

    fn finish(&mut self) {
        if let Some((first, at)) = self.since.take() {
            tracing::warn!(
                first_frame = first,
                undelivered = self.undelivered,
                "hub outage over: {} frames reached no hub during {:.2} s",
                self.undelivered,
                at.elapsed().as_secs_f64()
            );
        }
    }
}

fn main() {
    process::init_logging("producer");
    let Cli {
        cmd:
            Cmd::Serve {
                frames,
                replay,
                speed,
                as_fast_as_possible,
                args,
            },
    } = Cli::parse();
    let replay = replay.map(|dir| Replay {
        dir,
        rate_scale: if as_fast_as_possible {
            None
        } else {
            Some(speed)
        },
    });
    if let Err(e) = serve(frames, replay.as_ref(), &args) {
        tracing::error!("{}", wam_runtime::process::error_line(e.as_ref()));
        std::process::exit(1);
    }
}

/// `--replay`: the recording whose frames are published, and the pace.
struct Replay {
    dir: std::path::PathBuf,
    /// Times the pipeline's rate; `None`: as fast as possible.
    rate_scale: Option<f64>,
}

/// A recording's frames, read into memory before the first one is published (no disk on the
/// schedule's path): each one's header as recorded and its payload.
fn load_replay(r: &Replay) -> Result<Vec<(FrameHeader, Vec<u8>)>> {
    use wam_runtime::recording::{FrameMeta, Indexed, Recording, FRAMES};
    let rec = Recording::open(&r.dir)?;
    let index: Vec<Indexed<FrameMeta>> = rec.index(FRAMES)?;
    let mut payloads = rec.payloads(FRAMES)?;
    let mut out = Vec::with_capacity(index.len());
    for line in &index {
        let mut bytes = Vec::new();
        payloads.read(line, &mut bytes)?;
        out.push((line.meta.header(), bytes));
    }
    if out.is_empty() {
        anyhow::bail!("{}: the recording holds no frames", r.dir.display());
    }
    Ok(out)
}

fn serve(frames: Option<u64>, replay: Option<&Replay>, args: &ServeArgs) -> Result<()> {
    let Worker {
        takeover: _,
        cfg,
        names,
        stop,
        run_dir,
        node,
    } = args.start("producer", |cfg| cfg.producer.cores.clone())?;
    let replayed = replay.map(load_replay).transpose()?;
    let warmup = cfg.pipeline.warmup_frames;
    let total = match &replayed {
        Some(r) => r.len() as u64,
        None => warmup + frames.unwrap_or_else(|| cfg.frame_count()),
    };
    let measured_frames = total.saturating_sub(warmup);
    // The last frame's sequence number: its outputs end the drain.
    let last_seq = replayed
        .as_ref()
        .and_then(|r| r.last().map(|(h, _)| h.seq))
        .unwrap_or(total.saturating_sub(1));
    let latent = cfg.latent_shape();
    let latent_values: usize = latent.iter().map(|&d| d as usize).product();
    // With the hub's VAE, frames are RGB8 camera frames [H, W, 3]; otherwise f32 latents.
    let image = cfg.image_size().map(|[h, w]| (h as usize, w as usize));
    let latent_bytes = match image {
        Some((h, w)) => h * w * 3,
        None => latent_values * 4,
    };
    let latent_bytes = replayed
        .iter()
        .flatten()
        .map(|(_, b)| b.len())
        .fold(latent_bytes, usize::max);
    let proprio_dim = cfg.hub.model.proprio_dim;
    let seed = cfg.producer.seed;
    let mut scene = image.map(|(h, w)| RgbScene::new(h, w, seed));
    let nan_every = cfg.producer.inject_nan_every.filter(|&n| n > 0);
    let inject_nan = |k: u64| nan_every.is_some_and(|n| k % n == n - 1);
    let bad_length_every = cfg.producer.inject_bad_length_every.filter(|&n| n > 0);
    let inject_bad_length = |k: u64| bad_length_every.is_some_and(|n| k % n == n - 1);
    let delivery = cfg.pipeline.delivery;

    let external = cfg.producer.external;
    let camera_frames = match (&cfg.producer.image_dir, image) {
        (Some(dir), Some((h, w))) => {
            let frames =
                producer::images::load_frames(dir, &cfg.producer.layout, h as u32, w as u32)?;
            tracing::info!(
                dir = %dir.display(),
                frames = frames.len(),
                layout = cfg.producer.layout,
                "camera frames from image files"
            );
            Some(frames)
        }
        (Some(dir), None) => anyhow::bail!(
            "[producer] image_dir = {:?} needs a [hub.vae] table: without it frames carry latents",
            dir.display()
        ),
        (None, _) => None,
    };
    // Affordance heads whose heatmaps are saved as PNG.
    let heatmap_dir = cfg.producer.heatmaps.as_ref().map(|d| run_dir.join(d));
    if let Some(d) = &heatmap_dir {
        std::fs::create_dir_all(d)
            .with_context(|| format!("cannot create the heatmap directory {}", d.display()))?;
    }
    let heatmap_heads: Vec<String> = cfg
        .heads
        .iter()
        .filter(|h| h.kind == "affordance")
        .map(|h| h.name.clone())
        .collect();
    let frames_qos = ChannelQos::frames(delivery);
    let frames_channel = qos::open_channel::<u8, FrameHeader>(&node, &names.frames(), &frames_qos)?;
    // Ours to publish, or (external producer) watched as a second reader, to count them.
    let (frame_port, frame_watch) = if external {
        let sub = qos::subscriber(&frames_channel, &names.frames(), &frames_qos)?;
        (None, Some((sub, qos::listener(&node, &names.frames())?)))
    } else {
        let publisher = qos::publisher(
            &frames_channel,
            &names.frames(),
            latent_bytes,
            &frames_qos,
            stop.shared(),
        )?;
        (
            Some((publisher, qos::notifier(&node, &names.frames())?)),
            None,
        )
    };

    let mut tm = Telemetry::new(Some(&run_dir), "producer")?;
    let out_qos = ChannelQos::head_output(delivery);
    let mut links = Vec::new();
    let mut listeners: Vec<Listener<Ipc>> = Vec::new();
    // A shadow head's outputs go to wamctl's recorder only, never to the producer.
    for h in cfg.heads.iter().filter(|h| h.shadow_of.is_none()) {
        let service = names.head_out(&h.name);
        let channel = qos::open_channel::<f32, HeadOutputHeader>(&node, &service, &out_qos)?;
        links.push(HeadLink {
            name: h.name.clone(),
            sub: qos::subscriber(&channel, &service, &out_qos)?,
            hop_transport: (cfg.head_host(h) == cfg.producer_host())
                .then(|| tm.hops.hop(&format!("output.transport[{}]", h.name))),
            hop_e2e: tm.hops.hop(&format!("e2e[{}]", h.name)),
            hop_link: (cfg.head_is_remote(h) || cfg.producer_host() != cfg.hub_host())
                .then(|| tm.hops.hop(&format!("link.transport[{}]", h.name))),
            seq: SeqTracker::default(),
            received: 0,
            got_last: false,
        });
        listeners.push(qos::listener(&node, &service)?);
    }
    let mut jsonl = match &cfg.producer.outputs {
        None => None,
        Some(file) => {
            let path = run_dir.join(file);
            let f = std::fs::File::create(&path)
                .with_context(|| format!("cannot create the outputs file {}", path.display()))?;
            Some(std::io::BufWriter::new(f))
        }
    };
    let mut base = FrameHeader {
        abi_version: ABI_VERSION,
        encoding: FrameEncoding::LatentF32 as u32,
        shape: latent,
        ndim: 4,
        proprio_len: proprio_dim as u32,
        payload_bytes: latent_bytes as u64,
        ..FrameHeader::default()
    };
    if let Some((h, w)) = image {
        base.encoding = FrameEncoding::Rgb8 as u32;
        base.shape = [h as u32, w as u32, 3, 0];
        base.ndim = 3;
    }
    base.set_prompt(&cfg.producer.prompt());

    process::mark_ready(&run_dir, "producer")?;
    let rate_hz = match replay.map(|r| r.rate_scale) {
        None => cfg.pipeline.rate_hz,
        Some(Some(scale)) => cfg.pipeline.rate_hz * scale,
        Some(None) => 1e9,
    };
    // Frame 0 is intended one lead from now, so that it too is written ahead and sent on time.
    let mut lead = producer::schedule::Lead::default();
    let schedule = Schedule::new(monotonic_ns() + lead.ns(), rate_hz, total);
    let drain_ns = (cfg.pipeline.drain_timeout_s * 1e9) as u64;
    let mut sent: u64 = 0;
    let mut last_send_ns = 0u64;
    tracing::info!(
        frames = measured_frames,
        warmup,
        rate_hz = cfg.pipeline.rate_hz,
        heads = links.len(),
        namespace = names.namespace(),
        "producing"
    );

    // With an external producer, the sink's readiness is the pipeline's: every output reader is
    // subscribed once this service exists, and a client waits for it before its first frame.
    let _external_ready = if external {
        Some(qos::notifier(&node, &names.external_ready())?)
    } else {
        None
    };
    if external {
        tracing::info!(
            namespace = names.namespace(),
            "waiting for an external producer (e.g. the Python client) to publish {total} frames"
        );
    }
    let mut outage = Outage::default();
    let mut listener_refs: Vec<&Listener<Ipc>> = listeners.iter().collect();
    if let Some((_, l)) = &frame_watch {
        listener_refs.push(l);
    }
    let result = serve_loop(
        &listener_refs,
        cfg.pipeline.wakeup,
        &stop,
        || -> Result<Step> {
            let now = monotonic_ns();
            if let Some((sub, _)) = &frame_watch {
                while let Some(f) = sub
                    .receive()
                    .map_err(|e| anyhow!("watching the external frames failed: {e:?}"))?
                {
                    sent += 1;
                    tm.stats.published += u64::from(f.user_header().seq >= warmup);
                    last_send_ns = monotonic_ns();
                }
            }
            // A frame is written ahead of its intended time and sent at that time: the wait on the
            // WaitSet ends up to 1 ms late (epoll's timeout is whole milliseconds, rounded up),
            // and writing a camera frame takes 0.75 ms (224 x 448 RGB8).
            let due = match frame_port {
                Some(_) => schedule.due(sent, now + lead.ns()),
                None => None,
            };
            if let (Some(k), Some((frame_pub, frame_notifier))) = (due, &frame_port) {
                let t_write = monotonic_ns();
                let mut sample = match &replayed {
                    // A recorded frame: its payload and header as recorded (seq included).
                    Some(frames) => {
                        let (header, bytes) = &frames[k as usize];
                        let sample = frame_pub
                            .loan_slice_uninit(bytes.len())
                            .map_err(|e| anyhow!("cannot loan a frame sample: {e:?}"))?;
                        let mut sample = sample.write_from_slice(bytes);
                        *sample.user_header_mut() = *header;
                        sample
                    }
                    None => {
                        let sample = frame_pub
                            .loan_slice_uninit(latent_bytes)
                            .map_err(|e| anyhow!("cannot loan a frame sample: {e:?}"))?;
                        // Written in place: a camera frame copied, the synthetic scene row by
                        // row, a latent byte by byte of each little-endian f32.
                        let mut sample = if let Some(frames) = &camera_frames {
                            let frame = &frames[k as usize % frames.len()];
                            if frame.len() != latent_bytes {
                                anyhow::bail!(
                                    "camera frame {k}: {} bytes, the frame is {latent_bytes}",
                                    frame.len()
                                );
                            }
                            sample.write_from_slice(frame)
                        } else if let Some(scene) = &mut scene {
                            let mut sample = sample;
                            scene.set_frame(k);
                            let written = scene.fill(sample.payload_mut());
                            if written != latent_bytes {
                                anyhow::bail!(
                                    "the synthetic scene wrote {written} of {latent_bytes} bytes"
                                );
                            }
                            // SAFETY: `fill` wrote every byte of the payload, checked just above.
                            unsafe { sample.assume_init() }
                        } else {
                            let mut bytes = [0u8; 4];
                            sample.write_from_fn(|i| {
                                if i % 4 == 0 {
                                    let v = if i == 0 && inject_nan(k) {
                                        f32::NAN
                                    } else {
                                        latent_value(latent, seed, k, i / 4)
                                    };
                                    bytes = v.to_le_bytes();
                                }
                                bytes[i % 4]
                            })
                        };
                        let h = sample.user_header_mut();
                        *h = base;
                        h.seq = k;
                        h.frame_id = k;
                        if inject_bad_length(k) {
                            h.payload_bytes += 4;
                        }
                        for (i, p) in h.proprio[..proprio_dim].iter_mut().enumerate() {
                            *p = proprio_value(seed, k, i);
                        }
                        sample
                    }
                };
                let intended = schedule.intended_ns(k);
                lead.wrote(monotonic_ns().saturating_sub(t_write));
                producer::schedule::wait_until(intended);
                let h = sample.user_header_mut();
                h.t_intended_ns = intended;
                h.t_publish_ns = monotonic_ns();
                let seq = h.seq;
                let delivered = sample
                    .send()
                    .map_err(|e| anyhow!("publishing frame {seq} failed: {e:?}"))?;
                outage.observe(seq, delivered, seq >= warmup, &mut tm.stats);
                frame_notifier
                    .notify()
                    .map_err(|e| anyhow!("cannot wake the hub: {e:?}"))?;
                sent += 1;
                tm.stats.published += u64::from(seq >= warmup);
                last_send_ns = monotonic_ns();
            }
            for link in links.iter_mut() {
                while let Some(out) = link
                    .sub
                    .receive()
                    .map_err(|e| anyhow!("receiving from head {} failed: {e:?}", link.name))?
                {
                    let t = monotonic_ns();
                    let h = out.user_header();
                    if h.seq >= warmup {
                        tm.stats.received += 1;
                        link.received += 1;
                        if let Some(hop) = link.hop_transport {
                            tm.hops.record_span(hop, h.t_head_publish_ns, t);
                        }
                        tm.hops.record_span(link.hop_e2e, h.t_intended_ns, t);
                        if let Some(hop) = link.hop_link {
                            tm.hops.record(hop, link_transport_ns(h, t));
                        }
                    }
                    let skipped = link.seq.observe(h.out_seq);
                    if skipped > 0 {
                        *tm.stats
                            .drops
                            .entry(format!("output.transport[{}]", link.name))
                            .or_default() += skipped;
                    }
                    if h.seq >= last_seq {
                        link.got_last = true;
                    }
                    if let (Some(dir), true, [gh, gw]) = (
                        &heatmap_dir,
                        heatmap_heads.contains(&link.name) && h.status == OutputStatus::Ok as u32,
                        h.dims(),
                    ) {
                        // Opt-in debugging output: one small PNG per frame, off the hot path.
                        let path = dir.join(format!("{}-{:06}.png", link.name, h.seq));
                        if let Err(e) = producer::images::save_heatmap(
                            &path,
                            out.payload(),
                            *gh as usize,
                            *gw as usize,
                            16,
                        ) {
                            tracing::warn!("cannot save a heatmap: {e}");
                        }
                    }
                    if let Some(w) = jsonl.as_mut() {
                        let status =
                            OutputStatus::from_u32(h.status).map_or("unknown", |s| s.name());
                        let line = serde_json::json!({
                            "head": link.name, "seq": h.seq, "status": status, "shape": h.dims(),
                            "kv_bytes_read": h.kv_bytes_read, "e2e_us": (t.saturating_sub(h.t_intended_ns)) as f64 / 1e3,
                            "values": out.payload(),
                        });
                        writeln!(w, "{line}").context("cannot write the outputs file")?;
                    }
                }
            }
            tm.tick();
            let now = monotonic_ns();
            if sent == total {
                if links.iter().all(|l| l.got_last) || now >= last_send_ns + drain_ns {
                    return Ok(Step::Stop);
                }
                return Ok(Step::Wait(Duration::from_nanos(
                    (last_send_ns + drain_ns).saturating_sub(now).max(1000),
                )));
            }
            if external {
                return Ok(Step::Wait(Duration::from_millis(100)));
            }
            let wait = schedule.wait_ns(sent, now).unwrap_or(0);
            Ok(Step::Wait(Duration::from_nanos(
                wait.saturating_sub(lead.ns()),
            )))
        },
    );
    outage.finish();
    for l in &links {
        let missing = sent.saturating_sub(warmup).saturating_sub(l.received);
        tm.stats.drops.insert(format!("e2e[{}]", l.name), missing);
        if missing > 0 {
            tracing::warn!(
                head = l.name,
                missing,
                "frames without an output from this head"
            );
        }
    }
    if let Some(mut w) = jsonl {
        w.flush().context("cannot write the outputs file")?;
    }
    let error = result.as_ref().err().map(|e| format!("{e:#}"));
    tm.finish(error);
    tracing::info!(sent, received = tm.stats.received, "producer done");
    result.map_err(|e| anyhow!("{e}"))
}
