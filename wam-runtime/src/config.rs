//! The pipeline TOML: which processes run, on which cores, with which model shapes.
//!
//! One file describes a whole pipeline and every process reads the same file, so the hub and
//! its heads always agree on shapes and on channel settings. Tables:
//!
//! ```toml
//! [pipeline]            # run control
//! namespace = "wam"     # iceoryx2 service namespace (wamctl --ns overrides)
//! frames = 300          # measured frames the producer publishes (wamctl --frames overrides)
//! warmup_frames = 0     # extra frames first, left out of every histogram and counter
//! duration_s = 30.0     # alternative to frames: frames = ceil(duration_s * rate_hz)
//! rate_hz = 10.0        # fixed-rate schedule of the producer
//! delivery = "latest"   # | "lossless"
//! kv_dtype = "bf16"     # | "f32": the KV cache's values in shared memory
//! wakeup = "waitset"    # | "spin" (busy-poll: lowest latency, one core at 100 %)
//! ready_timeout_s = 60.0
//! drain_timeout_s = 5.0 # after the last frame, how long the producer waits for outputs
//!
//! [frames]
//! latent_size = [1, 14, 28]   # F, H_l, W_l of the latent; C_in is hub.model.in_dim
//!
//! [producer]
//! task = "put the black bowl on the plate"   # put into prompt_template (Fast-WAM's by default)
//! prompt_template = "A video recorded from a robot's point of view executing the following instruction: {task}"
//! prompt = "..."        # or the whole prompt string instead of task
//! outputs = "outputs.jsonl"   # optional, relative to the run directory
//! cores = [0]
//!
//! [hub]
//! source = "synthetic"  # | "model" (the Wan2.2 DiT)
//! preset = "paper"      # "paper" | "demo" | "tiny": the [hub.model] values; keys given in
//!                       # [hub.model] override the preset's
//! text_len = 128        # prompt rows L_t in the context section
//! cores = [1]
//! restart = "on-failure"   # supervision by `wamctl run`: "never" (default) | "on-failure" | "always"
//! max_restarts = 3         # restarts allowed over the run
//! restart_backoff_s = 0.2  # wait before the first restart, doubling after each (at most 10 s)
//!
//! [heads.NAME]          # one table per docked head
//! kind = "checksum"
//! cores = [0]
//! hub_preset = "tiny"   # optional: expect another hub shape than [hub] (tests the dock check)
//! restart = "always"    # the same three supervision keys as [hub]
//! test_delay_ms = 0.0   # test-only: sleep after every forward (a slow consumer on purpose)
//! accept_synthetic = false  # model heads refuse the synthetic source's cache unless set
//! command = ["path/to/head", "arg"]  # a head built outside head-worker (run_head)
//! ```

pub use dit::Precision;
use serde::{Deserialize, Serialize};
use shm_types::{rope3d_split, services, Delivery, KvDtype, KvShape};
use std::path::{Path, PathBuf};

use crate::wait::Wakeup;

/// The presets of DESIGN §7, compiled in from `configs/presets/` so they work from any directory.
pub const PRESETS: [(&str, &str); 3] = [
    ("paper", include_str!("../../configs/presets/paper.toml")),
    ("demo", include_str!("../../configs/presets/demo.toml")),
    ("tiny", include_str!("../../configs/presets/tiny.toml")),
];

/// Reading or checking a pipeline file failed.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read pipeline config {path}")]
    Read {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Parse { path: PathBuf, message: String },
    #[error("{path}: `{field}`: {message}")]
    Invalid {
        path: PathBuf,
        field: String,
        message: String,
    },
    #[error("{path}: unknown preset {name:?} in `{field}`; known presets: paper, demo, tiny")]
    UnknownPreset {
        path: PathBuf,
        field: String,
        name: String,
    },
}

/// `[pipeline]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PipelineSection {
    pub namespace: String,
    pub frames: u64,
    /// Frames published before the measured ones and recorded nowhere: the first use of each
    /// shared-memory sample page-faults, which is start-up cost, not steady state.
    pub warmup_frames: u64,
    pub duration_s: Option<f64>,
    pub rate_hz: f64,
    pub delivery: Delivery,
    /// The KV cache's values in shared memory (DESIGN §11): bf16 halves every hop's bytes.
    pub kv_dtype: KvDtype,
    pub wakeup: Wakeup,
    pub ready_timeout_s: f64,
    pub drain_timeout_s: f64,
}

impl Default for PipelineSection {
    fn default() -> Self {
        Self {
            namespace: "wam".into(),
            frames: 300,
            warmup_frames: 0,
            duration_s: None,
            rate_hz: 10.0,
            delivery: Delivery::Latest,
            kv_dtype: KvDtype::Bf16,
            wakeup: Wakeup::Waitset,
            ready_timeout_s: 60.0,
            drain_timeout_s: 5.0,
        }
    }
}

/// `[frames]`: the observation geometry.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FramesSection {
    /// F, H_l, W_l of the latent (C_in comes from `hub.model.in_dim`).
    pub latent_size: [u32; 3],
}

impl Default for FramesSection {
    fn default() -> Self {
        // LIBERO: two 224x224 cameras side by side -> latent 14x28 -> 98 tokens.
        Self {
            latent_size: [1, 14, 28],
        }
    }
}

/// Fast-WAM's prompt template (DESIGN §10): `{task}` is replaced by `[producer] task`.
pub const DEFAULT_PROMPT_TEMPLATE: &str =
    "A video recorded from a robot's point of view executing the following instruction: {task}";

/// The task of the default prompt (a LIBERO task).
pub const DEFAULT_TASK: &str = "put the black bowl on the plate";

