//! The fixed-rate schedule: frame k is *intended* at `t0 + k·period`, whatever happened to the
//! frames before it; it is written a [`Lead`] ahead and sent at that time. End-to-end latency is measured from that intended time, so a stall shows up
//! in the latencies of every frame it delayed (coordinated-omission safe, as wrk2 measures).

#[derive(Debug, Clone, Copy)]
pub struct Schedule {
    pub t0_ns: u64,
    pub period_ns: u64,
    pub frames: u64,
}

impl Schedule {
    pub fn new(t0_ns: u64, rate_hz: f64, frames: u64) -> Self {
        Self {
            t0_ns,
            period_ns: (1e9 / rate_hz).round().max(1.0) as u64,
            frames,
        }
    }

    /// When frame `k` is intended to be sent.
    pub fn intended_ns(&self, k: u64) -> u64 {
        self.t0_ns + k * self.period_ns
    }

    /// The next frame due at `now` (sent frames so far: `sent`), if any.
    pub fn due(&self, sent: u64, now_ns: u64) -> Option<u64> {
        (sent < self.frames && now_ns >= self.intended_ns(sent)).then_some(sent)
    }

    /// Time until the next frame is due (0 if it already is, `None` when all are sent).
    pub fn wait_ns(&self, sent: u64, now_ns: u64) -> Option<u64> {
        (sent < self.frames).then(|| self.intended_ns(sent).saturating_sub(now_ns))
    }
}

/// How long before its intended time a frame is written, so that it can be sent at that time:
/// the WaitSet's wake-up slack (its timeout is whole milliseconds, rounded up, so a wait ends up
/// to 1 ms late, and later under load) and twice the time writing a frame takes (an exponential
/// average of the writes, weight 1/8).
#[derive(Debug, Clone, Copy, Default)]
pub struct Lead {
    write_ns: u64,
}

impl Lead {
    /// The wake-up slack allowed for.
    pub const WAKE_SLACK_NS: u64 = 1_500_000;
    /// The most a write counts for (a stall must not move the lead by seconds).
    const MAX_WRITE_NS: u64 = 500_000_000;

    /// The lead in ns.
    pub fn ns(&self) -> u64 {
        Self::WAKE_SLACK_NS + 2 * self.write_ns
    }

    /// Notes that writing a frame took `ns`.
    pub fn wrote(&mut self, ns: u64) {
        let ns = ns.min(Self::MAX_WRITE_NS) as i64;
        let step = (ns - self.write_ns as i64) / 8;
        self.write_ns = (self.write_ns as i64 + step).max(0) as u64;
    }
}

/// The last part of the wait for a frame's intended time that is spun, not slept: a sleep wakes
/// up to 0.15 ms late on a 2-core VM, and a send right after a sleep took 2–3 µs longer to reach
/// the hub (`frame.transport` p50, `wamctl bench pipeline`, BENCHMARKS.md "threads").
pub const SPIN_NS: u64 = 250_000;

/// Waits until the monotonic clock reads `t_ns`: sleeps until [`SPIN_NS`] before it, then spins.
pub fn wait_until(t_ns: u64) {
    wam_runtime::clock::sleep_until_ns(t_ns.saturating_sub(SPIN_NS));
    while wam_runtime::clock::monotonic_ns() < t_ns {
        std::hint::spin_loop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn intended_times_do_not_drift_after_a_stall() {
        let s = Schedule::new(1_000, 10.0, 5);
        assert_eq!(s.period_ns, 100_000_000);
        assert_eq!(s.due(0, 999), None);
        assert_eq!(s.due(0, 1_000), Some(0));
        // A stall of 350 ms: frames 1..3 are all due at once, each keeps its own intended time.
        let now = 1_000 + 350_000_000;
        assert_eq!(s.due(1, now), Some(1));
        assert_eq!(s.intended_ns(3), 1_000 + 300_000_000);
        assert_eq!(s.due(4, now), None);
        assert_eq!(s.wait_ns(4, now), Some(50_000_000));
        assert_eq!(s.due(5, u64::MAX / 2), None);
        assert_eq!(s.wait_ns(5, now), None);
    }

    #[test]
    fn the_lead_covers_the_wake_slack_and_twice_the_writes() {
        let mut lead = Lead::default();
        assert_eq!(lead.ns(), Lead::WAKE_SLACK_NS);
        for _ in 0..200 {
            lead.wrote(800_000);
        }
        let want = Lead::WAKE_SLACK_NS + 1_600_000;
        assert!(lead.ns().abs_diff(want) <= 16, "{}", lead.ns());
        // One stalled write moves it by an eighth of at most half a second.
        lead.wrote(u64::MAX);
        assert!(lead.ns() <= want + 2 * 500_000_000 / 8, "{}", lead.ns());
    }

    #[test]
    fn a_wait_ends_at_its_time_not_before() {
        for ahead in [0, 100_000, 2 * SPIN_NS] {
            let t = wam_runtime::clock::monotonic_ns() + ahead;
            wait_until(t);
            assert!(wam_runtime::clock::monotonic_ns() >= t);
        }
    }
}
