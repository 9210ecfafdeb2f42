//! What every worker process (hub, head, producer) does before its loop: the common `serve`
//! arguments, loading the pipeline, signal handlers, pinning and the iceoryx2 node.

use crate::config::{ConfigError, PipelineConfig};
use crate::process::{self, NodeError};
use crate::wait::StopFlag;
use iceoryx2::prelude::Node;
use shm_types::qos::Ipc;
use shm_types::{ServiceNameError, ServiceNames};
use std::path::PathBuf;

/// The arguments `wamctl` passes to every worker's `serve`.
#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// Pipeline TOML (the same file every process of the pipeline reads).
    #[arg(long)]
    pub config: PathBuf,
    /// Service namespace (default: [pipeline] namespace).
    #[arg(long)]
    pub ns: Option<String>,
    /// Where latency logs, counters and the ready marker go.
    #[arg(long, default_value = "runs/standalone")]
    pub run_dir: PathBuf,
    /// Cores to pin to, e.g. `1` or `0,1` (default: the process's `cores` key, else unpinned).
    #[arg(long, value_delimiter = ',')]
    pub cores: Option<Vec<usize>>,
    /// A head started by `wamctl head swap`: docks, computes beside the head's serving process
    /// and publishes only once that process hands over between two frames.
    #[arg(long)]
    pub takeover: bool,
}

/// A started worker: its config, service names, stop flag and iceoryx2 node.
pub struct Worker {
    /// `--takeover` (a head started by `wamctl head swap`).
    pub takeover: bool,
    pub cfg: PipelineConfig,
    pub names: ServiceNames,
    pub stop: StopFlag,
    pub run_dir: PathBuf,
    pub node: Node<Ipc>,
}

/// Starting a worker failed.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(transparent)]
    Namespace(#[from] ServiceNameError),
    #[error("cannot install SIGINT/SIGTERM handlers: {0}")]
    Signals(std::io::Error),
    #[error("{0}")]
    Pin(String),
    #[error(transparent)]
    Node(#[from] NodeError),
}

impl ServeArgs {
    /// Loads the pipeline, installs the stop flag, pins (to `--cores`, else the cores the config
    /// gives this process, which `config_cores` picks) and creates the node `process`.
    pub fn start(
        &self,
        process_name: &str,
        config_cores: impl FnOnce(&PipelineConfig) -> Option<Vec<usize>>,
    ) -> Result<Worker, StartError> {
        let cfg = PipelineConfig::load(&self.config)?;
        let ns = self
            .ns
            .clone()
            .unwrap_or_else(|| cfg.pipeline.namespace.clone());
        let names = ServiceNames::new(&ns)?;
        let stop = StopFlag::install().map_err(StartError::Signals)?;
        if let Some(cores) = self.cores.clone().or_else(|| config_cores(&cfg)) {
            process::pin_to_cores(&cores).map_err(StartError::Pin)?;
        }
        let node = process::create_node(process_name)?;
        Ok(Worker {
            takeover: self.takeover,
            cfg,
            names,
            stop,
            run_dir: self.run_dir.clone(),
            node,
        })
    }
}