/// `[producer]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ProducerSection {
    /// The whole prompt string, as given (its sha256 names its embedding); unset: the template
    /// applied to the task. Give `prompt` or `task`, not both.
    pub prompt: Option<String>,
    /// The instruction alone (`put the black bowl on the plate`), put into `prompt_template`.
    pub task: Option<String>,
    /// `{task}` is replaced by the task: Fast-WAM's template by default (DESIGN §10), so that a
    /// frame's prompt hashes exactly like Fast-WAM's cache names.
    pub prompt_template: String,
    /// JSONL file of every head output, relative to the run directory.
    pub outputs: Option<String>,
    pub cores: Option<Vec<usize>>,
    /// Seed of the synthetic observation pattern.
    pub seed: u64,
    /// Fault injection for tests and drills: every N-th frame (seq % N == N − 1) carries a NaN in
    /// its latent. The hub must refuse it and every head answer with a flagged output.
    pub inject_nan_every: Option<u64>,
    /// Fault injection: every N-th frame's header claims 4 payload bytes more than it carries.
    pub inject_bad_length_every: Option<u64>,
    /// Frames come from an external producer (e.g. the Python client): `wamctl run` starts the
    /// producer as a sink only, which counts the frames and records the output hops.
    pub external: bool,
    /// With `[hub.vae]`: camera images from this directory (one subdirectory per camera, PNG or
    /// JPEG files), relative to the config file, instead of the synthetic scene.
    pub image_dir: Option<PathBuf>,
    /// How the cameras are composed into one frame: "side_by_side" (LIBERO) or "robotwin".
    pub layout: String,
    /// Save every affordance head's heatmap as `<dir>/<head>-<seq>.png` in the run directory.
    pub heatmaps: Option<String>,
}

impl ProducerSection {
    /// The prompt every frame carries: `prompt` as given, else the template applied to `task`
    /// (the default task when neither is given).
    pub fn prompt(&self) -> String {
        match &self.prompt {
            Some(p) => p.clone(),
            None => apply_template(
                &self.prompt_template,
                self.task.as_deref().unwrap_or(DEFAULT_TASK),
            ),
        }
    }
}

/// `template` with `{task}` replaced by `task`.
pub fn apply_template(template: &str, task: &str) -> String {
    template.replace("{task}", task)
}

impl Default for ProducerSection {
    fn default() -> Self {
        Self {
            prompt: None,
            task: None,
            prompt_template: DEFAULT_PROMPT_TEMPLATE.into(),
            outputs: None,
            cores: None,
            seed: 0,
            inject_nan_every: None,
            inject_bad_length_every: None,
            external: false,
            image_dir: None,
            layout: "side_by_side".into(),
            heatmaps: None,
        }
    }
}

/// Where the hub's KV comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum KvSource {
    /// A deterministic pattern derived from the frame sequence number (profiling, integrity).
    Synthetic,
    /// The Wan2.2 DiT over the conditioning frame.
    #[default]
    Model,
}

/// When `wamctl run` restarts a process that ended without being asked to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Restart {
    /// An unexpected exit is recorded as a failure (the default).
    #[default]
    Never,
    /// Restart after a crash, a signal or a non-zero exit status.
    OnFailure,
    /// Restart after any exit wamctl did not ask for, a clean one included.
    Always,
}

impl Restart {
    pub fn name(self) -> &'static str {
        match self {
            Restart::Never => "never",
            Restart::OnFailure => "on-failure",
            Restart::Always => "always",
        }
    }
}

/// The supervision keys of `[hub]` and of every `[heads.NAME]`: `restart`, `max_restarts`,
/// `restart_backoff_s`. The n-th restart waits `restart_backoff_s · 2^(n−1)`, at most 10 s.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Supervision {
    pub restart: Restart,
    /// Restarts allowed over the run; one more exit is a failure.
    pub max_restarts: u32,
    /// The wait before the first restart (doubling after each one).
    pub restart_backoff_s: f64,
}

impl Default for Supervision {
    fn default() -> Self {
        Self {
            restart: Restart::Never,
            max_restarts: 3,
            restart_backoff_s: 0.2,
        }
    }
}

impl Supervision {
    /// Longest wait between an exit and the restart.
    pub const MAX_BACKOFF_S: f64 = 10.0;

    /// The wait before restart number `n` (1-based).
    pub fn backoff(&self, n: u32) -> std::time::Duration {
        let factor = 2f64.powi(n.saturating_sub(1).min(30) as i32);
        std::time::Duration::from_secs_f64(
            (self.restart_backoff_s * factor).min(Self::MAX_BACKOFF_S),
        )
    }

    /// Takes the supervision keys out of `table` (a `[hub]` or `[heads.NAME]` table); `field`
    /// names the table in errors.
    fn take(table: &mut toml::Table, field: &str, path: &Path) -> Result<Self, ConfigError> {
        let invalid = |key: &str, message: String| ConfigError::Invalid {
            path: path.to_path_buf(),
            field: format!("{field}.{key}"),
            message,
        };
        let mut s = Self::default();
        if let Some(v) = table.remove("restart") {
            s.restart = v.try_into().map_err(|_| {
                invalid(
                    "restart",
                    "must be \"never\", \"on-failure\" or \"always\"".into(),
                )
            })?;
        }
        if let Some(v) = table.remove("max_restarts") {
            s.max_restarts = match v {
                toml::Value::Integer(n) if (0..=1_000_000).contains(&n) => n as u32,
                other => {
                    return Err(invalid(
                        "max_restarts",
                        format!("{other} is not a count in 0..=1000000"),
                    ))
                }
            };
        }
        if let Some(v) = table.remove("restart_backoff_s") {
            s.restart_backoff_s = match v {
                toml::Value::Float(f) if f.is_finite() && (0.0..=60.0).contains(&f) => f,
                toml::Value::Integer(n) if (0..=60).contains(&n) => n as f64,
                other => {
                    return Err(invalid(
                        "restart_backoff_s",
                        format!("{other} is not a number of seconds in [0, 60]"),
                    ))
                }
            };
        }
        Ok(s)
    }
}

/// `[hub]` without its `model` sub-table.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct HubSectionRaw {
    #[serde(default)]
    source: KvSource,
    preset: Option<String>,
    #[serde(default = "default_text_len")]
    text_len: u32,
    cores: Option<Vec<usize>>,
    weights: Option<OneOrMany>,
    prompts: Option<PathBuf>,
    #[serde(default)]
    seed: u64,
    threads: Option<usize>,
    #[serde(default)]
    precision: Precision,
    #[serde(default = "default_prompt_cache")]
    prompt_cache: usize,
    model: Option<toml::Table>,
    vae: Option<toml::Table>,
    vae_weights: Option<PathBuf>,
}

