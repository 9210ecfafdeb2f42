//! The frames side of the producer's serve loop: the frames channel (ours to publish, or an
//! external producer's, watched as a second reader to count its frames), each frame of ours
//! written into its loaned sample a [`Lead`] ahead of its intended time and sent at that time,
//! the hub outages met on the way, and when the loop looks again.

use crate::images::load_frames;
use crate::plan::Plan;
use crate::replay::RecordedFrame;
use crate::schedule::{wait_until, Lead, Schedule};
use crate::serve::ServeError;
use crate::source::{latent_value, RgbScene};
use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::sample_mut::SampleMut;
use iceoryx2::sample_mut_uninit::SampleMutUninit;
use shm_types::qos::{self, ChannelQos, Ipc};
use shm_types::FrameHeader;
use std::mem::MaybeUninit;
use std::time::Duration;
use wam_runtime::{monotonic_ns, PipelineConfig, ProcessStats, Step, Worker};

type FrameSample = SampleMut<Ipc, [u8], FrameHeader>;
type FrameSampleUninit = SampleMutUninit<Ipc, [MaybeUninit<u8>], FrameHeader>;

/// The frames channel `<ns>/frames`, as the producer uses it.
pub struct FramePort {
    /// Kept open for as long as its ports.
    _channel: qos::Channel<u8, FrameHeader>,
    pub role: FrameRole,
}

/// Whose frames they are.
#[allow(
    clippy::large_enum_variant,
    reason = "one a process, moved once at start-up"
)]
pub enum FrameRole {
    /// Ours to publish, with the notifier that wakes the hub.
    Own {
        publisher: Publisher<Ipc, [u8], FrameHeader>,
        notifier: Notifier<Ipc>,
    },
    /// An external producer's (`[producer] external`), watched as a second reader.
    External(Subscriber<Ipc, [u8], FrameHeader>),
}

impl FramePort {
    /// Opens the channel: ours, with a publisher of `plan.latent_bytes` samples; an external
    /// producer's, with a subscriber and the listener on its event for the serve loop.
    pub fn open(worker: &Worker, plan: &Plan) -> Result<(Self, Option<Listener<Ipc>>), ServeError> {
        let (node, names) = (&worker.node, &worker.names);
        let frames_qos = ChannelQos::frames(worker.cfg.pipeline.delivery);
        let channel = qos::open_channel::<u8, FrameHeader>(node, &names.frames(), &frames_qos)?;
        let (role, listener) = if worker.cfg.producer.external {
            let sub = qos::subscriber(&channel, &names.frames(), &frames_qos)?;
            let listener = qos::listener(node, &names.frames())?;
            (FrameRole::External(sub), Some(listener))
        } else {
            let publisher = qos::publisher(
                &channel,
                &names.frames(),
                plan.latent_bytes,
                &frames_qos,
                worker.stop.shared(),
            )?;
            let notifier = qos::notifier(node, &names.frames())?;
            (
                FrameRole::Own {
                    publisher,
                    notifier,
                },
                None,
            )
        };
        let port = Self {
            _channel: channel,
            role,
        };
        Ok((port, listener))
    }

    pub fn is_external(&self) -> bool {
        matches!(self.role, FrameRole::External(_))
    }
}

/// What our frames carry: the recording's frames (`--replay`), camera frames from image files
/// (`[producer] image_dir`), the synthetic scene (RGB8, with the hub's VAE), or the synthetic
/// latent.
pub struct FrameContent {
    replayed: Option<Vec<RecordedFrame>>,
    camera: Option<Vec<Vec<u8>>>,
    scene: Option<RgbScene>,
}

impl FrameContent {
    /// Decodes and composes the camera frames, if any, once.
    pub fn open(
        cfg: &PipelineConfig,
        plan: &Plan,
        replayed: Option<Vec<RecordedFrame>>,
    ) -> Result<Self, ServeError> {
        let scene = plan.image.map(|(h, w)| RgbScene::new(h, w, plan.seed));
        let camera = match (&cfg.producer.image_dir, plan.image) {
            (Some(dir), Some((h, w))) => {
                let frames = load_frames(dir, cfg.producer.camera_layout, h as u32, w as u32)?;
                tracing::info!(
                    dir = %dir.display(),
                    frames = frames.len(),
                    layout = cfg.producer.camera_layout.name(),
                    "camera frames from image files"
                );
                Some(frames)
            }
            (Some(dir), None) => return Err(ServeError::ImageDirNeedsVae { dir: dir.clone() }),
            (None, _) => None,
        };
        Ok(Self {
            replayed,
            camera,
            scene,
        })
    }

