//! The numbers of one producer run, fixed from the pipeline (and the recording, with
//! `--replay`) before the first frame: how many frames, which one ends the drain, each frame's
//! size, header and rate, and the frames that carry an injected fault.

use crate::replay::{RecordedFrame, Replay};
use crate::source::proprio_value;
use shm_types::{FrameEncoding, FrameHeader, ABI_VERSION};
use wam_runtime::PipelineConfig;

/// One run's frames.
#[derive(Debug, Clone)]
pub struct Plan {
    /// Frames before the measured ones: published, but left out of every counter.
    pub warmup: u64,
    /// Frames to publish (or, from an external producer, to count), warm-up included.
    pub total: u64,
    /// The last frame's sequence number: its outputs end the drain.
    pub last_seq: u64,
    /// The latent shape `[C_in, F, H_l, W_l]`.
    pub latent: [u32; 4],
    /// With the hub's VAE: frames are RGB8 camera frames `[H, W, 3]` of this size.
    pub image: Option<(usize, usize)>,
    /// The bytes of a frame's payload (with `--replay`, the largest recorded one's): the
    /// publisher's sample size.
    pub latent_bytes: usize,
    pub proprio_dim: usize,
    /// The synthetic source's seed.
    pub seed: u64,
    /// `[producer] inject_nan_every`, unset when 0.
    nan_every: Option<u64>,
    /// `[producer] inject_bad_length_every`, unset when 0.
    bad_length_every: Option<u64>,
    /// The header every frame of our own starts from.
    base: FrameHeader,
    /// The schedule's rate: the pipeline's, scaled for a replay.
    pub rate_hz: f64,
    /// How long outputs are waited for after the last frame.
    pub drain_ns: u64,
}

impl Plan {
    /// `frames`: the measured frames asked for (`--frames`); `replayed`: the recording's frames,
    /// which set the count instead.
    pub fn new(
        cfg: &PipelineConfig,
        frames: Option<u64>,
        replay: Option<&Replay>,
        replayed: Option<&[RecordedFrame]>,
    ) -> Self {
        let warmup = cfg.pipeline.warmup_frames;
        let total = match replayed {
            Some(r) => r.len() as u64,
            None => warmup + frames.unwrap_or_else(|| cfg.frame_count()),
        };
        let last_seq = replayed
            .and_then(|r| r.last().map(|(h, _)| h.seq))
            .unwrap_or(total.saturating_sub(1));
        let latent = cfg.latent_shape();
        let latent_values: usize = latent.iter().map(|&d| d as usize).product();
        let image = cfg.image_size().map(|[h, w]| (h as usize, w as usize));
        let latent_bytes = match image {
            Some((h, w)) => h * w * 3,
            None => latent_values * 4,
        };
        let latent_bytes = replayed
            .into_iter()
            .flatten()
            .map(|(_, b)| b.len())
            .fold(latent_bytes, usize::max);
        let proprio_dim = cfg.hub.model.proprio_dim;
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
        let rate_hz = match replay.map(|r| r.rate_scale) {
            None => cfg.pipeline.rate_hz,
            Some(Some(scale)) => cfg.pipeline.rate_hz * scale,
            Some(None) => 1e9,
        };
        Self {
            warmup,
            total,
            last_seq,
            latent,
            image,
            latent_bytes,
            proprio_dim,
            seed: cfg.producer.seed,
            nan_every: cfg.producer.inject_nan_every.filter(|&n| n > 0),
            bad_length_every: cfg.producer.inject_bad_length_every.filter(|&n| n > 0),
            base,
            rate_hz,
            drain_ns: (cfg.pipeline.drain_timeout_s * 1e9) as u64,
        }
    }

    /// The frames measured: those after the warm-up.
    pub fn measured_frames(&self) -> u64 {
        self.total.saturating_sub(self.warmup)
    }

    /// Whether frame `seq` counts (it is past the warm-up).
    pub fn measured(&self, seq: u64) -> bool {
        seq >= self.warmup
    }

    /// Whether frame `k`'s latent carries an injected NaN (`k % n == n − 1`).
    pub fn inject_nan(&self, k: u64) -> bool {
        self.nan_every.is_some_and(|n| k % n == n - 1)
    }