/// `weights = "a.safetensors"` or `weights = ["a", "b"]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(untagged)]
enum OneOrMany {
    One(PathBuf),
    Many(Vec<PathBuf>),
}

impl OneOrMany {
    fn into_vec(self) -> Vec<PathBuf> {
        match self {
            OneOrMany::One(p) => vec![p],
            OneOrMany::Many(v) => v,
        }
    }
}

fn default_text_len() -> u32 {
    128
}

fn default_prompt_cache() -> usize {
    4
}

/// `[hub]`, resolved.
#[derive(Debug, Clone, Serialize)]
pub struct HubSection {
    pub source: KvSource,
    pub preset: Option<String>,
    /// L_t: prompt rows in the context section.
    pub text_len: u32,
    pub cores: Option<Vec<usize>>,
    /// The DiT's checkpoint sources, merged (each a safetensors file, index.json or directory,
    /// or a torch `.pt`; native or diffusers names; a Fast-WAM checkpoint as it is), relative to
    /// the config file; empty: seeded init.
    pub weights: Vec<PathBuf>,
    /// Prompt-embedding file (one `[L_t, text_dim]` tensor per prompt, named by the hex sha256 of
    /// the prompt), relative to the config file; unset: embeddings derived from the prompt's hash.
    pub prompts: Option<PathBuf>,
    /// Seed of the seeded init.
    pub seed: u64,
    /// Compute threads (default: the number of cores the hub is pinned to).
    pub threads: Option<usize>,
    /// `bf16` (default) or `f32`: how the hub holds its weights and multiplies (DESIGN §11).
    pub precision: Precision,
    /// Prompts whose context (raw rows and every block's cross K/V) the model keeps, least
    /// recently used first out: a frame with a prompt outside them recomputes its context.
    pub prompt_cache: usize,
    /// What `wamctl run` does when the hub exits on its own.
    pub supervision: Supervision,
    pub model: HubModelConfig,
    /// `[hub.vae]`: with it, frames are RGB8 camera frames the hub encodes (DESIGN §5.6); an
    /// empty table takes the preset's values, keys given override them.
    pub vae: Option<VaeConfig>,
    /// The VAE's checkpoint (`Wan2.2_VAE.pth`, a safetensors file in native or `model.`-prefixed
    /// names, or a diffusers `vae/` directory), relative to the config file; unset: seeded.
    pub vae_weights: Option<PathBuf>,
}

/// `[hub.model]`: exactly the keys of DESIGN §7 (Wan2.2-TI2V-5B values in the paper preset).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HubModelConfig {
    pub dim: usize,
    pub ffn_dim: usize,
    pub num_heads: usize,
    pub head_dim: usize,
    pub num_layers: usize,
    pub in_dim: usize,
    pub patch: [usize; 3],
    pub text_dim: usize,
    pub freq_dim: usize,
    pub eps: f64,
    /// 0: no proprio row in the context.
    pub proprio_dim: usize,
    pub rope_theta: f64,
}

/// `[hub.vae]`: the Wan2.2 VAE encoder of DESIGN §5.6 and §7 (absent: frames carry latents).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VaeConfig {
    pub dim: usize,
    pub z_dim: usize,
    pub dim_mult: Vec<usize>,
    pub num_res_blocks: usize,
    pub temporal_downsample: Vec<bool>,
}

impl VaeConfig {
    /// Wan2.2's encoder (DESIGN §7).
    pub fn wan22() -> Self {
        Self {
            dim: 160,
            z_dim: 48,
            dim_mult: vec![1, 2, 4, 4],
            num_res_blocks: 2,
            temporal_downsample: vec![false, true, true],
        }
    }
}

/// One `[heads.NAME]` table: the keys every head has, and the rest for the head's own config.
#[derive(Debug, Clone, Serialize, Default)]
pub struct HeadEntry {
    pub name: String,
    pub kind: String,
    pub cores: Option<Vec<usize>>,
    /// Expect the KV shape of this preset instead of the pipeline's hub.
    pub hub_preset: Option<String>,
    /// What `wamctl run` does when this head exits on its own.
    pub supervision: Supervision,
    /// Test-only: sleep this long after every forward (a slow consumer on purpose; 0: off).
    pub test_delay_ms: f64,
    /// `bf16` (default) or `f32`: how the head holds its weights and multiplies (DESIGN §11;
    /// heads that multiply nothing, such as `checksum`, ignore it).
    pub precision: Precision,
    /// A head that reads the model's cache (every kind but `checksum`) answers a cache of the
    /// hub's `synthetic` source with `input_rejected` unless this is set (transport drills).
    pub accept_synthetic: bool,
    /// A head built outside head-worker (on `head_worker::serve::run_head`): the program and
    /// its own arguments; `wamctl run` appends `--config --ns --run-dir --head --cores`. A
    /// relative program path with a `/` is relative to the pipeline file. Unset: `head-worker`
    /// runs the registry's `kind`.
    pub command: Option<Vec<String>>,
    /// The remaining keys, for the head kind's own config struct (a `preset = "NAME"` key is
    /// replaced by the `[heads.<kind>]` table of that preset, the entry's own keys winning).
    pub table: toml::Table,
    /// The directory of the pipeline file: relative paths in the table are relative to it.
    pub base_dir: PathBuf,
}

/// A whole pipeline file, checked.
#[derive(Debug, Clone, Serialize)]
pub struct PipelineConfig {
    pub path: PathBuf,
    pub pipeline: PipelineSection,
    pub frames: FramesSection,
    pub producer: ProducerSection,
    pub hub: HubSection,
    pub heads: Vec<HeadEntry>,
}

fn preset_table(name: &str) -> Option<toml::Table> {
    PRESETS
        .iter()
        .find(|(n, _)| *n == name)
        .map(|(_, text)| text.parse::<toml::Table>().expect("built-in presets parse"))
}

/// The `[hub.model]` table of a built-in preset.
pub fn preset_hub_model(name: &str) -> Option<HubModelConfig> {
    let t = preset_table(name)?;
    let model = t.get("hub")?.get("model")?.clone();
    model.try_into().ok()
}

