//! `wamctl bench fanout`: the hub's publish of the paper cache with 1 against 4 docked readers,
//! and the A/A control (1 against 1), over several rounds ([`super::publish::fan_out`]).

use super::harness::write_json;
use super::publish::{self, FanOut};
use anyhow::Result;
use std::path::PathBuf;

/// The hub's publish cost with 1 and with 4 docked readers, measured in several rounds (each
/// its own pair of set-ups, messages alternating between them): whether the fan-out target holds
/// run after run on this machine, not just once.
pub(super) fn run(out: &PathBuf) -> Result<()> {
    const ROUNDS: usize = 5;
    println!(
        "bench fanout: {ROUNDS} rounds of 100 message pairs of the paper cache in bf16 (36.1 MB), 1 vs 4 readers and the A/A control 1 vs 1"
    );
    let (mut rounds, mut controls) = (Vec::new(), Vec::new());
    for r in 0..ROUNDS {
        let f = publish::fan_out()?;
        println!("round {}: {}", r + 1, f.summary());
        let c = publish::fan_out_control()?;
        println!("round {} control: {}", r + 1, c.summary());
        rounds.push(f);
        controls.push(c);
    }
    let sorted = |v: &[FanOut], f: fn(&FanOut) -> f64| {
        let mut v: Vec<f64> = v.iter().map(f).collect();
        v.sort_by(f64::total_cmp);
        v
    };
    let changes = sorted(&rounds, |f| f.change_pct);
    let of_medians = sorted(&rounds, |f| f.change_of_medians_pct);
    let control = sorted(&controls, |f| f.change_pct);
    let within = changes.iter().filter(|c| c.abs() <= 5.0).count();
    let last = ROUNDS - 1;
    println!(
        "change with 4 readers over the message pairs: median {:+.1} %, range {:+.1} to {:+.1} %, within 5 % in {within} of {ROUNDS} rounds (between the medians: {:+.1} to {:+.1} %); the A/A control (1 vs 1 reader, measured the same way): median {:+.1} %, range {:+.1} to {:+.1} %",
        changes[ROUNDS / 2],
        changes[0],
        changes[last],
        of_medians[0],
        of_medians[last],
        control[ROUNDS / 2],
        control[0],
        control[last],
    );
    write_json(
        out,
        serde_json::json!({"suite": "fanout", "rounds": rounds, "controls": controls, "median_change_pct": changes[ROUNDS / 2], "median_control_pct": control[ROUNDS / 2], "within_5pct": within}),
    )
}
