//! `videovla component vae-encode` / `vae-decode`: the CogVideoX 3D causal VAE.
//!
//! vae-encode: input `sample` [B,3,T,H,W] in [-1,1] (T = 4k+1, H and W multiples of 8); outputs
//! `latent_mean`, `latent_logvar` [B,16,(T-1)/4+1,H/8,W/8] (unscaled; diffusion latents are
//! `sample * scaling_factor`). With `--sample-seed S` also `latent_sample` (mean + std·noise).
//!
//! vae-decode: input `z` [B,16,T',h,w] (unscaled: divide diffusion latents by scaling_factor);
//! output `sample` [B,3,T,8h,8w].

use super::{ComponentIo, GlobalOpts};
use anyhow::{Context, Result};
use candle_core::Tensor;
use clap::Args;
use std::collections::HashMap;
use videovla::models::vae::{AutoencoderKLCogVideoX, Tiling};

/// Spatial tiling options (upstream `enable_tiling`).
#[derive(Args, Debug, Clone)]
pub struct TilingOpts {
    /// Process the frames in overlapping, blended spatial tiles (upstream `enable_tiling`).
    #[arg(long)]
    pub vae_tiling: bool,
    /// Tile height in pixels (default: config sample_height / 2).
    #[arg(long, requires = "vae_tiling")]
    pub tile_height: Option<usize>,
    /// Tile width in pixels (default: config sample_width / 2).
    #[arg(long, requires = "vae_tiling")]
    pub tile_width: Option<usize>,
    /// Vertical overlap fraction (default 1/6).
    #[arg(long, requires = "vae_tiling")]
    pub tile_overlap_height: Option<f64>,
    /// Horizontal overlap fraction (default 1/5).
    #[arg(long, requires = "vae_tiling")]
    pub tile_overlap_width: Option<f64>,
}

impl TilingOpts {
    pub fn apply(&self, vae: &mut AutoencoderKLCogVideoX) -> Result<()> {
        if !self.vae_tiling {
            return Ok(());
        }
        let d = Tiling::from_config(&vae.cfg);
        let t = Tiling {
            tile_sample_min_height: self.tile_height.unwrap_or(d.tile_sample_min_height),
            tile_sample_min_width: self.tile_width.unwrap_or(d.tile_sample_min_width),
            tile_overlap_factor_height: self
                .tile_overlap_height
                .unwrap_or(d.tile_overlap_factor_height),
            tile_overlap_factor_width: self
                .tile_overlap_width
                .unwrap_or(d.tile_overlap_factor_width),
        };
        vae.set_tiling(Some(t)).context("--vae-tiling")?;
        Ok(())
    }
}

#[derive(Args, Debug)]
pub struct VaeEncodeArgs {
    #[command(flatten)]
    pub io: ComponentIo,
    #[command(flatten)]
    pub tiling: TilingOpts,
    /// Also write `latent_sample` = mean + std·noise, noise from this seed.
    #[arg(long)]
    pub sample_seed: Option<u64>,
}

#[derive(Args, Debug)]
pub struct VaeDecodeArgs {
    #[command(flatten)]
    pub io: ComponentIo,
    #[command(flatten)]
    pub tiling: TilingOpts,
}

fn load(g: &GlobalOpts, io: &ComponentIo, tiling: &TilingOpts) -> Result<AutoencoderKLCogVideoX> {
    let rt = g.runtime()?;
    let mut vae = AutoencoderKLCogVideoX::load(&io.model, rt.dtype, &rt.device)
        .with_context(|| format!("loading VAE {}", io.model.display()))?;
    tiling.apply(&mut vae)?;
    Ok(vae)
}

fn input(io: &ComponentIo, name: &str) -> Result<Tensor> {
    let mut m = candle_core::safetensors::load(&io.input, &candle_core::Device::Cpu)
        .with_context(|| format!("reading inputs {}", io.input.display()))?;
    m.remove(name).with_context(|| {
        let mut have: Vec<_> = m.keys().cloned().collect();
        have.sort();
        format!(
            "{}: input tensor `{name}` is missing (found: {})",
            io.input.display(),
            have.join(", ")
        )
    })
}

fn write(io: &ComponentIo, t: HashMap<String, Tensor>) -> Result<()> {
    let t = t
        .into_iter()
        .map(|(k, v)| Ok((k, v.to_device(&candle_core::Device::Cpu)?)))
        .collect::<Result<HashMap<_, _>>>()?;
    videovla::util::fs::write_safetensors(&io.output, &t)
        .with_context(|| format!("writing {}", io.output.display()))
}

pub fn run_encode(g: &GlobalOpts, a: VaeEncodeArgs) -> Result<()> {
    let vae = load(g, &a.io, &a.tiling)?;
    let x = input(&a.io, "sample")?;
    let t0 = std::time::Instant::now();
    let post = vae
        .encode(&x)
        .with_context(|| format!("encoding {}", a.io.input.display()))?;
    tracing::info!(
        "vae-encode {:?} -> {:?} in {:.2?}",
        x.dims(),
        post.mean.dims(),
        t0.elapsed()
    );
    let mut out = HashMap::from([
        ("latent_mean".to_string(), post.mean.clone()),
        ("latent_logvar".to_string(), post.logvar.clone()),
    ]);
    if let Some(seed) = a.sample_seed {
        out.insert("latent_sample".to_string(), post.sample(seed)?);
    }
    write(&a.io, out)
}

pub fn run_decode(g: &GlobalOpts, a: VaeDecodeArgs) -> Result<()> {
    let vae = load(g, &a.io, &a.tiling)?;
    let z = input(&a.io, "z")?;
    let t0 = std::time::Instant::now();
    let y = vae
        .decode(&z)
        .with_context(|| format!("decoding {}", a.io.input.display()))?;
    tracing::info!(
        "vae-decode {:?} -> {:?} in {:.2?}",
        z.dims(),
        y.dims(),
        t0.elapsed()
    );
    write(&a.io, HashMap::from([("sample".to_string(), y)]))
}
