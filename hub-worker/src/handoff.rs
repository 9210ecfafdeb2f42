//! The compute thread's side of taking frames: wait for the next frame so that taking it costs
//! no thread wake-up when frames come at a steady rate, and one when they do not.
//!
//! A frame can come three ways ([`FrameSource`]): in the one-slot hand-off channel, from the
//! receive thread (a frame that came while this thread computed); straight from the frames'
//! subscriber ([`FrameSource::look`]); or by ending a park ([`FrameSource::park`]: the hub
//! parks on the frames' event, `crate::receive`). A thread parked on the slot would pay a futex
//! wake and a context switch before it could start: 25 µs with both threads on one core of a
//! 2-core VM, 80 µs across its two cores, against 5 and 2.4 µs polled (`cargo run --release -p
//! hub-worker --example handoff_latency`). Frames from a camera come at a steady period, so
//! [`FrameWait`] learns their period and phase ([`ArrivalClock`]), parks until a window around
//! the next expected arrival opens, and through the window polls the slot and the subscriber,
//! yielding the core between polls (the receive thread may share that core: a poll that spun
//! without yielding starves it, and the frame with it). A frame published inside the window is
//! taken a few µs after its publish, with no wake-up at all. A timed park wakes late (110–190 µs
//! on that VM), so the park ends early by twice the lateness it has seen. The source is told
//! when this thread starts and stops waiting ([`FrameSource::idle`]): the hub's receive thread
//! stands aside meanwhile.
//!
//! Polling costs at most `2 × (half-window + lateness) / period` of one core: the half-window is
//! at most `hub.poll_window_us` (default 1000) and a 32nd of the period, the lateness at most
//! 1 ms; at 10 Hz on that VM about 2.6 % of a core.

use crossbeam_channel::{Receiver, RecvTimeoutError, TryRecvError};
use std::time::Duration;
use wam_runtime::clock::monotonic_ns;

/// The least half-width of the polling window: a timer-driven producer's wake-up jitter.
pub const MIN_HALF_WINDOW_NS: u64 = 100_000;
/// Arrivals seen before the period is trusted.
const WARM_ARRIVALS: u32 = 3;

/// The frames' arrival clock, learnt from their stamps.
///
/// The period is an exponential average of the gaps (weight 1/8), each gap held to half to
/// twice the current estimate so that one skipped frame or one stall moves it little; until it
/// is learnt the clock can go by an expected period (the producer's configured rate). The phase
/// is a smoothed arrival time (`anchor`): each arrival moves it a quarter of the way from where
/// the period put it to the stamp (that miss held to a quarter period), so that one late frame
/// shifts the next window by a quarter of its lateness, not all of it. The jitter is the
/// average absolute miss (weight 1/8).
#[derive(Debug, Clone, Default)]
pub struct ArrivalClock {
    last_ns: Option<u64>,
    anchor_ns: Option<f64>,
    period_ns: f64,
    jitter_ns: f64,
    gaps: u32,
    expected_ns: f64,
}

impl ArrivalClock {
    /// A clock that expects a frame every `period_ns` until it has learnt the period from the
    /// frames themselves: the second frame's window is then known from the first frame alone.
    pub fn expecting(period_ns: f64) -> Self {
        Self {
            expected_ns: period_ns,
            ..Self::default()
        }
    }

    /// Whether the period is learnt from the frames (rather than expected).
    fn learnt(&self) -> bool {
        self.gaps >= WARM_ARRIVALS && self.period_ns >= 1.0
    }

    /// Notes a frame that arrived at `t_ns` (monotonic).
    pub fn observe(&mut self, t_ns: u64) {
        // The phase first, by the period the frame was expected with.
        let t = t_ns as f64;
        self.anchor_ns = Some(match (self.anchor_ns, self.period_ns()) {
            (Some(anchor), Some(period)) => {
                let slots = ((t - anchor) / period).round().max(1.0);
                let predicted = anchor + slots * period;
                let miss = (t - predicted).clamp(-period / 4.0, period / 4.0);
                self.jitter_ns += (miss.abs() - self.jitter_ns) / 8.0;
                predicted + miss / 4.0
            }
            _ => t,
        });
        if let Some(last) = self.last_ns {
            let gap = t_ns.saturating_sub(last) as f64;
            if self.gaps == 0 {
                self.period_ns = gap;
            } else {
                let held = gap.clamp(self.period_ns / 2.0, self.period_ns * 2.0);
                self.period_ns += (held - self.period_ns) / 8.0;
            }
            self.gaps = self.gaps.saturating_add(1);
        }
        self.last_ns = Some(t_ns);
    }

