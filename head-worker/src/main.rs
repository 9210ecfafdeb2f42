//! `head-worker serve --head NAME`: one docked head process. The plumbing here is the same for
//! every head: dock check, zero-copy KV view, output loaned from shared memory, hop timing.

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use wam_runtime::{process, ServeArgs};

#[derive(Parser)]
#[command(
    name = "head-worker",
    about = "A docked WAM head: reads the hub's KV cache in place, publishes its output"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Dock on `<ns>/kv` and publish on `<ns>/heads/<NAME>/out` until SIGINT/SIGTERM.
    Serve {
        /// The head's name: its `[heads.NAME]` table.
        #[arg(long)]
        head: String,
        /// The head's weights instead of its table's `weights` (`wamctl head swap --weights`).
        #[arg(long)]
        weights: Option<PathBuf>,
        /// Run the head's dock process (`dock_at = "hub"`): dock on `<ns>/kv` and publish the
        /// docked view on `<ns>/heads/<NAME>/docked`.
        #[arg(long)]
        dock: bool,
        #[command(flatten)]
        args: ServeArgs,
    },
    /// One KV file without shared memory (parity checks).
    Once(head_worker::once::OnceArgs),
}

fn main() {
    process::init_logging("head");
    let cli = Cli::parse();
    // The kernel table, chosen once from the CPU and WAM_KERNEL, logged before any work.
    if let Err(e) = kernels::table::log() {
        tracing::error!("{e}");
        std::process::exit(1);
    }
    let result = match cli.cmd {
        Cmd::Serve {
            head,
            weights,
            dock,
            args,
        } => head_worker::serve::serve(&head, weights.as_deref(), dock, &args),
        Cmd::Once(args) => head_worker::once::run(&args),
    };
    if let Err(e) = result {
        tracing::error!("{}", wam_runtime::process::error_line(e.as_ref()));
        std::process::exit(1);
    }
}