    /// Frame `k` in a sample loaned from `publisher`: a recorded frame with its payload and
    /// header as recorded (seq included), else ours with [`Plan::header`].
    fn write(
        &mut self,
        plan: &Plan,
        k: u64,
        publisher: &Publisher<Ipc, [u8], FrameHeader>,
    ) -> Result<FrameSample, ServeError> {
        if let Some(frames) = &self.replayed {
            let (header, bytes) = &frames[k as usize];
            let sample = publisher
                .loan_slice_uninit(bytes.len())
                .map_err(ServeError::Loan)?;
            let mut sample = sample.write_from_slice(bytes);
            *sample.user_header_mut() = *header;
            return Ok(sample);
        }
        let sample = publisher
            .loan_slice_uninit(plan.latent_bytes)
            .map_err(ServeError::Loan)?;
        let mut sample = self.fill(plan, k, sample)?;
        *sample.user_header_mut() = plan.header(k);
        Ok(sample)
    }

    /// Our frame `k`'s payload, written in place: a camera frame copied, the synthetic scene row
    /// by row, a latent byte by byte of each little-endian f32.
    fn fill(
        &mut self,
        plan: &Plan,
        k: u64,
        sample: FrameSampleUninit,
    ) -> Result<FrameSample, ServeError> {
        let expected = plan.latent_bytes;
        if let Some(frames) = &self.camera {
            let frame = &frames[k as usize % frames.len()];
            if frame.len() != expected {
                return Err(ServeError::CameraFrame {
                    k,
                    found: frame.len(),
                    expected,
                });
            }
            return Ok(sample.write_from_slice(frame));
        }
        if let Some(scene) = &mut self.scene {
            let mut sample = sample;
            scene.set_frame(k);
            let written = scene.fill(sample.payload_mut());
            if written != expected {
                return Err(ServeError::Scene { written, expected });
            }
            // SAFETY: `fill` wrote every byte of the payload, checked just above.
            return Ok(unsafe { sample.assume_init() });
        }
        let (latent, seed, nan) = (plan.latent, plan.seed, plan.inject_nan(k));
        let mut bytes = [0u8; 4];
        Ok(sample.write_from_fn(|i| {
            if i % 4 == 0 {
                let v = if i == 0 && nan {
                    f32::NAN
                } else {
                    latent_value(latent, seed, k, i / 4)
                };
                bytes = v.to_le_bytes();
            }
            bytes[i % 4]
        }))
    }
}

/// Where the schedule stands: the frames sent so far, when the last one went, the lead they
/// are written ahead by, and the hub outage under way.
pub struct Publishing {
    schedule: Schedule,
    lead: Lead,
    pub sent: u64,
    pub last_send_ns: u64,
    outage: Outage,
}

impl Publishing {
    /// Frame 0 is intended one lead from now, so that it too is written ahead and sent on time.
    pub fn start(plan: &Plan) -> Self {
        let lead = Lead::default();
        Self {
            schedule: Schedule::new(monotonic_ns() + lead.ns(), plan.rate_hz, plan.total),
            lead,
            sent: 0,
            last_send_ns: 0,
            outage: Outage::default(),
        }
    }

    /// Counts a frame sent, by us or by an external producer (a `measured` one as published).
    fn count_sent(&mut self, measured: bool, stats: &mut ProcessStats) {
        self.sent += 1;
        stats.published += u64::from(measured);
        self.last_send_ns = monotonic_ns();
    }

    /// Counts every frame an external producer published since the last look.
    pub fn watch(
        &mut self,
        sub: &Subscriber<Ipc, [u8], FrameHeader>,
        plan: &Plan,
        stats: &mut ProcessStats,
    ) -> Result<(), ServeError> {
        while let Some(f) = sub.receive().map_err(ServeError::Watch)? {
            self.count_sent(plan.measured(f.user_header().seq), stats);
        }
        Ok(())
    }

    /// Publishes the frame due by `now` plus the lead, if one is: written now, stamped and sent
    /// at its intended time, then the hub woken.
    pub fn publish_due(
        &mut self,
        now: u64,
        publisher: &Publisher<Ipc, [u8], FrameHeader>,
        notifier: &Notifier<Ipc>,
        content: &mut FrameContent,
        plan: &Plan,
        stats: &mut ProcessStats,
    ) -> Result<(), ServeError> {
        // A frame is written ahead of its intended time and sent at that time: the wait on the
        // WaitSet ends up to 1 ms late (epoll's timeout is whole milliseconds, rounded up),
        // and writing a camera frame takes 0.75 ms (224 x 448 RGB8).
        let Some(k) = self.schedule.due(self.sent, now + self.lead.ns()) else {
            return Ok(());
        };
        let t_write = monotonic_ns();
        let mut sample = content.write(plan, k, publisher)?;
        let intended = self.schedule.intended_ns(k);
        self.lead.wrote(monotonic_ns().saturating_sub(t_write));
        wait_until(intended);
        let h = sample.user_header_mut();
        h.t_intended_ns = intended;
        h.t_publish_ns = monotonic_ns();
        let seq = h.seq;
        let delivered = sample
            .send()
            .map_err(|source| ServeError::Publish { seq, source })?;
        self.outage
            .observe(seq, delivered, plan.measured(seq), stats);
        notifier.notify().map_err(ServeError::Notify)?;
        self.count_sent(plan.measured(seq), stats);
        Ok(())
    }

