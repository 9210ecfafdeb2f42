//! `wamctl convert vae`: the Wan2.2 VAE as published (`Wan2.2_VAE.pth`: a torch pickle of the
//! whole VAE's flat state dict; DiffSynth's `Wan2.2_VAE.safetensors`, possibly under `model.`;
//! diffusers' `vae/` directory) into one safetensors file of what the encoder reads, in native
//! names: `encoder.*`, `conv1.*` and, where the source has them, `latents_mean` / `latents_std`.
//! The decoder (`decoder.*`, `conv2.*`) is left out: the runtime only encodes.

use super::{describe, write_tensors};
use anyhow::{bail, Result};
use std::path::Path;

pub fn convert(input: &Path, out: &Path) -> Result<()> {
    let c = checkpoint::published::open_vae(input)?;
    println!("read {}: {}", input.display(), describe(&c));
    let mut keep = Vec::new();
    let mut left = 0usize;
    for n in c.names() {
        if n.starts_with("encoder.")
            || n.starts_with("conv1.")
            || n == "latents_mean"
            || n == "latents_std"
        {
            keep.push((n.to_string(), n.to_string()));
        } else {
            left += 1;
        }
    }
    if !keep.iter().any(|(n, _)| n.starts_with("encoder.")) {
        bail!(
            "{}: no encoder.* tensors (in native, model.-prefixed or diffusers names): not a Wan2.2 VAE",
            input.display()
        );
    }
    write_tensors(&c, &keep, out)?;
    if left > 0 {
        println!("left out: {left} decoder tensors (decoder.*, conv2.*: the runtime only encodes)");
    }
    if !keep.iter().any(|(n, _)| n == "latents_mean") {
        println!("note: no latents_mean / latents_std in the source: the hub applies Wan2.2's built-in statistics (docs/design.md §10)");
    }
    Ok(())
}