    /// The period in ns: the learnt one once enough frames came at a nonzero rate, the
    /// expected one before that (if any).
    pub fn period_ns(&self) -> Option<f64> {
        if self.learnt() {
            Some(self.period_ns)
        } else {
            (self.expected_ns >= 1.0).then_some(self.expected_ns)
        }
    }

    /// The half-width of the polling window: four average deviations plus
    /// [`MIN_HALF_WINDOW_NS`] once the period is learnt (all of `max_ns` while it is only
    /// expected: nothing is known of the frames' jitter yet), at most `max_ns` and a 32nd of the
    /// period.
    pub fn half_window_ns(&self, max_ns: u64) -> Option<u64> {
        let period = self.period_ns()?;
        let wanted = if self.learnt() {
            MIN_HALF_WINDOW_NS as f64 + 4.0 * self.jitter_ns
        } else {
            max_ns as f64
        };
        Some(wanted.min(max_ns as f64).min(period / 32.0) as u64)
    }

    /// The polling window `[open, close)` (monotonic ns) around the first expected arrival whose
    /// window has not closed by `now_ns`: arrivals are expected a whole number of periods after
    /// the phase, so a skipped frame moves the window to the next slot.
    pub fn window(&self, now_ns: u64, max_half_ns: u64) -> Option<(u64, u64)> {
        let (period, anchor) = (self.period_ns()?, self.anchor_ns?);
        let half = self.half_window_ns(max_half_ns)? as f64;
        let after_anchor = (now_ns as f64 - anchor - half).max(0.0);
        let slots = (after_anchor / period).floor() + 1.0;
        let expected = anchor + slots * period;
        Some(((expected - half).max(0.0) as u64, (expected + half) as u64))
    }
}

/// What a look at the frames' source itself found.
#[derive(Debug)]
pub enum Look<T> {
    /// A frame, taken.
    Frame(T),
    /// None to take.
    Empty,
    /// The receive thread is taking one: it is in the slot a moment later.
    Busy,
}

/// Where the compute thread's frames come from: the hand-off slot, the source itself, and a
/// park that a frame's coming ends.
pub trait FrameSource<T> {
    /// The frame in the slot, or that the receive thread is gone; `None` while it is empty.
    fn slot(&mut self) -> Option<Result<T, RecvTimeoutError>>;
    /// A frame straight from the source, when the receive thread is not taking one.
    fn look(&mut self) -> Look<T>;
    /// Blocks for at most `d`, and ends as soon as a frame may have come; the slot and the
    /// source are looked at next.
    fn park(&mut self, d: Duration);
    /// The compute thread starts (`true`) or stops waiting for frames.
    fn idle(&mut self, _idle: bool) {}
}

/// A receiver's slot, as [`FrameSource::slot`] takes it.
pub fn try_slot<T>(rx: &Receiver<T>) -> Option<Result<T, RecvTimeoutError>> {
    match rx.try_recv() {
        Ok(item) => Some(Ok(item)),
        Err(TryRecvError::Disconnected) => Some(Err(RecvTimeoutError::Disconnected)),
        Err(TryRecvError::Empty) => None,
    }
}

/// Waits for the next frame as the module says; `stamp` reads an item's arrival time.
#[derive(Debug)]
pub struct FrameWait<T, F: Fn(&T) -> u64> {
    clock: ArrivalClock,
    stamp: F,
    max_half_window_ns: u64,
    /// How late a timed park wakes, on average (weight 1/8), at most 1 ms.
    oversleep_ns: u64,
    idle: bool,
    _item: std::marker::PhantomData<fn(T)>,
}

/// The longest one park lasts: a wake-up lost would cost at most this.
pub const MAX_PARK: Duration = Duration::from_millis(50);