impl PipelineConfig {
    /// Reads and checks a pipeline file.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, path)
    }

    /// Parses and checks pipeline TOML text; `path` names it in errors.
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let p = path.to_path_buf();
        let parse_err = |message: String| ConfigError::Parse {
            path: p.clone(),
            message,
        };
        let mut root: toml::Table = text
            .parse()
            .map_err(|e: toml::de::Error| parse_err(e.to_string()))?;
        for key in root.keys() {
            if !matches!(
                key.as_str(),
                "pipeline" | "frames" | "producer" | "hub" | "heads"
            ) {
                return Err(ConfigError::Invalid {
                    path: p.clone(),
                    field: key.clone(),
                    message: "unknown table; expected pipeline, frames, producer, hub, heads"
                        .into(),
                });
            }
        }
        fn section<T: serde::de::DeserializeOwned + Default>(
            root: &mut toml::Table,
            key: &str,
            path: &Path,
        ) -> Result<T, ConfigError> {
            match root.remove(key) {
                None => Ok(T::default()),
                Some(v) => v
                    .try_into()
                    .map_err(|e: toml::de::Error| ConfigError::Parse {
                        path: path.to_path_buf(),
                        message: format!("[{key}]: {}", e.message()),
                    }),
            }
        }
        let pipeline: PipelineSection = section(&mut root, "pipeline", path)?;
        let frames: FramesSection = section(&mut root, "frames", path)?;
        let mut producer: ProducerSection = section(&mut root, "producer", path)?;
        let base_dir = path.parent().unwrap_or(Path::new("."));
        producer.image_dir = producer.image_dir.map(|d| base_dir.join(d));
        let (hub_raw, hub_supervision) = match root.remove("hub") {
            None => return Err(ConfigError::Invalid {
                path: p.clone(),
                field: "hub".into(),
                message:
                    "missing [hub] table; add one with `preset = \"demo\"` (or a [hub.model] table)"
                        .into(),
            }),
            Some(toml::Value::Table(mut t)) => {
                let supervision = Supervision::take(&mut t, "hub", path)?;
                let raw: HubSectionRaw = toml::Value::Table(t)
                    .try_into()
                    .map_err(|e: toml::de::Error| parse_err(format!("[hub]: {}", e.message())))?;
                (raw, supervision)
            }
            Some(_) => return Err(parse_err("`hub` must be a table".into())),
        };
        let model = resolve_model(&hub_raw.preset, &hub_raw.model, path)?;
        let vae = match &hub_raw.vae {
            None => None,
            Some(over) => Some(resolve_vae(&hub_raw.preset, over, path)?),
        };
        let base = path.parent().unwrap_or(Path::new("."));
        let hub = HubSection {
            source: hub_raw.source,
            preset: hub_raw.preset,
            text_len: hub_raw.text_len,
            cores: hub_raw.cores,
            weights: hub_raw
                .weights
                .map(OneOrMany::into_vec)
                .unwrap_or_default()
                .into_iter()
                .map(|p| base.join(p))
                .collect(),
            prompts: hub_raw.prompts.map(|p| base.join(p)),
            seed: hub_raw.seed,
            threads: hub_raw.threads,
            precision: hub_raw.precision,
            prompt_cache: hub_raw.prompt_cache,
            supervision: hub_supervision,
            model,
            vae,
            vae_weights: hub_raw.vae_weights.map(|p| base.join(p)),
        };
        let heads = match root.remove("heads") {
            None => Vec::new(),
            Some(toml::Value::Table(t)) => t
                .into_iter()
                .map(|(name, v)| head_entry(name, v, path))
                .collect::<Result<Vec<_>, _>>()?,
            Some(_) => {
                return Err(parse_err(
                    "`heads` must be a table of [heads.NAME] tables".into(),
                ))
            }
        };
        let cfg = Self {
            path: p,
            pipeline,
            frames,
            producer,
            hub,
            heads,
        };
        cfg.check()?;
        Ok(cfg)
    }

    fn invalid(&self, field: &str, message: impl Into<String>) -> ConfigError {
        ConfigError::Invalid {
            path: self.path.clone(),
            field: field.into(),
            message: message.into(),
        }
    }

    fn check(&self) -> Result<(), ConfigError> {
        let pl = &self.pipeline;
        services::ServiceNames::new(&pl.namespace)
            .map_err(|e| self.invalid("pipeline.namespace", e.to_string()))?;
        if !(pl.rate_hz.is_finite() && pl.rate_hz > 0.0 && pl.rate_hz <= 100_000.0) {
            return Err(self.invalid(
                "pipeline.rate_hz",
                format!("{} is not a rate in (0, 100000] Hz", pl.rate_hz),
            ));
        }
        if let Some(d) = pl.duration_s {
            if !(d.is_finite() && d > 0.0) {
                return Err(self.invalid(
                    "pipeline.duration_s",
                    format!("{d} is not a positive duration"),
                ));
            }
        }
        if self.frame_count() == 0 {
            return Err(self.invalid("pipeline.frames", "0 frames: publish at least one"));
        }
        for (field, v) in [
            ("pipeline.ready_timeout_s", pl.ready_timeout_s),
            ("pipeline.drain_timeout_s", pl.drain_timeout_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(self.invalid(field, format!("{v} is not a positive number of seconds")));
            }
        }
        if self.hub.prompt_cache == 0 {
            return Err(self.invalid(
                "hub.prompt_cache",
                "0: keep at least the current prompt's context",
            ));
        }
        if self.producer.prompt.is_some() && self.producer.task.is_some() {
            return Err(self.invalid(
                "producer.task",
                "give `prompt` (the whole string) or `task` (put into `prompt_template`), not both",
            ));
        }
        if !self.producer.prompt_template.contains("{task}") {
            return Err(self.invalid(
                "producer.prompt_template",
                format!(
                    "{:?} has no {{task}} to put the task in",
                    self.producer.prompt_template
                ),
            ));
        }
        let m = &self.hub.model;
        for (field, v) in [
            ("dim", m.dim),
            ("ffn_dim", m.ffn_dim),
            ("num_heads", m.num_heads),
            ("head_dim", m.head_dim),
            ("num_layers", m.num_layers),
            ("in_dim", m.in_dim),
            ("text_dim", m.text_dim),
            ("freq_dim", m.freq_dim),
        ] {
            if v == 0 {
                return Err(self.invalid(&format!("hub.model.{field}"), "must be at least 1"));
            }
        }
        if m.num_heads * m.head_dim != m.dim {
            return Err(self.invalid(
                "hub.model.num_heads",
                format!(
                    "num_heads x head_dim = {} x {} must equal dim = {}",
                    m.num_heads, m.head_dim, m.dim
                ),
            ));
        }
        if !m.freq_dim.is_multiple_of(2) {
            return Err(self.invalid(
                "hub.model.freq_dim",
                format!("{} must be even (cos and sin halves)", m.freq_dim),
            ));
        }
        rope3d_split(m.head_dim as u32)
            .map_err(|e| self.invalid("hub.model.head_dim", e.to_string()))?;
        if !(m.eps > 0.0 && m.rope_theta > 0.0) {
            return Err(self.invalid("hub.model.eps", "eps and rope_theta must be positive"));
        }
        if m.proprio_dim > shm_types::MAX_PROPRIO {
            return Err(self.invalid(
                "hub.model.proprio_dim",
                format!(
                    "{} exceeds the {} values a frame header carries",
                    m.proprio_dim,
                    shm_types::MAX_PROPRIO
                ),
            ));
        }
        if m.patch.contains(&0) {
            return Err(self.invalid("hub.model.patch", "patch sizes must be at least 1"));
        }
        for (i, (&s, &p)) in self
            .frames
            .latent_size
            .iter()
            .zip(m.patch.iter())
            .enumerate()
        {
            if s == 0 || !(s as usize).is_multiple_of(p) {
                return Err(self.invalid(
                    "frames.latent_size",
                    format!("{:?}: axis {i} ({s}) must be a positive multiple of the patch size {p} (hub.model.patch {:?})", self.frames.latent_size, m.patch),
                ));
            }
        }
        if let Some(v) = &self.hub.vae {
            if v.z_dim != m.in_dim {
                return Err(self.invalid(
                    "hub.vae.z_dim",
                    format!(
                        "{} latent channels, but the DiT takes in_dim = {} (hub.model.in_dim)",
                        v.z_dim, m.in_dim
                    ),
                ));
            }
            if v.dim_mult.len() != 4 || v.temporal_downsample.len() != 3 {
                return Err(self.invalid(
                    "hub.vae.dim_mult",
                    "Wan2.2's encoder has 4 stages: dim_mult takes 4 values and temporal_downsample 3",
                ));
            }
            if v.dim == 0 || v.num_res_blocks == 0 || v.dim_mult.contains(&0) {
                return Err(self.invalid(
                    "hub.vae.dim",
                    "dim, num_res_blocks and dim_mult must be at least 1",
                ));
            }
            if self.frames.latent_size[0] != 1 {
                return Err(self.invalid(
                    "frames.latent_size",
                    "the VAE encodes one conditioning frame: the latent's F must be 1",
                ));
            }
        }
        if self.heads.is_empty() {
            return Err(self.invalid(
                "heads",
                "no [heads.NAME] table: dock at least one head (e.g. kind = \"checksum\")",
            ));
        }
        for h in &self.heads {
            if let Some(p) = &h.hub_preset {
                if preset_hub_model(p).is_none() {
                    return Err(ConfigError::UnknownPreset {
                        path: self.path.clone(),
                        field: format!("heads.{}.hub_preset", h.name),
                        name: p.clone(),
                    });
                }
            }
        }
        Ok(())
    }

    /// Frames the producer publishes: `frames`, or `ceil(duration_s · rate_hz)` when a duration is set.
    pub fn frame_count(&self) -> u64 {
        match self.pipeline.duration_s {
            Some(d) => (d * self.pipeline.rate_hz).ceil() as u64,
            None => self.pipeline.frames,
        }
    }

    /// With `[hub.vae]`: the RGB8 frame size `[H, W]` (16 pixels per latent cell, DESIGN §10).
    pub fn image_size(&self) -> Option<[u32; 2]> {
        self.hub.vae.as_ref().map(|_| {
            let [_, h, w] = self.frames.latent_size;
            [h * 16, w * 16]
        })
    }

    /// The latent shape `[C_in, F, H_l, W_l]` the hub's DiT consumes (frames carry it unless the
    /// hub has a VAE; then they carry RGB8 `[H, W, 3]`).
    pub fn latent_shape(&self) -> [u32; 4] {
        let [f, h, w] = self.frames.latent_size;
        [self.hub.model.in_dim as u32, f, h, w]
    }

    /// Rows of the context section: L_t prompt rows plus the proprio row (when proprio_dim > 0).
    pub fn context_rows(&self) -> u32 {
        self.hub.text_len + u32::from(self.hub.model.proprio_dim > 0)
    }

    /// The KV shape a hub with `model` publishes for this pipeline's frames.
    pub fn kv_shape_for(&self, model: &HubModelConfig) -> Result<KvShape, ConfigError> {
        let [f, h, w] = self.frames.latent_size;
        let grid = [
            f / model.patch[0] as u32,
            h / model.patch[1] as u32,
            w / model.patch[2] as u32,
        ];
        let rope_split = rope3d_split(model.head_dim as u32)
            .map_err(|e| self.invalid("hub.model.head_dim", e.to_string()))?;
        Ok(KvShape {
            num_layers: model.num_layers as u32,
            grid,
            num_heads: model.num_heads as u32,
            head_dim: model.head_dim as u32,
            rope_split,
            rope_theta: model.rope_theta,
            context_rows: self.hub.text_len + u32::from(model.proprio_dim > 0),
            text_dim: model.text_dim as u32,
        })
    }

    /// The KV shape the pipeline's hub publishes.
    pub fn hub_kv_shape(&self) -> Result<KvShape, ConfigError> {
        self.kv_shape_for(&self.hub.model)
    }

    /// The KV shape head `name` expects (its `hub_preset`, else the pipeline's hub).
    pub fn head_expected_kv_shape(&self, head: &HeadEntry) -> Result<KvShape, ConfigError> {
        match &head.hub_preset {
            None => self.hub_kv_shape(),
            Some(p) => {
                let model = preset_hub_model(p).ok_or_else(|| ConfigError::UnknownPreset {
                    path: self.path.clone(),
                    field: format!("heads.{}.hub_preset", head.name),
                    name: p.clone(),
                })?;
                self.kv_shape_for(&model)
            }
        }
    }

    pub fn head(&self, name: &str) -> Option<&HeadEntry> {
        self.heads.iter().find(|h| h.name == name)
    }

    /// Checks that every configured core exists among `available` (the cores this process may use).
    pub fn check_cores(&self, available: &[usize]) -> Result<(), ConfigError> {
        let mut lists: Vec<(String, &Vec<usize>)> = Vec::new();
        if let Some(c) = &self.producer.cores {
            lists.push(("producer.cores".into(), c));
        }
        if let Some(c) = &self.hub.cores {
            lists.push(("hub.cores".into(), c));
        }
        for h in &self.heads {
            if let Some(c) = &h.cores {
                lists.push((format!("heads.{}.cores", h.name), c));
            }
        }
        for (field, cores) in lists {
            if cores.is_empty() {
                return Err(self.invalid(
                    &field,
                    "empty core list: name at least one core or leave the key out",
                ));
            }
            if let Some(bad) = cores.iter().find(|c| !available.contains(c)) {
                return Err(self.invalid(
                    &field,
                    format!("core {bad} does not exist here; available cores: {available:?}"),
                ));
            }
        }
        Ok(())
    }
}

