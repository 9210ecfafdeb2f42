//! Resource samples of the running processes (Linux /proc and /dev/shm) for the report.

use super::supervisor::Launcher;
use wam_runtime::report::ResourceSample;

impl Launcher {
    /// Resource use of every running process (Linux /proc), tagged `when`.
    pub(super) fn sample_resources(&self, when: &str) -> Vec<ResourceSample> {
        let (shm, shm_resident) = dev_shm_bytes();
        let mut out = Vec::new();
        for p in &self.procs {
            if !p.running() {
                continue;
            }
            let pid = p.pid;
            let Some((rss_kib, rss_anon_kib)) = rss_kib(pid) else {
                continue;
            };
            out.push(ResourceSample {
                process: p.spec.name.clone(),
                pid,
                when: when.into(),
                rss_kib,
                rss_anon_kib,
                open_fds: std::fs::read_dir(format!("/proc/{pid}/fd"))
                    .map(|d| d.count() as u64)
                    .unwrap_or(0),
                dev_shm_bytes: shm,
                dev_shm_resident_bytes: shm_resident,
            });
        }
        out
    }
}

/// `VmRSS` and `RssAnon` of a process, in KiB.
pub(super) fn rss_kib(pid: u32) -> Option<(u64, u64)> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |key: &str| -> Option<u64> {
        let line = status.lines().find(|l| l.starts_with(key))?;
        line.split_whitespace().nth(1)?.parse().ok()
    };
    Some((field("VmRSS:")?, field("RssAnon:").unwrap_or(0)))
}

/// Bytes of the files under /dev/shm: apparent (their lengths) and resident (their allocated
/// blocks).
pub(super) fn dev_shm_bytes() -> (u64, u64) {
    use std::os::unix::fs::MetadataExt;
    std::fs::read_dir("/dev/shm")
        .map(|d| {
            d.flatten()
                .filter_map(|e| e.metadata().ok())
                .fold((0, 0), |(a, r), m| (a + m.len(), r + m.blocks() * 512))
        })
        .unwrap_or((0, 0))
}