    /// What the serve loop does after a step at `now`: once every frame is sent, stop when every
    /// head has answered the last one (`answered`) or the drain timed out, else wait out the
    /// drain; before, wait for the next frame's write (an external producer's frames: look again
    /// in 100 ms at the latest).
    pub fn next_step(
        &self,
        plan: &Plan,
        external: bool,
        answered: impl FnOnce() -> bool,
        now: u64,
    ) -> Step {
        let drain_end = self.last_send_ns + plan.drain_ns;
        if self.sent == plan.total {
            if answered() || now >= drain_end {
                return Step::Stop;
            }
            return Step::Wait(Duration::from_nanos(
                drain_end.saturating_sub(now).max(1000),
            ));
        }
        if external {
            return Step::Wait(Duration::from_millis(100));
        }
        let wait = self.schedule.wait_ns(self.sent, now).unwrap_or(0);
        Step::Wait(Duration::from_nanos(wait.saturating_sub(self.lead.ns())))
    }

    /// Ends the outage under way, if any, with its log line.
    pub fn finish(&mut self) {
        self.outage.finish();
    }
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
    /// Frame `k` reached `delivered` hubs.
    fn observe(&mut self, k: u64, delivered: usize, measured: bool, stats: &mut ProcessStats) {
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

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn plan(total: u64, drain_ns: u64) -> Plan {
        let text = "[hub]\nsource = \"synthetic\"\npreset = \"tiny\"\n[frames]\nlatent_size = [1, 4, 4]\n[heads.a]\nkind = \"checksum\"\n";
        let cfg = PipelineConfig::parse(text, std::path::Path::new("p.toml")).unwrap();
        let mut plan = Plan::new(&cfg, Some(total), None, None);
        (plan.total, plan.warmup, plan.drain_ns) = (total, 0, drain_ns);
        plan
    }

    /// 10 Hz from t = 1 s, `sent` frames sent, the last at `last_send_ns`.
    fn at(sent: u64, last_send_ns: u64, plan: &Plan) -> Publishing {
        Publishing {
            schedule: Schedule::new(1_000 * MS, 10.0, plan.total),
            lead: Lead::default(),
            sent,
            last_send_ns,
            outage: Outage::default(),
        }
    }

    #[test]
    fn the_loop_wakes_a_lead_before_the_next_frame() {
        let plan = plan(3, 500 * MS);
        let p = at(1, 1_000 * MS, &plan);
        let lead = Lead::WAKE_SLACK_NS;
        let never = || -> bool { panic!("heads are asked only once every frame is sent") };
        let step = p.next_step(&plan, false, never, 1_000 * MS);
        assert_eq!(step, Step::Wait(Duration::from_nanos(100 * MS - lead)));
        // Due already, or due within the lead: look again at once.
        assert_eq!(
            p.next_step(&plan, false, never, 1_150 * MS),
            Step::Wait(Duration::ZERO)
        );
        assert_eq!(
            p.next_step(&plan, false, never, 1_100 * MS - lead / 2),
            Step::Wait(Duration::ZERO)
        );
        // An external producer's frames come when they come.
        assert_eq!(
            p.next_step(&plan, true, never, 1_000 * MS),
            Step::Wait(Duration::from_millis(100))
        );
    }

    #[test]
    fn the_drain_ends_with_the_last_answer_or_its_timeout() {
        let plan = plan(3, 500 * MS);
        let p = at(3, 1_200 * MS, &plan);
        assert_eq!(p.next_step(&plan, false, || true, 1_200 * MS), Step::Stop);
        let step = p.next_step(&plan, false, || false, 1_300 * MS);
        assert_eq!(step, Step::Wait(Duration::from_millis(400)));
        // The last microsecond is waited whole, not spun.
        let step = p.next_step(&plan, false, || false, 1_700 * MS - 10);
        assert_eq!(step, Step::Wait(Duration::from_micros(1)));
        assert_eq!(p.next_step(&plan, true, || false, 1_700 * MS), Step::Stop);
    }

    /// An outage counts its measured undelivered frames as `frame.transport` drops, and ends with
    /// the first frame delivered.
    #[test]
    fn an_outage_counts_the_measured_frames_that_reached_no_hub() {
        let mut stats = ProcessStats::default();
        let mut outage = Outage::default();
        outage.observe(0, 1, false, &mut stats);
        assert!(outage.since.is_none());
        outage.observe(1, 0, false, &mut stats);
        outage.observe(2, 0, true, &mut stats);
        outage.observe(3, 0, true, &mut stats);
        assert_eq!(outage.since.map(|(k, _)| k), Some(1));
        assert_eq!(outage.undelivered, 3);
        assert_eq!(stats.drops.get("frame.transport"), Some(&2));
        outage.observe(4, 2, true, &mut stats);
        assert!(outage.since.is_none());
        outage.observe(5, 0, true, &mut stats);
        assert_eq!(
            (outage.since.map(|(k, _)| k), outage.undelivered),
            (Some(5), 1)
        );
        assert_eq!(stats.drops.get("frame.transport"), Some(&3));
    }
}