/// The `[hub]` table of a model file and its `preset` key (other tables are ignored), for the
/// loaders below.
/// A TOML file's root table.
fn read_root(path: &Path) -> Result<toml::Table, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    text.parse()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })
}

fn read_hub_table(path: &Path) -> Result<(Option<String>, Option<toml::Table>), ConfigError> {
    let mut root = read_root(path)?;
    let hub = match root.remove("hub") {
        Some(toml::Value::Table(t)) => Some(t),
        _ => None,
    };
    let preset = hub
        .as_ref()
        .and_then(|h| h.get("preset"))
        .and_then(|p| p.as_str())
        .map(str::to_string);
    Ok((preset, hub))
}

/// The `[hub.model]` of a model file (a preset file, or any file with a `[hub]` table holding a
/// `preset` key and/or a `[hub.model]` table); other tables are ignored. For `hub-worker once`.
pub fn load_hub_model(path: &Path) -> Result<HubModelConfig, ConfigError> {
    let (preset, hub) = read_hub_table(path)?;
    let model = hub
        .as_ref()
        .and_then(|h| h.get("model"))
        .and_then(|m| m.as_table())
        .cloned();
    resolve_model(&preset, &model, path)
}

/// `[hub] precision` of a pipeline or model file (`bf16` when unset), for `hub-worker once`.
pub fn load_hub_precision(path: &Path) -> Result<Precision, ConfigError> {
    let (_, hub) = read_hub_table(path)?;
    match hub.as_ref().and_then(|h| h.get("precision")) {
        None => Ok(Precision::default()),
        Some(v) => v.clone().try_into().map_err(|_| ConfigError::Invalid {
            path: path.to_path_buf(),
            field: "hub.precision".into(),
            message: "must be \"bf16\" or \"f32\"".into(),
        }),
    }
}

