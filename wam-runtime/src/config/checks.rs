//! The checks of a parsed pipeline: every error names the key and the value.

use super::*;

impl PipelineConfig {
    pub(crate) fn invalid(&self, field: &str, message: impl Into<String>) -> ConfigError {
        ConfigError::Invalid {
            path: self.path.clone(),
            field: field.into(),
            message: message.into(),
        }
    }

    /// The encoder's output is the hub's text context: as wide as `[hub.model] text_dim`, and at
    /// most `[hub] text_len` rows.
    fn check_text_encoder(&self) -> Result<(), ConfigError> {
        if self
            .producer
            .task
            .as_deref()
            .is_some_and(|t| t.trim().is_empty())
        {
            return Err(self.invalid(
                "producer.task",
                "empty: give the instruction the robot follows (or leave `task` out for the default)",
            ));
        }
        let Some(te) = &self.text_encoder else {
            return Ok(());
        };
        let text_dim = self.hub.model.text_dim;
        if te.model.dim != text_dim {
            return Err(self.invalid(
                "text_encoder.dim",
                format!(
                    "{}: the hub's context is [hub.model] text_dim = {text_dim} wide",
                    te.model.dim
                ),
            ));
        }
        if te.model.text_len > self.hub.text_len as usize {
            return Err(self.invalid(
                "text_encoder.text_len",
                format!(
                    "{} tokens, more than the hub's [hub] text_len = {} context rows",
                    te.model.text_len, self.hub.text_len
                ),
            ));
        }
        Ok(())
    }

    pub(crate) fn check(&self) -> Result<(), ConfigError> {
        let pl = &self.pipeline;
        self.check_link()?;
        self.check_text_encoder()?;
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
            if let Some(of) = &h.shadow_of {
                let field = format!("heads.{}.shadow_of", h.name);
                match self.heads.iter().find(|o| &o.name == of) {
                    None => {
                        let names: Vec<&str> = self.heads.iter().map(|o| o.name.as_str()).collect();
                        return Err(self.invalid(
                            &field,
                            format!(
                                "{of:?} is not a head of this pipeline (heads: {})",
                                names.join(", ")
                            ),
                        ));
                    }
                    Some(o) if o.name == h.name => {
                        return Err(self.invalid(&field, "a head cannot shadow itself"));
                    }
                    Some(o) if o.shadow_of.is_some() => {
                        return Err(self.invalid(
                            &field,
                            format!("{of:?} is itself a shadow: shadow the head it shadows"),
                        ));
                    }
                    Some(_) => {}
                }
            }
        }
        if self.heads.iter().all(|h| h.shadow_of.is_some()) {
            return Err(self.invalid(
                "heads",
                "every head is a shadow: at least one must answer the producer",
            ));
        }
        Ok(())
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
        if let Some(c) = self.text_encoder.as_ref().and_then(|t| t.cores.as_ref()) {
            lists.push(("text_encoder.cores".into(), c));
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
