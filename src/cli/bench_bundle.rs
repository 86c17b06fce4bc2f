//! `videovla bench make-bundle`: an all-zero bundle with the real names and shapes of a config's
//! three networks (DiT, T5 encoder, VAE), written as sparse safetensors files (no bytes on disk),
//! so `bench predict` can time the 5B model where its weights are not available.

use super::GlobalOpts;
use anyhow::{Context, Result};
use clap::Args;
use std::path::{Path, PathBuf};
use videovla::config::Config;
use videovla::models::synthetic::{record_shapes, write_sparse_safetensors};
use videovla::models::t5::{T5Config, T5Encoder};
use videovla::models::transformer::expected_shapes;
use videovla::models::vae::{AutoencoderKLCogVideoX, VaeConfig};

/// The tokenizer and norm stats the synthetic bundle borrows (token ids stay below any T5 vocab).
const TINY_BUNDLE: &str = "assets/tiny-videovla";

#[derive(Args, Debug)]
pub struct MakeBundleArgs {
    /// Config (preset or JSON file) whose DiT, text and VAE sizes the bundle gets.
    #[arg(long, default_value = "videovla-5b")]
    pub config: String,
    /// Output directory (created; refused if it already holds a bundle).
    #[arg(long)]
    pub out: PathBuf,
    /// Stored dtype of the zero weights: bf16 or f32.
    #[arg(long, default_value = "bf16")]
    pub dtype: String,
}

/// T5 encoder shapes for the config's text encoder: the real v1.1-XXL one at 4096 wide.
fn text_config(cfg: &Config) -> Result<T5Config> {
    let xxl = T5Config::v1_1_xxl();
    anyhow::ensure!(
        cfg.text.embed_dim == xxl.d_model,
        "make-bundle knows the T5-v1.1-XXL encoder (width {}); config text.embed_dim is {}",
        xxl.d_model,
        cfg.text.embed_dim
    );
    Ok(xxl)
}

/// VAE shapes: diffusers' `AutoencoderKLCogVideoX` defaults (the CogVideoX-2B/5B VAE).
fn vae_config(cfg: &Config) -> Result<VaeConfig> {
    let v = VaeConfig {
        scaling_factor: cfg.vae.scaling_factor,
        ..VaeConfig::default()
    };
    anyhow::ensure!(
        (v.latent_channels, v.spatial_factor()) == (cfg.vae.latent_channels, cfg.vae.spatial_compression),
        "make-bundle knows the CogVideoX VAE ({} latent channels, x{}); the config asks for {} channels, x{}",
        v.latent_channels,
        v.spatial_factor(),
        cfg.vae.latent_channels,
        cfg.vae.spatial_compression
    );
    Ok(v)
}

fn write_json(path: &Path, v: &impl serde::Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(v)? + "\n";
    videovla::util::fs::write_atomic(path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

pub fn run(_: &GlobalOpts, a: MakeBundleArgs) -> Result<()> {
    let dtype = match a.dtype.as_str() {
        "bf16" => "BF16",
        "f32" => "F32",
        other => anyhow::bail!("--dtype {other}: expected bf16 or f32"),
    };
    let cfg = Config::load(&a.config, &[]).with_context(|| format!("config {}", a.config))?;
    let out = &a.out;
    anyhow::ensure!(
        !out.join(videovla::bundle::CONFIG_FILE).exists(),
        "{} already holds a bundle",
        out.display()
    );
    let tiny = Path::new(TINY_BUNDLE);
    for d in ["text_encoder", "vae", "tokenizer"] {
        std::fs::create_dir_all(out.join(d))
            .with_context(|| format!("creating {}", out.join(d).display()))?;
    }
    let t5 = text_config(&cfg)?;
    let vae = vae_config(&cfg)?;
    let t5_shapes = record_shapes(|vb| T5Encoder::new(&t5, vb))?;
    let vae_shapes = record_shapes(|vb| AutoencoderKLCogVideoX::new(&vae, vb))?;
    let dit_shapes = expected_shapes(&cfg.model);
    let mut total = 0u64;
    total += write_sparse_safetensors(&out.join("model.safetensors"), &dit_shapes, dtype)?;
    total += write_sparse_safetensors(
        &out.join("text_encoder/model.safetensors"),
        &t5_shapes,
        dtype,
    )?;
    total += write_sparse_safetensors(
        &out.join("vae/diffusion_pytorch_model.safetensors"),
        &vae_shapes,
        dtype,
    )?;
    write_json(&out.join("text_encoder/config.json"), &t5)?;
    write_json(&out.join("vae/config.json"), &vae)?;
    for f in ["tokenizer/spiece.model", videovla::bundle::NORM_STATS_FILE] {
        std::fs::copy(tiny.join(f), out.join(f)).with_context(|| {
            format!(
                "copying {} (run from the repository root)",
                tiny.join(f).display()
            )
        })?;
    }
    let mut bundle_cfg = cfg.clone();
    bundle_cfg.vae.source = Some("vae".into());
    bundle_cfg.text.source = Some("text_encoder".into());
    bundle_cfg.text.tokenizer = Some("tokenizer/spiece.model".into());
    write_json(&out.join(videovla::bundle::CONFIG_FILE), &bundle_cfg)?;
    let params = |m: &std::collections::BTreeMap<String, Vec<usize>>| -> f64 {
        m.values()
            .map(|s| s.iter().product::<usize>() as f64)
            .sum::<f64>()
            / 1e9
    };
    println!(
        "wrote {} (zero {}: DiT {:.2} B, T5 {:.2} B, VAE {:.3} B parameters; {:.1} GiB sparse)",
        out.display(),
        a.dtype,
        params(&dit_shapes),
        params(&t5_shapes),
        params(&vae_shapes),
        total as f64 / (1u64 << 30) as f64
    );
    Ok(())
}