/// `[pipeline] kv_dtype` of a pipeline or model file (`bf16` when unset), for `hub-worker once`.
pub fn load_kv_dtype(path: &Path) -> Result<KvDtype, ConfigError> {
    match read_root(path)?
        .get("pipeline")
        .and_then(|p| p.get("kv_dtype"))
    {
        None => Ok(KvDtype::default()),
        Some(v) => v.clone().try_into().map_err(|_| ConfigError::Invalid {
            path: path.to_path_buf(),
            field: "pipeline.kv_dtype".into(),
            message: "must be \"bf16\" or \"f32\"".into(),
        }),
    }
}

fn resolve_model(
    preset: &Option<String>,
    inline: &Option<toml::Table>,
    path: &Path,
) -> Result<HubModelConfig, ConfigError> {
    let mut table = match preset {
        None => toml::Table::new(),
        Some(name) => {
            let t = preset_table(name).ok_or_else(|| ConfigError::UnknownPreset {
                path: path.to_path_buf(),
                field: "hub.preset".into(),
                name: name.clone(),
            })?;
            match t.get("hub").and_then(|h| h.get("model")) {
                Some(toml::Value::Table(m)) => m.clone(),
                _ => toml::Table::new(),
            }
        }
    };
    if let Some(over) = inline {
        for (k, v) in over {
            table.insert(k.clone(), v.clone());
        }
    }
    if table.is_empty() {
        return Err(ConfigError::Invalid {
            path: path.to_path_buf(),
            field: "hub.model".into(),
            message: "no model shape: set `preset = \"paper\" | \"demo\" | \"tiny\"` in [hub] or give a full [hub.model] table".into(),
        });
    }
    toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            path: path.to_path_buf(),
            message: format!("[hub.model]: {}", e.message()),
        })
}

/// The `[hub.vae]` of a model file (preset values under an inline `[hub.vae]` table), if it has
/// one. For `hub-worker once`.
pub fn load_hub_vae(path: &Path) -> Result<Option<VaeConfig>, ConfigError> {
    let (preset, hub) = read_hub_table(path)?;
    match hub
        .as_ref()
        .and_then(|h| h.get("vae"))
        .and_then(|v| v.as_table())
    {
        None => Ok(None),
        Some(over) => resolve_vae(&preset, over, path).map(Some),
    }
}

fn resolve_vae(
    preset: &Option<String>,
    over: &toml::Table,
    path: &Path,
) -> Result<VaeConfig, ConfigError> {
    let mut table = preset
        .as_deref()
        .and_then(preset_table)
        .and_then(|t| t.get("hub")?.get("vae")?.as_table().cloned())
        .unwrap_or_default();
    for (k, v) in over {
        table.insert(k.clone(), v.clone());
    }
    toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| ConfigError::Parse {
            path: path.to_path_buf(),
            message: format!(
                "[hub.vae]: {} (keys: dim, z_dim, dim_mult, num_res_blocks, temporal_downsample; an empty table takes the preset's)",
                e.message()
            ),
        })
}