impl<T, F: Fn(&T) -> u64> FrameWait<T, F> {
    /// `poll_window_us`: the most half-width of the polling window (`hub.poll_window_us`); 0
    /// parks on every wait. `expected`: the frames' period as configured (`pipeline.rate_hz`),
    /// gone by until the period is learnt from them (`None`: the first frames are parked for).
    pub fn new(stamp: F, poll_window_us: u64, expected: Option<Duration>) -> Self {
        Self {
            clock: expected.map_or_else(ArrivalClock::default, |p| {
                ArrivalClock::expecting(p.as_nanos() as f64)
            }),
            stamp,
            max_half_window_ns: poll_window_us.saturating_mul(1000),
            oversleep_ns: 0,
            idle: false,
            _item: std::marker::PhantomData,
        }
    }

    /// When a thread that is to take the next frame should be awake, and the period: the
    /// opening of the next frame's window (at least a millisecond wide on either side), early by
    /// twice the timed parks' lateness; `None` while nothing is known of the frames' clock.
    pub fn next_wake(&self, now_ns: u64) -> Option<(u64, u64)> {
        let (open, _) = self
            .clock
            .window(now_ns, self.max_half_window_ns.max(1_000_000))?;
        let period = self.clock.period_ns()? as u64;
        Some((open.saturating_sub(2 * self.oversleep_ns), period))
    }

    /// The next frame, or `Timeout` once `idle` passed without one (`Disconnected` once the
    /// receive thread is gone). The slot goes first, then the source; the source is told when
    /// this thread starts and stops waiting.
    pub fn recv(
        &mut self,
        source: &mut impl FrameSource<T>,
        idle: Duration,
    ) -> Result<T, RecvTimeoutError> {
        let got = self.wait(source, idle);
        if !matches!(got, Err(RecvTimeoutError::Timeout)) && self.idle {
            self.idle = false;
            source.idle(false);
        }
        if let Ok(item) = &got {
            self.clock.observe((self.stamp)(item));
        }
        got
    }

    fn wait(
        &mut self,
        source: &mut impl FrameSource<T>,
        idle: Duration,
    ) -> Result<T, RecvTimeoutError> {
        if let Some(taken) = take(source) {
            return taken;
        }
        if !self.idle {
            self.idle = true;
            source.idle(true);
        }
        let now = monotonic_ns();
        let window = (self.max_half_window_ns > 0)
            .then(|| self.clock.window(now, self.max_half_window_ns))
            .flatten();
        if let Some((open, close)) = window {
            // A timed park wakes late (timer slack, the hypervisor): 110–190 µs on a 2-core VM.
            // A frame that comes in that lateness would be taken by the wake-up the window is
            // there to spare, so the park ends early by twice the lateness seen.
            let wake_at = open.saturating_sub(2 * self.oversleep_ns);
            let deadline = now.saturating_add(idle.as_nanos() as u64);
            if wake_at > deadline {
                // The window opens after the caller's wait (frames seconds apart): park for that
                // wait only, so the caller looks at its stop flag in between.
                return park_until(deadline, source).unwrap_or(Err(RecvTimeoutError::Timeout));
            }
            if now < wake_at {
                match park_until(wake_at, source) {
                    Ok(taken) => return taken,
                    Err(late) => {
                        let step = (late as i64 - self.oversleep_ns as i64) / 8;
                        self.oversleep_ns =
                            (self.oversleep_ns as i64 + step).clamp(0, 1_000_000) as u64;
                    }
                }
            }
            while monotonic_ns() < close {
                if let Some(taken) = take(source) {
                    return taken;
                }
                std::thread::yield_now();
            }
        }
        let deadline = now.saturating_add(idle.as_nanos() as u64);
        park_until(deadline, source).unwrap_or(Err(RecvTimeoutError::Timeout))
    }
}

/// Parks until `deadline_ns`, taking a frame whenever a park ends; `Err(lateness)`: none came and
/// the deadline passed `lateness` ns ago.
fn park_until<T>(
    deadline_ns: u64,
    source: &mut impl FrameSource<T>,
) -> Result<Result<T, RecvTimeoutError>, u64> {
    let mut now = monotonic_ns();
    loop {
        if now >= deadline_ns {
            return Err(now - deadline_ns);
        }
        source.park(Duration::from_nanos(deadline_ns - now).min(MAX_PARK));
        if let Some(taken) = take(source) {
            return Ok(taken);
        }
        now = monotonic_ns();
    }
}

