//! `text-encoder`: the pipeline's text encoder process ([`text_encoder::online`]), started by
//! `wamctl run` for a pipeline with a `[text_encoder]` table.

use clap::{Parser, Subcommand};
use text_encoder::online::serve;
use wam_runtime::{process, ServeArgs};

#[derive(Parser)]
#[command(
    name = "text-encoder",
    about = "The WAM text encoder: tasks as text in, their UMT5 context out to the hub (shared memory)"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Answer the hub's prompt requests on `<ns>/text/requests` until SIGINT/SIGTERM.
    Serve(ServeArgs),
}

fn main() {
    process::init_logging("text-encoder");
    let cli = Cli::parse();
    if let Err(e) = kernels::table::log() {
        tracing::error!("{e}");
        std::process::exit(1);
    }
    let result = match cli.cmd {
        Cmd::Serve(args) => serve(&args).map_err(|e| process::error_line(&e)),
    };
    if let Err(line) = result {
        tracing::error!("{line}");
        std::process::exit(1);
    }
}