fn head_entry(name: String, v: toml::Value, path: &Path) -> Result<HeadEntry, ConfigError> {
    let invalid = |field: String, message: String| ConfigError::Invalid {
        path: path.to_path_buf(),
        field,
        message,
    };
    services::check_head_name(&name)
        .map_err(|e| invalid(format!("heads.{name}"), e.to_string()))?;
    let toml::Value::Table(mut table) = v else {
        return Err(invalid(format!("heads.{name}"), "must be a table".into()));
    };
    let kind = match table.remove("kind") {
        Some(toml::Value::String(k)) => k,
        Some(_) => {
            return Err(invalid(
                format!("heads.{name}.kind"),
                "must be a string".into(),
            ))
        }
        None => {
            return Err(invalid(
                format!("heads.{name}.kind"),
                "missing: every head needs a kind (\"checksum\", \"action\", ...)".into(),
            ))
        }
    };
    let cores = match table.remove("cores") {
        None => None,
        Some(v) => Some(
            v.try_into::<Vec<usize>>()
                .map_err(|e| invalid(format!("heads.{name}.cores"), e.message().to_string()))?,
        ),
    };
    let hub_preset = match table.remove("hub_preset") {
        None => None,
        Some(toml::Value::String(s)) => Some(s),
        Some(_) => {
            return Err(invalid(
                format!("heads.{name}.hub_preset"),
                "must be a string".into(),
            ))
        }
    };
    let supervision = Supervision::take(&mut table, &format!("heads.{name}"), path)?;
    let test_delay_ms = match table.remove("test_delay_ms") {
        None => 0.0,
        Some(toml::Value::Float(f)) if f.is_finite() && (0.0..=60_000.0).contains(&f) => f,
        Some(toml::Value::Integer(n)) if (0..=60_000).contains(&n) => n as f64,
        Some(other) => {
            return Err(invalid(
                format!("heads.{name}.test_delay_ms"),
                format!("{other} is not a delay in [0, 60000] ms"),
            ))
        }
    };
    let precision = match table.remove("precision") {
        None => Precision::default(),
        Some(v) => v.try_into::<Precision>().map_err(|_| {
            invalid(
                format!("heads.{name}.precision"),
                "must be \"bf16\" or \"f32\"".into(),
            )
        })?,
    };
    let command = match table.remove("command") {
        None => None,
        Some(toml::Value::Array(a)) if !a.is_empty() && a.iter().all(|v| v.is_str()) => {
            let base = path.parent().unwrap_or(Path::new("."));
            let mut argv: Vec<String> = a
                .iter()
                .filter_map(|v| v.as_str().map(str::to_string))
                .collect();
            let program = Path::new(&argv[0]);
            if program.is_relative() && argv[0].contains('/') {
                argv[0] = base.join(program).display().to_string();
            }
            Some(argv)
        }
        Some(other) => {
            return Err(invalid(
                format!("heads.{name}.command"),
                format!(
                    "{other} is not a non-empty array of strings (the program, then its arguments)"
                ),
            ))
        }
    };
    let accept_synthetic = match table.remove("accept_synthetic") {
        None => false,
        Some(toml::Value::Boolean(b)) => b,
        Some(other) => {
            return Err(invalid(
                format!("heads.{name}.accept_synthetic"),
                format!("{other} is not true or false"),
            ))
        }
    };
    if let Some(p) = table.remove("preset") {
        let toml::Value::String(p) = p else {
            return Err(invalid(
                format!("heads.{name}.preset"),
                "must be a string".into(),
            ));
        };
        let preset = preset_table(&p).ok_or_else(|| ConfigError::UnknownPreset {
            path: path.to_path_buf(),
            field: format!("heads.{name}.preset"),
            name: p.clone(),
        })?;
        let Some(toml::Value::Table(base)) =
            preset.get("heads").and_then(|h| h.get(&kind)).cloned()
        else {
            return Err(invalid(
                format!("heads.{name}.preset"),
                format!("preset {p:?} has no [heads.{kind}] table"),
            ));
        };
        let mut merged = base;
        for (k, v) in table {
            merged.insert(k, v);
        }
        table = merged;
    }
    Ok(HeadEntry {
        name,
        kind,
        cores,
        hub_preset,
        supervision,
        test_delay_ms,
        precision,
        accept_synthetic,
        command,
        table,
        base_dir: path.parent().unwrap_or(Path::new(".")).to_path_buf(),
    })
}

/// The process names of a pipeline: `producer`, `hub`, `head-<name>`.
pub fn head_process_name(head: &str) -> String {
    format!("head-{head}")
}

/// Default core placement on `available` cores: the hub gets the last core (it computes the most),
/// heads are spread round-robin from the first, the producer shares the first.
pub fn default_cores(available: &[usize], role: CoreRole) -> Vec<usize> {
    let n = available.len().max(1);
    let pick = |i: usize| vec![available.get(i % n).copied().unwrap_or(0)];
    match role {
        CoreRole::Producer => pick(0),
        CoreRole::Hub => pick(n - 1),
        CoreRole::Head(i) => pick(i),
    }
}

/// Which process a core placement is for.
#[derive(Debug, Clone, Copy)]
pub enum CoreRole {
    Producer,
    Hub,
    /// The i-th configured head.
    Head(usize),
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<PipelineConfig, ConfigError> {
        PipelineConfig::parse(text, Path::new("test.toml"))
    }

    const MIN: &str = r#"
[hub]
source = "synthetic"
preset = "tiny"
[heads.a]
kind = "checksum"
"#;

    #[test]
    fn presets_match_the_design() {
        let paper = preset_hub_model("paper").unwrap();
        assert_eq!(
            paper,
            HubModelConfig {
                dim: 3072,
                ffn_dim: 14336,
                num_heads: 24,
                head_dim: 128,
                num_layers: 30,
                in_dim: 48,
                patch: [1, 2, 2],
                text_dim: 4096,
                freq_dim: 256,
                eps: 1e-6,
                proprio_dim: 8,
                rope_theta: 10000.0,
            }
        );
        let demo = preset_hub_model("demo").unwrap();
        assert_eq!(
            (
                demo.num_layers,
                demo.dim,
                demo.num_heads,
                demo.head_dim,
                demo.ffn_dim,
                demo.text_dim
            ),
            (30, 128, 4, 32, 512, 128)
        );
        assert!(preset_hub_model("tiny").is_some());
    }

