//! `hub-worker`: the hub's command line; the processes themselves are [`hub_worker::serve`]
//! and [`hub_worker::once`].

use clap::{Parser, Subcommand};
use hub_worker::once::{once, OnceArgs};
use hub_worker::serve::serve;
use wam_runtime::{process, ServeArgs};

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
    Once(OnceArgs),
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
        Cmd::Serve(args) => serve(&args).map_err(|e| process::error_line(&e)),
        Cmd::Once(args) => once(&args).map_err(|e| process::error_line(&e)),
    };
    if let Err(line) = result {
        tracing::error!("{line}");
        std::process::exit(1);
    }
}