/// The frame in the slot, else one taken from the source (waiting out a receive thread that is
/// taking one: it is in the slot a moment later), or that the receive thread is gone; `None`
/// while there is no frame.
fn take<T>(source: &mut impl FrameSource<T>) -> Option<Result<T, RecvTimeoutError>> {
    loop {
        if let Some(taken) = source.slot() {
            return Some(taken);
        }
        match source.look() {
            Look::Frame(item) => return Some(Ok(item)),
            Look::Empty => return None,
            Look::Busy => std::thread::yield_now(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn clock_at(period: u64, n: u64) -> ArrivalClock {
        let mut c = ArrivalClock::default();
        for i in 0..n {
            c.observe(1_000 * MS + i * period);
        }
        c
    }

    #[test]
    fn the_period_is_learnt_after_a_few_arrivals() {
        assert_eq!(clock_at(100 * MS, 3).period_ns(), None);
        let c = clock_at(100 * MS, 4);
        assert_eq!(c.period_ns(), Some(100e6));
        // A steady rate has no jitter: the least window.
        assert_eq!(c.half_window_ns(1_000_000), Some(MIN_HALF_WINDOW_NS));
    }

    #[test]
    fn an_expected_period_opens_the_second_frames_window_until_the_period_is_learnt() {
        let mut c = ArrivalClock::expecting(100e6);
        assert_eq!(c.window(5 * MS, MS), None, "no frame seen yet");
        c.observe(1_000 * MS);
        // The second frame's window, around the expected period, as wide as allowed.
        let next = 1_100 * MS;
        assert_eq!(c.window(1_001 * MS, MS), Some((next - MS, next + MS)));
        assert_eq!(c.half_window_ns(300_000), Some(300_000));
        // Frames at another rate: once learnt, the frames' own period rules, and once the
        // phase has settled on them, their (nil) jitter.
        for i in 1..=WARM_ARRIVALS as u64 {
            c.observe(1_000 * MS + i * 40 * MS);
        }
        assert_eq!(c.period_ns(), Some(40e6));
        for i in WARM_ARRIVALS as u64 + 1..200 {
            c.observe(1_000 * MS + i * 40 * MS);
        }
        let next = 1_000 * MS + 200 * 40 * MS;
        let (open, close) = c.window(next - 10 * MS, MS).unwrap();
        assert!(open.abs_diff(next - MIN_HALF_WINDOW_NS) < 1_000, "{open}");
        assert!(close.abs_diff(next + MIN_HALF_WINDOW_NS) < 1_000, "{close}");
    }

    #[test]
    fn one_late_frame_moves_the_next_window_by_a_quarter_of_its_lateness() {
        let mut c = clock_at(100 * MS, 20);
        let late = 1_000 * MS + 20 * 100 * MS + 2 * MS;
        c.observe(late);
        let (open, close) = c.window(late + MS, 10 * MS).unwrap();
        let centre = (open + close) / 2;
        let on_time = 1_000 * MS + 21 * 100 * MS;
        // The period moved by an eighth of the 2 ms, the phase by a quarter.
        let want = on_time + MS / 2 + MS / 4;
        assert!(centre.abs_diff(want) < 10_000, "{centre} vs {want}");
        // The jitter grew by an eighth of the miss: the window widened by half a millisecond.
        assert!(
            close - open > 2 * (MIN_HALF_WINDOW_NS + 900_000),
            "{}",
            close - open
        );
    }

    #[test]
    fn one_skipped_frame_or_stall_moves_the_period_little() {
        let mut c = clock_at(100 * MS, 20);
        let last = 1_000 * MS + 19 * 100 * MS;
        c.observe(last + 200 * MS); // one frame skipped
        let p = c.period_ns().unwrap();
        assert!((100e6..=113e6).contains(&p), "{p}");
        c.observe(last + 200 * MS + 60_000 * MS); // a minute's stall
        let p = c.period_ns().unwrap();
        assert!(p <= 130e6, "{p}");
    }

    #[test]
    fn a_new_rate_is_learnt() {
        let mut c = clock_at(100 * MS, 20);
        let mut t = 1_000 * MS + 19 * 100 * MS;
        for _ in 0..80 {
            t += 250 * MS;
            c.observe(t);
        }
        let p = c.period_ns().unwrap();
        assert!((p - 250e6).abs() < 1e6, "{p}");
    }

    #[test]
    fn jitter_widens_the_window_up_to_its_bounds() {
        let mut c = ArrivalClock::default();
        let mut t = 0;
        for i in 0..50u64 {
            t += 100 * MS + if i % 2 == 0 { 0 } else { 200_000 };
            c.observe(t);
        }
        let w = c.half_window_ns(1_000_000).unwrap();
        assert!(w > MIN_HALF_WINDOW_NS && w < 1_000_000, "{w}");
        let mut wild = ArrivalClock::default();
        let mut t = 0;
        for i in 0..50u64 {
            t += if i % 2 == 0 { 60 * MS } else { 100 * MS };
            wild.observe(t);
        }
        assert_eq!(wild.half_window_ns(1_000_000), Some(1_000_000));
        assert_eq!(wild.half_window_ns(300_000), Some(300_000));
        // Never more than a 32nd of a short period.
        assert_eq!(
            clock_at(1_600_000, 10).half_window_ns(1_000_000),
            Some(50_000)
        );
    }

    #[test]
    fn the_window_is_around_the_next_slot_not_yet_closed() {
        let c = clock_at(100 * MS, 10);
        let last = 1_000 * MS + 9 * 100 * MS;
        let half = MIN_HALF_WINDOW_NS;
        let next = last + 100 * MS;
        assert_eq!(c.window(last + MS, MS), Some((next - half, next + half)));
        // Inside the window: still that window.
        assert_eq!(c.window(next, MS), Some((next - half, next + half)));
        // After it closed (the frame was skipped): the one after.
        let after = next + 100 * MS;
        assert_eq!(
            c.window(next + half, MS),
            Some((after - half, after + half))
        );
        assert_eq!(clock_at(100 * MS, 3).window(last, MS), None);
    }

    /// A slot, a source that `look` plays, and a park that ends early (as a park on the frames'
    /// event may) and takes nothing; what was asked of it is kept.
    struct Source<L> {
        rx: Receiver<u64>,
        look: L,
        looks: usize,
        parks: Vec<Duration>,
        idles: Vec<bool>,
    }

    fn source<L: FnMut(usize) -> Look<u64>>(rx: Receiver<u64>, look: L) -> Source<L> {
        Source {
            rx,
            look,
            looks: 0,
            parks: Vec::new(),
            idles: Vec::new(),
        }
    }

    impl<L: FnMut(usize) -> Look<u64>> FrameSource<u64> for Source<L> {
        fn slot(&mut self) -> Option<Result<u64, RecvTimeoutError>> {
            try_slot(&self.rx)
        }
        fn look(&mut self) -> Look<u64> {
            self.looks += 1;
            (self.look)(self.parks.len())
        }
        fn park(&mut self, d: Duration) {
            self.parks.push(d);
            std::thread::sleep(d.min(Duration::from_micros(200)));
        }
        fn idle(&mut self, idle: bool) {
            self.idles.push(idle);
        }
    }

    #[test]
    fn while_polling_a_frame_is_taken_directly_and_the_slot_goes_first() {
        let (tx, rx) = crossbeam_channel::bounded::<u64>(1);
        let mut wait = FrameWait::new(|t: &u64| *t, 1000, None);
        let mut through_slot = source(rx.clone(), |_| Look::Empty);
        // Learn a 2 ms period through the slot.
        for _ in 0..6 {
            std::thread::sleep(Duration::from_millis(2));
            tx.send(monotonic_ns()).expect("the receiver is alive");
            wait.recv(&mut through_slot, Duration::from_millis(500))
                .expect("a frame in the slot");
        }
        assert!(wait.clock.period_ns().is_some());
        // The next frame comes only from the source: taken in the window, once it opened,
        // with no park after the first look there.
        let mut direct = source(rx.clone(), |parks| {
            if parks == 0 {
                Look::Empty
            } else {
                Look::Frame(monotonic_ns())
            }
        });
        let got = wait.recv(&mut direct, Duration::from_millis(50));
        assert!(got.is_ok(), "{got:?}");
        assert!(direct.parks.len() <= 1 + 2_000_000 / MAX_PARK.as_nanos() as usize);
        assert_eq!(direct.idles, [true, false]);
        // A frame in the slot is older: taken without looking at the source.
        tx.send(7).expect("the receiver is alive");
        let mut slot_first = source(rx, |_| panic!("looked with a frame in the slot"));
        assert_eq!(wait.recv(&mut slot_first, Duration::from_millis(50)), Ok(7));
        assert!(slot_first.idles.is_empty(), "not idle: a frame was waiting");
    }

    #[test]
    fn a_window_seconds_away_parks_no_longer_than_the_callers_wait() {
        let (tx, rx) = crossbeam_channel::bounded::<u64>(1);
        let mut wait = FrameWait::new(|t: &u64| *t, 1000, None);
        let mut through_slot = source(rx.clone(), |_| Look::Empty);
        // Learn a 3 s period from stamps (the arrival clock reads them, not the wall clock), the
        // last one now: the next window opens about 3 s from now.
        let t0 = monotonic_ns();
        for k in 0..6u64 {
            tx.send(t0 - (5 - k) * 3_000 * MS)
                .expect("the receiver is alive");
            wait.recv(&mut through_slot, Duration::from_millis(50))
                .expect("a frame in the slot");
        }
        assert!(wait.clock.period_ns().is_some_and(|p| p > 2e9));
        // No frame comes: the wait ends after the caller's 20 ms, not at the window 3 s on (the
        // bound is a behaviour, far from any timing noise: 1.5 s against 3 s).
        let mut empty = source(rx, |_| Look::Empty);
        let started = std::time::Instant::now();
        let got = wait.recv(&mut empty, Duration::from_millis(20));
        assert_eq!(got, Err(RecvTimeoutError::Timeout));
        let waited = started.elapsed();
        assert!(waited < Duration::from_millis(1500), "waited {waited:?}");
    }

    #[test]
    fn a_busy_receive_thread_is_waited_out_until_its_frame_is_in_the_slot() {
        let (tx, rx) = crossbeam_channel::bounded::<u64>(1);
        let mut wait = FrameWait::new(|t: &u64| *t, 0, None);
        let mut looks = 0;
        let mut busy = source(rx, |_| {
            looks += 1;
            if looks == 3 {
                tx.send(42).expect("the receiver is alive");
            }
            Look::Busy
        });
        assert_eq!(wait.recv(&mut busy, Duration::from_millis(50)), Ok(42));
        assert_eq!((busy.looks, busy.parks.len()), (3, 0));
    }

    #[test]
    fn parked_a_frame_is_taken_when_a_park_ends_and_idle_ends_in_timeout() {
        let (_tx, rx) = crossbeam_channel::bounded::<u64>(1);
        let mut wait = FrameWait::new(|t: &u64| *t, 0, None);
        let mut third = source(rx.clone(), |parks| {
            if parks >= 3 {
                Look::Frame(5)
            } else {
                Look::Empty
            }
        });
        assert_eq!(wait.recv(&mut third, Duration::from_millis(30)), Ok(5));
        // Looked at once before the first park, then after each: the frame came with the third.
        assert_eq!((third.looks, third.parks.len()), (4, 3));
        assert!(
            third.parks.iter().all(|d| *d <= MAX_PARK),
            "{:?}",
            third.parks
        );
        assert_eq!(third.idles, [true, false]);
        let mut none = source(rx, |_| Look::Empty);
        let t0 = monotonic_ns();
        let got = wait.recv(&mut none, Duration::from_millis(30));
        assert_eq!(got, Err(RecvTimeoutError::Timeout));
        assert!(monotonic_ns() - t0 >= 30_000_000);
        // Still idle after a timeout: told once.
        assert!(wait.recv(&mut none, Duration::from_millis(1)).is_err());
        assert_eq!(none.idles, [true]);
    }

    #[test]
    fn frames_pass_in_order_through_the_slot_and_the_end_is_seen() {
        for poll_window_us in [0, 1000] {
            let (tx, rx) = crossbeam_channel::bounded::<u64>(1);
            let sender = std::thread::spawn(move || {
                for _ in 0..20 {
                    std::thread::sleep(Duration::from_millis(2));
                    tx.send(monotonic_ns()).expect("the receiver is alive");
                }
            });
            let mut wait = FrameWait::new(|t: &u64| *t, poll_window_us, None);
            let mut slot = source(rx, |_| Look::Empty);
            let mut got = Vec::new();
            loop {
                match wait.recv(&mut slot, Duration::from_millis(500)) {
                    Ok(t) => got.push(t),
                    Err(RecvTimeoutError::Timeout) => panic!("a frame was lost"),
                    Err(RecvTimeoutError::Disconnected) => break,
                }
            }
            sender.join().expect("the sender ends");
            assert_eq!(got.len(), 20);
            assert!(got.windows(2).all(|w| w[0] < w[1]));
            assert!(wait.clock.period_ns().is_some());
        }
    }
}
