//! What one denoiser call takes and returns, and the shape checks of its inputs (every bad input
//! is an error naming the tensor, the expected and the found shape).

use super::config::{Objective, TransformerConfig};
use super::rope::RopeTables;
use crate::{Error, Result};
use candle_core::{DType, Tensor};

/// One forward's inputs. `hidden_states` are the noisy latents `[B, F, C, H, W]`; with
/// `image_latents` `[B, F, C', H, W]` the two are concatenated on channels (`[noisy | image]`,
/// released `OpenAIWrapper`), otherwise `hidden_states` must already carry `in_channels`.
#[derive(Debug, Clone, Copy)]
pub struct DitInputs<'a> {
    pub hidden_states: &'a Tensor,
    pub image_latents: Option<&'a Tensor>,
    /// T5 output `[B, L, text_embed_dim]`.
    pub encoder_hidden_states: &'a Tensor,
    /// Diffusion timestep per sample `[B]` (any numeric dtype; the integer DDPM t, not sigma).
    pub timestep: &'a Tensor,
    /// Asynchronous noising (paper "Asynchronous noising and inference"): the action tokens'
    /// timestep `[B]`. Its embedding (same `time_proj`/`time_embedding`) drives the action
    /// tokens' adaLN modulation in every block and the action head; text/video keep `timestep`.
    /// No new parameters. None = the released shared timestep (bit-identical).
    pub action_timestep: Option<&'a Tensor>,
    /// Noisy actions `[B, K, action_dim]` (required when the config has action tokens).
    pub actions: Option<&'a Tensor>,
    /// Robot ids `[B]` (integer); None leaves the robot embedding out (as a direct released
    /// network call without `robot_ids` does).
    pub robot_ids: Option<&'a Tensor>,
    /// RoPE tables overriding the ones the model builds (e.g. a sampler's precomputed tables).
    pub rope: Option<&'a RopeTables>,
}

impl<'a> DitInputs<'a> {
    pub fn new(
        hidden_states: &'a Tensor,
        encoder_hidden_states: &'a Tensor,
        timestep: &'a Tensor,
    ) -> Self {
        Self {
            hidden_states,
            image_latents: None,
            encoder_hidden_states,
            timestep,
            action_timestep: None,
            actions: None,
            robot_ids: None,
            rope: None,
        }
    }

    /// The checked video latents `[B, F, in_channels, H, W]` in `dtype` (`[noisy | image]` on
    /// channels; only the observation frame for `objective: action_only`) and their grid; also
    /// checks `encoder_hidden_states` and `timestep` against the batch.
    pub(crate) fn video(&self, cfg: &TransformerConfig, dtype: DType) -> Result<(Tensor, Latents)> {
        let x = self.hidden_states;
        check_shape("hidden_states", x, &[None; 5])?;
        let (batch, mut frames, _, height, width) = x.dims5()?;
        let mut x = match self.image_latents {
            Some(img) => {
                let want = [Some(batch), Some(frames), None, Some(height), Some(width)];
                check_shape("image_latents", img, &want)?;
                Tensor::cat(&[&x.to_dtype(dtype)?, &img.to_dtype(dtype)?], 2)?
            }
            None => x.to_dtype(dtype)?,
        };
        check_shape(
            "hidden_states (+ image_latents)",
            &x,
            &[
                Some(batch),
                Some(frames),
                Some(cfg.in_channels),
                Some(height),
                Some(width),
            ],
        )?;
        let p = cfg.patch_size;
        if !height.is_multiple_of(p) || !width.is_multiple_of(p) {
            return Err(Error::msg(format!(
                "transformer input: latent height/width {height}x{width} must be multiples of patch_size {p}"
            )));
        }
        if cfg.objective == Objective::ActionOnly && frames > 1 {
            // Ablation: future-video tokens are dropped; only the observation frame remains.
            x = x.narrow(1, 0, 1)?;
            frames = 1;
        }
        check_shape(
            "encoder_hidden_states",
            self.encoder_hidden_states,
            &[Some(batch), None, Some(cfg.text_embed_dim)],
        )?;
        check_shape("timestep", self.timestep, &[Some(batch)])?;
        let lat = Latents {
            batch,
            frames,
            height,
            width,
            patch: p,
        };
        Ok((x, lat))
    }
}

/// Outputs: video v-prediction `[B, F, out_channels, H, W]` (F = 1 for `objective: action_only`)
/// and action v-prediction `[B, K, action_dim]` when the model has action tokens.
#[derive(Debug, Clone)]
pub struct DitOutput {
    pub video: Tensor,
    pub action: Option<Tensor>,
}

/// Size of the video latents of one forward (height and width in latent pixels).
#[derive(Debug, Clone, Copy)]
pub(crate) struct Latents {
    pub batch: usize,
    pub frames: usize,
    pub height: usize,
    pub width: usize,
    pub patch: usize,
}

impl Latents {
    /// (frames, height, width) in patches.
    pub fn grid(&self) -> (usize, usize, usize) {
        (
            self.frames,
            self.height / self.patch,
            self.width / self.patch,
        )
    }

    /// Video tokens.
    pub fn tokens(&self) -> usize {
        let (f, h, w) = self.grid();
        f * h * w
    }
}

/// `t` has rank `want.len()` and the given dims (None = any).
pub(crate) fn check_shape(name: &str, t: &Tensor, want: &[Option<usize>]) -> Result<()> {
    let ok = t.rank() == want.len()
        && t.dims()
            .iter()
            .zip(want)
            .all(|(&d, w)| w.is_none_or(|w| w == d));
    if ok {
        return Ok(());
    }
    let exp: Vec<String> = want
        .iter()
        .map(|w| w.map_or("*".to_string(), |w| w.to_string()))
        .collect();
    Err(Error::msg(format!(
        "transformer input `{name}`: expected shape [{}], got {:?}",
        exp.join(", "),
        t.dims()
    )))
}
