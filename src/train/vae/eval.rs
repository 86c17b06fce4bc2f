//! Validation of a VAE on held-out episodes: whole clips (consecutive, non-overlapping windows
//! of `data.frames` frames lying inside each held-out episode) are encoded (posterior mode) and
//! decoded as clips, and scored by PSNR over every frame of every clip, by the validation loss
//! and by the latents' spread (what the DiT's `scaling_factor` should undo).

use super::config::VaeTrainConfig;
use super::loss::{kl_mean, psnr, recon_loss, squared_error01};
use crate::data::window::Window;
use crate::models::vae::AutoencoderKLCogVideoX;
use crate::train::datasets::Datasets;
use crate::train::engine::scalar;
use crate::train::metrics::lossless;
use crate::Result;
use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};

/// One validation, a line of `metrics.jsonl` (`"kind": "vae_val"`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VaeValRecord {
    pub kind: String,
    pub step: usize,
    /// Reconstruction PSNR (dB, frames on [0, 1]) over every frame of the held-out clips.
    #[serde(with = "lossless")]
    pub psnr: f64,
    /// The training loss on the held-out clips (posterior mode, so no sampling noise).
    #[serde(with = "lossless")]
    pub val_loss: f64,
    #[serde(with = "lossless")]
    pub val_recon_loss: f64,
    #[serde(with = "lossless")]
    pub val_kl: f64,
    /// Standard deviation of the posterior means: `1 / latent_std` is the `scaling_factor`
    /// that gives the DiT unit-variance latents.
    #[serde(with = "lossless")]
    pub latent_std: f64,
    pub clips: usize,
    pub frames: usize,
}

/// The fixed held-out clips of a run.
pub struct HeldOutClips {
    pub clips: Vec<Window>,
}

impl HeldOutClips {
    /// Consecutive whole clips of every held-out episode, in dataset / episode order, at most
    /// `max` (0 = all); empty without held-out episodes.
    pub fn new(data: &mut Datasets, max: usize) -> Result<Self> {
        let span = (data.spec.num_frames - 1) * data.spec.frame_stride + 1;
        let mut clips = Vec::new();
        'sets: for d in 0..data.sets.len() {
            for e in data.sets[d].held.clone() {
                let ws = data.episode_windows(
                    d,
                    e,
                    |n| (0..n / span).map(|i| i * span).collect(),
                    &|_| true,
                )?;
                for w in ws {
                    if max > 0 && clips.len() >= max {
                        break 'sets;
                    }
                    clips.push(w);
                }
            }
        }
        Ok(Self { clips })
    }

    /// Scores `vae` (an inference model) at optimiser step `step`.
    pub fn run(
        &self,
        vae: &AutoencoderKLCogVideoX,
        r: &VaeTrainConfig,
        data: &Datasets,
        dev: &Device,
        step: usize,
    ) -> Result<VaeValRecord> {
        let (mut se, mut n) = (0f64, 0usize);
        let (mut loss, mut rec_l, mut kl_l) = (0f64, 0f64, 0f64);
        let (mut zs, mut zs2, mut zn) = (0f64, 0f64, 0usize);
        for w in &self.clips {
            let x = clip_tensor(w, data, dev)?;
            let post = vae.encode(&x)?;
            let rec = vae.decode(post.mode())?;
            let (s, k) = squared_error01(&rec, &x)?;
            se += s;
            n += k;
            let rl = scalar(&recon_loss(r.loss, &rec, &x)?)?;
            let kl = scalar(&kl_mean(&post)?)?;
            rec_l += rl;
            kl_l += kl;
            loss += rl + r.kl_weight * kl;
            let m = post.mode().to_dtype(DType::F32)?;
            zs += scalar(&m.sum_all()?)?;
            zs2 += scalar(&m.sqr()?.sum_all()?)?;
            zn += m.elem_count();
        }
        let c = self.clips.len().max(1) as f64;
        let zm = zs / zn.max(1) as f64;
        Ok(VaeValRecord {
            kind: "vae_val".into(),
            step,
            psnr: psnr(se / n.max(1) as f64),
            val_loss: loss / c,
            val_recon_loss: rec_l / c,
            val_kl: kl_l / c,
            latent_std: (zs2 / zn.max(1) as f64 - zm * zm).max(0.0).sqrt(),
            clips: self.clips.len(),
            frames: self.clips.len() * data.spec.num_frames,
        })
    }
}

/// A window's frames as one clip `[1, 3, T, H, W]` (the VAE's layout).
pub fn clip_tensor(w: &Window, data: &Datasets, dev: &Device) -> Result<Tensor> {
    Ok(w.frames_tensor(&data.spec, dev)?
        .permute((1, 0, 2, 3))?
        .unsqueeze(0)?
        .contiguous()?)
}
