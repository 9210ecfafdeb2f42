//! `producer`: the command line of the fixed-rate observation source and output sink; the
//! process itself is [`producer::serve`].

use clap::{Parser, Subcommand};
use producer::serve::{serve, ServeOptions};
use wam_runtime::process;

#[derive(Parser)]
#[command(
    name = "producer",
    about = "Fixed-rate WAM observation source and output sink"
)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Publish frames on `<ns>/frames` and collect every head's output, then exit.
    Serve(ServeOptions),
}

fn main() {
    process::init_logging("producer");
    let Cli {
        cmd: Cmd::Serve(opts),
    } = Cli::parse();
    if let Err(e) = serve(&opts) {
        tracing::error!("{}", process::error_line(&e));
        std::process::exit(1);
    }
}