    /// The header of our own frame `k`: the base with its sequence number, frame id and proprio
    /// values, and 4 bytes too many claimed where a bad length is injected.
    pub fn header(&self, k: u64) -> FrameHeader {
        let mut h = self.base;
        h.seq = k;
        h.frame_id = k;
        if self.bad_length_every.is_some_and(|n| k % n == n - 1) {
            h.payload_bytes += 4;
        }
        for (i, p) in h.proprio[..self.proprio_dim].iter_mut().enumerate() {
            *p = proprio_value(self.seed, k, i);
        }
        h
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn config(warmup: u64) -> PipelineConfig {
        let text = format!(
            "[pipeline]\nrate_hz = 20.0\nframes = 6\nwarmup_frames = {warmup}\n[hub]\nsource = \"synthetic\"\npreset = \"tiny\"\n[frames]\nlatent_size = [1, 4, 4]\n[heads.a]\nkind = \"checksum\"\n"
        );
        PipelineConfig::parse(&text, std::path::Path::new("plan.toml")).unwrap()
    }

    fn recorded(seq: u64, bytes: usize) -> RecordedFrame {
        let h = FrameHeader {
            seq,
            ..FrameHeader::default()
        };
        (h, vec![0; bytes])
    }

    #[test]
    fn the_warmup_comes_on_top_of_the_frames_asked_for() {
        let cfg = config(2);
        let plan = Plan::new(&cfg, None, None, None);
        assert_eq!(
            (plan.total, plan.measured_frames(), plan.last_seq),
            (8, 6, 7)
        );
        assert!(!plan.measured(1) && plan.measured(2));
        let plan = Plan::new(&cfg, Some(3), None, None);
        assert_eq!((plan.total, plan.last_seq), (5, 4));
        assert_eq!(plan.rate_hz, 20.0);
        // Nothing to publish: the drain ends at once, with no frame to wait for.
        let plan = Plan::new(&config(0), Some(0), None, None);
        assert_eq!((plan.total, plan.last_seq), (0, 0));
    }

    /// A replay publishes every recorded frame (warm-up ones included), ends on the last one's
    /// recorded seq, sizes the sample for its largest payload and is paced by `--speed`.
    #[test]
    fn a_replay_sets_the_count_the_last_seq_the_size_and_the_rate() {
        let cfg = config(2);
        let frames = [recorded(10, 16), recorded(11, 400), recorded(14, 8)];
        let paced = Replay {
            dir: "r".into(),
            rate_scale: Some(0.5),
        };
        let plan = Plan::new(&cfg, Some(99), Some(&paced), Some(&frames));
        assert_eq!((plan.total, plan.last_seq), (3, 14));
        assert_eq!(plan.latent_bytes, 400);
        assert_eq!(plan.rate_hz, 10.0);
        let fast = Replay {
            rate_scale: None,
            ..paced
        };
        assert_eq!(
            Plan::new(&cfg, None, Some(&fast), Some(&frames)).rate_hz,
            1e9
        );
        // Recorded frames smaller than the configured ones leave the configured size.
        let small = [recorded(0, 4)];
        let plan = Plan::new(&cfg, None, Some(&fast), Some(&small));
        assert_eq!(plan.latent_bytes, 4 * 4 * 4 * plan.latent[0] as usize);
    }

    #[test]
    fn faults_are_injected_on_the_last_frame_of_every_period() {
        let with = |every: u64| {
            let mut cfg = config(2);
            cfg.producer.inject_nan_every = Some(every);
            cfg.producer.inject_bad_length_every = Some(every);
            Plan::new(&cfg, None, None, None)
        };
        let faulty = with(3);
        let nan: Vec<u64> = (0..9).filter(|&k| faulty.inject_nan(k)).collect();
        assert_eq!(nan, [2, 5, 8]);
        let fine = faulty.latent_bytes as u64;
        for k in 0..9 {
            let claimed = faulty.header(k).payload_bytes;
            assert_eq!(claimed, fine + 4 * u64::from(k % 3 == 2), "frame {k}");
        }
        // 0 means off, not a division by zero.
        let off = with(0);
        assert!((0..9).all(|k| !off.inject_nan(k)));
        assert!((0..9).all(|k| off.header(k).payload_bytes == fine));
    }

    #[test]
    fn each_frame_carries_its_own_seq_and_proprio() {
        let plan = Plan::new(&config(2), None, None, None);
        let (a, b) = (plan.header(3), plan.header(4));
        assert_eq!((a.seq, a.frame_id, b.seq), (3, 3, 4));
        let dim = plan.proprio_dim;
        assert!(dim > 0);
        assert_eq!(a.proprio_len as usize, dim);
        assert_ne!(a.proprio[..dim], b.proprio[..dim]);
        assert!(a.proprio[dim..].iter().all(|&p| p == 0.0));
        assert_eq!(a.prompt_sha256, b.prompt_sha256);
        assert_eq!(a.payload_bytes, plan.latent_bytes as u64);
        assert_eq!(a.dims(), &plan.latent[..]);
        assert_eq!(a.encoding, FrameEncoding::LatentF32 as u32);
    }

    /// With the hub's VAE, frames are RGB8 `[H, W, 3]` at 16 pixels per latent cell.
    #[test]
    fn with_a_vae_frames_are_camera_frames() {
        let text = "[hub]\nsource = \"model\"\npreset = \"tiny\"\n[hub.vae]\n[frames]\nlatent_size = [1, 4, 6]\n[heads.a]\nkind = \"checksum\"\n";
        let cfg = PipelineConfig::parse(text, std::path::Path::new("rgb.toml")).unwrap();
        let plan = Plan::new(&cfg, None, None, None);
        assert_eq!(plan.image, Some((64, 96)));
        assert_eq!(plan.latent_bytes, 64 * 96 * 3);
        let h = plan.header(0);
        assert_eq!(h.encoding, FrameEncoding::Rgb8 as u32);
        assert_eq!(h.dims(), &[64, 96, 3]);
        assert_eq!(h.payload_bytes, 64 * 96 * 3);
    }
}
