//! What a pipeline's shared-memory pools take in `/dev/shm`, checked before `wamctl run` starts
//! any process: a container's default `/dev/shm` (64 MB) holds no paper-shape pool, and a pool
//! that does not fit fails late (a publisher that cannot create its segment, or a SIGBUS on the
//! first write past tmpfs's limit), so the run refuses up front, naming the sizes.

use shm_types::ChannelQos;
use wam_runtime::PipelineConfig;

/// iceoryx2's chunk headers and the user headers on top of the payloads, per sample.
const HEADERS_PER_SAMPLE: usize = 4096;

/// One channel's pool: its name, its samples and the bytes of each.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Pool {
    pub channel: &'static str,
    pub samples: usize,
    pub sample_bytes: usize,
}

impl Pool {
    pub fn bytes(&self) -> usize {
        self.samples * (self.sample_bytes + HEADERS_PER_SAMPLE)
    }
}

/// The pools of `cfg`: the KV channel (the hub's), the frames channel (the producer's), and the
/// heads' output channels; `recorded`: each with the recorder's reader slot too.
pub fn pools(cfg: &PipelineConfig, recorded: bool) -> Result<Vec<Pool>, wam_runtime::ConfigError> {
    let delivery = cfg.pipeline.delivery;
    let qos = |q: ChannelQos| if recorded { q.plus_reader() } else { q };
    let layout = cfg.hub_kv_shape()?.layout();
    let kv = Pool {
        channel: "kv",
        samples: qos(ChannelQos::new(delivery, cfg.heads.len())).pool_samples(),
        sample_bytes: cfg.pipeline.kv_dtype.words(layout.total_len()) * 4,
    };
    let frame_bytes = match cfg.image_size() {
        Some([h, w]) => (h * w * 3) as usize,
        None => {
            cfg.latent_shape()
                .iter()
                .map(|&d| d as usize)
                .product::<usize>()
                * 4
        }
    };
    let frames = Pool {
        channel: "frames",
        samples: qos(ChannelQos::frames(delivery)).pool_samples(),
        sample_bytes: frame_bytes,
    };
    // Head outputs are small (an action chunk is a few KB): one page-sized sample bounds them.
    let outputs = Pool {
        channel: "head outputs",
        samples: cfg.heads.len() * qos(ChannelQos::head_output(delivery)).pool_samples(),
        sample_bytes: 4096,
    };
    Ok(vec![kv, frames, outputs])
}

/// Free bytes of the filesystem at `path` (`None` where it cannot be asked).
pub fn free_bytes(path: &str) -> Option<u64> {
    let s = nix::sys::statvfs::statvfs(path).ok()?;
    Some(s.blocks_available() as u64 * s.fragment_size() as u64)
}

/// Refuses when the pools need more than `free` bytes, naming every pool and how to make room.
pub fn check(pools: &[Pool], free: u64) -> Result<(), String> {
    let need: usize = pools.iter().map(Pool::bytes).sum();
    if need as u64 <= free {
        return Ok(());
    }
    let parts: Vec<String> = pools
        .iter()
        .map(|p| {
            format!(
                "{}: {} samples x {:.1} MB",
                p.channel,
                p.samples,
                p.sample_bytes as f64 / 1e6
            )
        })
        .collect();
    // The size to ask for, in MiB: the pools and 64 MiB for everything else.
    let ask = (need as u64).div_ceil(1 << 20) + 64;
    Err(format!(
        "/dev/shm has {:.1} MB free, and this pipeline's shared-memory pools need {:.1} MB ({}); \
         give /dev/shm more room (a container: `docker run --shm-size={ask}m`; a host: \
         `mount -o remount,size={ask}M /dev/shm`), stop other pipelines, or shrink this one \
         (`pipeline.kv_dtype = \"bf16\"` halves the KV pool)",
        free as f64 / 1e6,
        need as f64 / 1e6,
        parts.join(", "),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn paper_transport() -> PipelineConfig {
        let path = std::path::Path::new(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../configs/paper-transport.toml"
        ));
        PipelineConfig::load(path).unwrap()
    }

    #[test]
    fn the_paper_transport_pools_are_sized_from_the_config_and_refused_in_64_mb() {
        let cfg = paper_transport();
        let bf16 = pools(&cfg, false).unwrap();
        // Two checksum heads, latest delivery: 3 subscribers x (buffer 1 + borrowed 1) + 1 loan.
        assert_eq!(bf16[0].samples, 7);
        assert_eq!(bf16[0].sample_bytes, (30 * 2 * 98 * 3072 + 129 * 4096) * 2);
        let need: usize = bf16.iter().map(Pool::bytes).sum();
        assert!(check(&bf16, need as u64).is_ok());
        let msg = check(&bf16, 64 << 20).unwrap_err();
        assert!(msg.contains("/dev/shm has 67.1 MB free"), "{msg}");
        assert!(msg.contains("kv: 7 samples x 37.2 MB"), "{msg}");
        assert!(msg.contains("--shm-size="), "{msg}");
        // An f32 cache doubles the KV pool.
        let mut f32_cfg = cfg.clone();
        f32_cfg.pipeline.kv_dtype = shm_types::KvDtype::F32;
        assert_eq!(
            pools(&f32_cfg, false).unwrap()[0].sample_bytes,
            2 * bf16[0].sample_bytes
        );
        // A recorded run's recorder takes one more reader slot on every channel: 4 x 2 + 1.
        assert_eq!(pools(&cfg, true).unwrap()[0].samples, 9);
    }

    #[test]
    fn free_bytes_of_dev_shm_are_known_here() {
        assert!(free_bytes("/dev/shm").is_some_and(|b| b > 0));
    }
}
