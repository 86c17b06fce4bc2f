//! Input embeddings of the DiT (diffusers `models/embeddings.py`): the timestep embedding
//! (`Timesteps` + `TimestepEmbedding`) and `CogVideoXPatchEmbed` (text projection, patch
//! projection and the absolute positional embedding, learned or 3D sin-cos).

use super::config::TransformerConfig;
use super::grid_cache::{Grid, PerGrid};
use super::norm::silu;
use super::sincos::sincos_pos_embed_3d;
use crate::{Error, Result};
use candle_core::{DType, Device, Module, Tensor};
use candle_nn::{Linear, VarBuilder};

/// The `[1, dim / 2]` frequencies of diffusers `get_timestep_embedding(t, dim, flip_sin_to_cos,
/// downscale_freq_shift)`.
fn timestep_freqs(dim: usize, shift: f64, device: &Device) -> Result<Tensor> {
    let half = dim / 2;
    // f32 arithmetic in upstream order: (-ln(10000) * i) / (half - shift), then exp.
    let neg_log = -(10000f64.ln()) as f32;
    let exponent: Vec<f32> = (0..half)
        .map(|i| neg_log * i as f32 / (half as f64 - shift) as f32)
        .collect();
    Ok(Tensor::from_vec(exponent, (1, half), device)?.exp()?)
}

/// `get_timestep_embedding` in f32: `[cos | sin]` when flipped (also SAT `timestep_embedding`).
fn sinusoid(t: &Tensor, freqs: &Tensor, dim: usize, flip: bool) -> Result<Tensor> {
    let t = t.to_dtype(DType::F32)?.reshape(((), 1))?;
    let arg = t.broadcast_mul(freqs)?;
    let (s, c) = (arg.sin()?, arg.cos()?);
    let emb = if flip {
        Tensor::cat(&[&c, &s], 1)?
    } else {
        Tensor::cat(&[&s, &c], 1)?
    };
    if dim % 2 == 1 {
        Ok(emb.pad_with_zeros(1, 0, 1)?)
    } else {
        Ok(emb)
    }
}

/// `time_proj` (`Timesteps(D, flip_sin_to_cos, freq_shift)`) then `time_embedding`
/// (`TimestepEmbedding`: Linear(D -> time) -> SiLU -> Linear(time -> time)).
#[derive(Debug, Clone)]
pub struct TimeEmbedding {
    linear_1: Linear,
    linear_2: Linear,
    /// `time_proj` frequencies, built once.
    freqs: Tensor,
    dim: usize,
    flip_sin_to_cos: bool,
}

impl TimeEmbedding {
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.inner_dim();
        let te = cfg.time_embed_dim;
        Ok(Self {
            linear_1: candle_nn::linear(d, te, vb.pp("linear_1"))?,
            linear_2: candle_nn::linear(te, te, vb.pp("linear_2"))?,
            freqs: timestep_freqs(d, cfg.freq_shift as f64, vb.device())?,
            dim: d,
            flip_sin_to_cos: cfg.flip_sin_to_cos,
        })
    }

    /// `[B]` timesteps -> `[B, time_embed_dim]`; the sinusoid in f32, cast to `dtype` before the
    /// MLP (as `CogVideoXTransformer3DModel.forward` casts `t_emb`).
    pub fn forward(&self, t: &Tensor, dtype: DType) -> Result<Tensor> {
        let t_emb = sinusoid(t, &self.freqs, self.dim, self.flip_sin_to_cos)?.to_dtype(dtype)?;
        Ok(self
            .linear_2
            .forward(&silu(&self.linear_1.forward(&t_emb)?)?)?)
    }
}

/// Absolute positional embedding added to `[text | video]`.
#[derive(Debug, Clone)]
enum Positional {
    /// RoPE models without `use_learned_positional_embeddings`: nothing is added.
    None,
    /// `patch_embed.pos_embedding` `[1, L + N, D]` of the configured grid (5B I2V).
    Learned(Tensor),
    /// The 2B 3D sin-cos table (zero text rows), one per latent grid.
    SinCos(PerGrid<Tensor>),
}

/// `CogVideoXPatchEmbed` (`patch_size_t` None): text projection, Conv2d(k = s = p) patch
/// projection and the positional embedding.
#[derive(Debug, Clone)]
pub struct PatchEmbed {
    /// `proj` Conv2d as a matmul over flattened patches: weight `[D, C*p*p]` (the conv weight
    /// reshaped), optional bias `[D]`.
    proj_w: Tensor,
    proj_b: Option<Tensor>,
    text_proj: Linear,
    pos: Positional,
    cfg: TransformerConfig,
}