    #[test]
    fn paper_shape_has_98_tokens() {
        let cfg = parse(&MIN.replace("tiny", "paper")).unwrap();
        let s = cfg.hub_kv_shape().unwrap();
        assert_eq!(s.num_tokens(), 98);
        assert_eq!(s.grid, [1, 7, 14]);
        assert_eq!(s.kv_dim(), 3072);
        assert_eq!(s.context_rows, 129);
        assert_eq!(cfg.latent_shape(), [48, 1, 14, 28]);
    }

    #[test]
    fn inline_model_keys_override_the_preset() {
        let cfg = parse(&format!("{MIN}\n[hub.model]\nnum_layers = 5\n")).unwrap();
        assert_eq!(cfg.hub.model.num_layers, 5);
        assert_eq!(cfg.hub.model.dim, preset_hub_model("tiny").unwrap().dim);
    }

    #[test]
    fn errors_name_the_field() {
        let e = parse(&format!("{MIN}\n[pipeline]\nframez = 3\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("framez"), "{e}");
        let e = parse(&format!("{MIN}\n[hub.model]\nlayers = 3\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("layers"), "{e}");
        let e = parse("[hub]\npreset = \"huge\"\n[heads.a]\nkind = \"checksum\"\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("huge") && e.contains("hub.preset"), "{e}");
        let e = parse("[hub]\npreset = \"tiny\"\n").unwrap_err().to_string();
        assert!(e.contains("dock at least one head"), "{e}");
        let e = parse("[hub]\npreset = \"tiny\"\n[heads.a]\ncores = [0]\n")
            .unwrap_err()
            .to_string();
        assert!(e.contains("heads.a.kind"), "{e}");
        let e = parse(&format!("{MIN}\n[hub.model]\nhead_dim = 40\ndim = 80\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("head_dim 40"), "{e}");
        let e = parse(&format!("{MIN}\n[frames]\nlatent_size = [1, 3, 4]\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("frames.latent_size"), "{e}");
        let e = parse(&format!("{MIN}\n[pipeline]\nrate_hz = 0.0\n"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("pipeline.rate_hz"), "{e}");
        let e = parse(&format!("{MIN}\n[oops]\n")).unwrap_err().to_string();
        assert!(e.contains("oops"), "{e}");
    }

    #[test]
    fn cores_are_checked_against_the_machine() {
        let cfg =
            parse(&MIN.replace("kind = \"checksum\"", "kind = \"checksum\"\ncores = [7]")).unwrap();
        let e = cfg.check_cores(&[0, 1]).unwrap_err().to_string();
        assert!(e.contains("heads.a.cores") && e.contains("core 7"), "{e}");
        assert!(parse(MIN).unwrap().check_cores(&[0, 1]).is_ok());
    }

    #[test]
    fn supervision_keys_parse_and_are_checked() {
        let cfg = parse(&MIN.replace(
            "kind = \"checksum\"",
            "kind = \"checksum\"\nrestart = \"on-failure\"\nmax_restarts = 5\nrestart_backoff_s = 0.5\ntest_delay_ms = 20",
        ))
        .unwrap();
        let h = cfg.head("a").unwrap();
        assert_eq!(h.supervision.restart, Restart::OnFailure);
        assert_eq!(h.supervision.max_restarts, 5);
        assert_eq!(h.test_delay_ms, 20.0);
        assert!(
            !h.table.contains_key("restart"),
            "supervision keys are not the head's"
        );
        assert_eq!(h.supervision.backoff(1).as_secs_f64(), 0.5);
        assert_eq!(h.supervision.backoff(3).as_secs_f64(), 2.0);
        assert_eq!(
            h.supervision.backoff(40).as_secs_f64(),
            Supervision::MAX_BACKOFF_S
        );
        assert_eq!(cfg.hub.supervision, Supervision::default());
        let cfg = parse(&MIN.replace(
            "preset = \"tiny\"",
            "preset = \"tiny\"\nrestart = \"always\"",
        ))
        .unwrap();
        assert_eq!(cfg.hub.supervision.restart, Restart::Always);
        for (bad, field) in [
            ("restart = \"sometimes\"", "heads.a.restart"),
            ("max_restarts = -1", "heads.a.max_restarts"),
            ("restart_backoff_s = -2.0", "heads.a.restart_backoff_s"),
            ("test_delay_ms = \"slow\"", "heads.a.test_delay_ms"),
        ] {
            let e = parse(&MIN.replace(
                "kind = \"checksum\"",
                &format!("kind = \"checksum\"\n{bad}"),
            ))
            .unwrap_err()
            .to_string();
            assert!(e.contains(field), "{bad}: {e}");
        }
        let e = parse(&MIN.replace("preset = \"tiny\"", "preset = \"tiny\"\nrestart = 1"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("hub.restart"), "{e}");
    }

    #[test]
    fn duration_sets_the_frame_count() {
        let cfg = parse(&format!(
            "{MIN}\n[pipeline]\nduration_s = 2.05\nrate_hz = 10.0\n"
        ))
        .unwrap();
        assert_eq!(cfg.frame_count(), 21);
    }

    #[test]
    fn head_can_expect_another_hub() {
        let cfg = parse(&MIN.replace(
            "kind = \"checksum\"",
            "kind = \"checksum\"\nhub_preset = \"demo\"",
        ))
        .unwrap();
        let head = cfg.head("a").unwrap();
        let expected = cfg.head_expected_kv_shape(head).unwrap();
        assert_ne!(
            expected.fingerprint(),
            cfg.hub_kv_shape().unwrap().fingerprint()
        );
        assert_eq!(expected.num_layers, 30);
    }

    #[test]
    fn default_cores_fit_two_cores() {
        let two = [0, 1];
        assert_eq!(default_cores(&two, CoreRole::Hub), vec![1]);
        assert_eq!(default_cores(&two, CoreRole::Producer), vec![0]);
        assert_eq!(default_cores(&two, CoreRole::Head(0)), vec![0]);
        assert_eq!(default_cores(&two, CoreRole::Head(1)), vec![1]);
        assert_eq!(default_cores(&[3], CoreRole::Hub), vec![3]);
    }
}