impl PatchEmbed {
    pub fn new(cfg: &TransformerConfig, vb: VarBuilder) -> Result<Self> {
        let d = cfg.inner_dim();
        let p = cfg.patch_size;
        let c = cfg.in_channels;
        let proj_w = vb
            .pp("proj")
            .get((d, c, p, p), "weight")?
            .reshape((d, c * p * p))?;
        let proj_b = if cfg.patch_bias {
            Some(vb.pp("proj").get(d, "bias")?)
        } else {
            None
        };
        let text_proj = candle_nn::linear(cfg.text_embed_dim, d, vb.pp("text_proj"))?;
        let pos = if cfg.use_learned_positional_embeddings {
            let n_pos = cfg.max_text_seq_length + cfg.num_video_tokens();
            Positional::Learned(vb.get((1, n_pos, d), "pos_embedding")?)
        } else if !cfg.use_rotary_positional_embeddings {
            // diffusers: a non-persistent buffer of the configured grid, built at init.
            let tables = PerGrid::default();
            let grid = (
                cfg.latent_frames(),
                cfg.sample_height / p,
                cfg.sample_width / p,
            );
            tables.get_or_build(grid, || {
                Ok(sincos_pos_embed_3d(cfg, grid, vb.device())?.to_dtype(vb.dtype())?)
            })?;
            Positional::SinCos(tables)
        } else {
            Positional::None
        };
        Ok(Self {
            proj_w,
            proj_b,
            text_proj,
            pos,
            cfg: cfg.clone(),
        })
    }

    /// Text `[B, L, text_embed_dim]` and video latents `[B, F, C, H, W]` (model dtype) ->
    /// (text tokens `[B, L, D]`, video tokens `[B, F*h*w, D]` in (f, y, x) order).
    pub fn forward(&self, text: &Tensor, video: &Tensor) -> Result<(Tensor, Tensor)> {
        let (b, f, c, hh, ww) = video.dims5()?;
        let p = self.cfg.patch_size;
        let grid = (f, hh / p, ww / p);
        let n = f * grid.1 * grid.2;
        let txt = self.text_proj.forward(&text.to_dtype(video.dtype())?)?;
        // Conv2d with kernel = stride = p is a matmul over non-overlapping patches; tokens come
        // out in (f, y, x) order, features in the conv weight's (c, py, px) order.
        let patches = video
            .reshape(vec![b * f, c, grid.1, p, grid.2, p])?
            .permute(vec![0, 2, 4, 1, 3, 5])?
            .contiguous()?
            .reshape((b * n, c * p * p))?;
        let mut vid = patches.matmul(&self.proj_w.t()?)?;
        if let Some(bias) = &self.proj_b {
            vid = vid.broadcast_add(bias)?;
        }
        let vid = vid.reshape((b, n, self.cfg.inner_dim()))?;
        let l = txt.dim(1)?;
        let Some(pos) = self.positional(l, grid)? else {
            return Ok((txt, vid));
        };
        let tv = Tensor::cat(&[&txt, &vid], 1)?.broadcast_add(&pos)?;
        Ok((tv.narrow(1, 0, l)?, tv.narrow(1, l, n)?))
    }

    /// The `[1, L + N, D]` embedding for `l` text tokens on `grid`, or None without one.
    fn positional(&self, l: usize, grid: Grid) -> Result<Option<Tensor>> {
        let cfg = &self.cfg;
        if matches!(self.pos, Positional::None) {
            return Ok(None);
        }
        // The add runs over the whole joint sequence, so the text length is fixed.
        if l != cfg.max_text_seq_length {
            return Err(Error::msg(format!(
                "encoder_hidden_states: the positional embedding covers {} text tokens, got {l}",
                cfg.max_text_seq_length
            )));
        }
        let (f, gh, gw) = grid;
        match &self.pos {
            Positional::None => Ok(None),
            Positional::Learned(pos) => {
                let p = cfg.patch_size;
                let frames = cfg.latent_frames();
                // diffusers refuses another height/width for learned embeddings; fewer frames
                // use the leading rows (the released code; diffusers would swap in a sin-cos
                // table there).
                if gh != cfg.sample_height / p || gw != cfg.sample_width / p || f > frames {
                    return Err(Error::msg(format!(
                        "transformer input: the learned positional embedding \
                         `patch_embed.pos_embedding` covers latents of {}x{} (height x width) \
                         with up to {frames} frames, found {}x{} with {f} frames; learned \
                         embeddings cannot change resolution at run time (load the checkpoint \
                         with a config whose sample_height/sample_width/sample_frames match to \
                         resample it)",
                        cfg.sample_height,
                        cfg.sample_width,
                        gh * p,
                        gw * p,
                    )));
                }
                Ok(Some(pos.narrow(1, 0, l + f * gh * gw)?))
            }
            Positional::SinCos(tables) => {
                let (dev, dt) = (self.proj_w.device(), self.proj_w.dtype());
                let t = tables.get_or_build(grid, || {
                    tracing::debug!("sin-cos positional embedding built for grid {grid:?}");
                    Ok(sincos_pos_embed_3d(cfg, grid, dev)?.to_dtype(dt)?)
                })?;
                Ok(Some((*t).clone()))
            }
        }
    }
}
