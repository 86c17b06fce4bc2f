//! Validation on fixed held-out windows: the held-out loss (fixed noise) and open-loop action
//! sampling, scored as MSE against the ground-truth chunk and against always predicting the
//! training-set mean action (unnormalised units, real steps only).

use super::batch::Batch;
use super::datasets::Datasets;
use super::engine::{scalar, Engine};
use super::metrics::ValRecord;
use super::seed::{self, mix};
use super::source::all_pixels;
use super::text::TextEmbeddings;
use crate::data::stats::DimStats;
use crate::data::transforms::ACTION_DIM;
use crate::data::window::Window;
use crate::diffusion::{build_sampler, NoiseSource, SampleShape, SamplerOverrides};
use crate::models::transformer::Transformer;
// The sampler drives the DiT through the inference pipeline's denoiser (the conditioning and
// CFG batches `predict` uses), so validation samples exactly as `predict` would.
use crate::pipeline::DitDenoiser;
use crate::{Error, Result};
use candle_core::{DType, Tensor};

/// Open-loop action errors on held-out windows (unnormalised units, masked steps only).
pub struct OpenLoop {
    /// MSE of the mean of the sampled chunks.
    pub mse: f64,
    pub mse_first_sample: f64,
    /// MSE of always predicting the training-set mean action.
    pub mean_action_mse: f64,
    pub per_dim: Vec<f64>,
}

/// The fixed held-out windows of a run (validation loss and open loop).
pub struct Validation {
    pub windows: Vec<Window>,
}

impl Validation {
    /// Draws the windows (none without held-out episodes) and embeds their instructions.
    pub fn new(
        engine: &Engine,
        data: &mut Datasets,
        text: &mut TextEmbeddings,
    ) -> Result<Option<Self>> {
        let r = engine.r;
        if data.sets.iter().all(|s| s.held.is_empty()) {
            tracing::warn!("no held-out episodes: validation is skipped");
            return Ok(None);
        }
        let n = (r.validation.batches * r.batch_size).max(r.validation.open_loop_windows);
        let windows: Vec<Window> = (0..n)
            .map(|i| data.draw(mix(&[r.seed, seed::VAL, i as u64]), true, &all_pixels))
            .collect::<Result<_>>()?;
        if !windows.is_empty() {
            let texts: Vec<&str> = windows.iter().map(|w| w.instruction.as_str()).collect();
            text.embed(&texts)?;
        }
        Ok(Some(Self { windows }))
    }

    /// Held-out loss and open-loop errors at optimiser step `step`.
    pub fn run(
        &self,
        engine: &Engine,
        dit: &Transformer,
        data: &Datasets,
        text: &mut TextEmbeddings,
        step: usize,
    ) -> Result<ValRecord> {
        let r = engine.r;
        let bs = r.batch_size.max(1);
        let mut tot = (0.0, 0.0, 0.0);
        let nb = r.validation.batches.min(self.windows.len() / bs);
        for i in 0..nb {
            let b = Batch::from_windows(
                &self.windows[i * bs..(i + 1) * bs],
                &data.spec,
                text,
                engine.dev,
            )?;
            let l = engine.loss(dit, &b, mix(&[r.seed, seed::VAL, 1 << 32, i as u64]), false)?;
            tot.0 += scalar(&l.total)?;
            tot.1 += l.video;
            tot.2 += l.action;
        }
        let d = nb.max(1) as f64;
        let k = r.validation.open_loop_windows.min(self.windows.len());
        let ol = if k > 0 {
            Some(open_loop(
                engine,
                dit,
                data,
                text,
                &self.windows[..k],
                mix(&[r.seed, seed::VAL, 2 << 32]),
                r.validation.open_loop_samples,
            )?)
        } else {
            None
        };
        Ok(ValRecord {
            kind: "val".into(),
            step,
            val_loss: tot.0 / d,
            val_video_loss: tot.1 / d,
            val_action_loss: tot.2 / d,
            open_loop_mse: ol.as_ref().map(|x| x.mse),
            open_loop_mse_first_sample: ol.as_ref().map(|x| x.mse_first_sample),
            open_loop_samples: r.validation.open_loop_samples.max(1),
            mean_action_mse: ol.as_ref().map(|x| x.mean_action_mse),
            open_loop_mse_per_dim: ol.map(|x| x.per_dim),
            windows: k,
        })
    }
}

/// Open-loop sampling of held-out windows, `samples` chunks per window.
pub fn open_loop(
    engine: &Engine,
    dit: &Transformer,
    data: &Datasets,
    text: &mut TextEmbeddings,
    windows: &[Window],
    seed: u64,
    samples: usize,
) -> Result<OpenLoop> {
    let cfg = &engine.r.config;
    let dev = engine.dev;
    let samples = samples.max(1);
    let mut se = [0f64; ACTION_DIM];
    let mut se_first = 0f64;
    let mut se_mean = 0f64;
    let mut n = 0usize;
    let sampler = build_sampler(&cfg.diffusion, &SamplerOverrides::default())?;
    for (ci, chunk) in windows.chunks(engine.r.batch_size.max(1)).enumerate() {
        let b = Batch::from_windows(chunk, &data.spec, text, dev)?;
        let bs = chunk.len();
        let frames = engine.latent_frames();
        let obs = b.frames()?.narrow(1, 0, 1)?;
        let img = engine.encode(&obs, mix(&[seed, seed::POSTERIOR, ci as u64]))?;
        let (_, _, c, lh, lw) = img.dims5()?;
        let img = if frames > 1 {
            let zeros = Tensor::zeros((bs, frames - 1, c, lh, lw), DType::F32, dev)?;
            Tensor::cat(&[&img, &zeros], 1)?
        } else {
            img
        };
        let ids = Tensor::full(engine.r.data.robot_id, bs, dev)?;
        let mut den = DitDenoiser::new(dit, &b.text, &img, &ids, None, None)?;
        let shape = SampleShape {
            video: vec![bs, frames, c, lh, lw],
            actions: vec![bs, cfg.model.num_action_tokens, cfg.model.action_dim],
            device: dev.clone(),
        };
        // Sample 0 keeps the single-sample noise stream, so 1 sample = the plain metric.
        let mut draws: Vec<Vec<Vec<Vec<f32>>>> = Vec::with_capacity(samples);
        for si in 0..samples {
            let stream = if si == 0 {
                mix(&[seed, ci as u64])
            } else {
                mix(&[seed, ci as u64, si as u64])
            };
            let mut noise = NoiseSource::seeded(stream);
            let out = sampler.sample(&mut den, &shape, &mut noise, false)?;
            draws.push(out.actions.to_dtype(DType::F32)?.to_vec3()?);
        }
        for (wi, w) in chunk.iter().enumerate() {
            let st: &DimStats = data
                .stats_of(&w.dataset)
                .ok_or_else(|| Error::msg(format!("no stats for {}", w.dataset)))?;
            for (k, (gt, m)) in w.actions.iter().zip(&w.action_mask).enumerate() {
                if !*m {
                    continue;
                }
                let mut g = *gt;
                st.unnormalize(&mut g);
                // Unnormalise each draw, then average (the mean in action units).
                let mut avg = [0f32; ACTION_DIM];
                let mut first = [0f32; ACTION_DIM];
                for (si, d) in draws.iter().enumerate() {
                    let mut a: [f32; ACTION_DIM] = d[wi][k][..ACTION_DIM]
                        .try_into()
                        .map_err(|_| Error::msg("action dim mismatch"))?;
                    st.unnormalize(&mut a);
                    if si == 0 {
                        first = a;
                    }
                    for (x, y) in avg.iter_mut().zip(a) {
                        *x += y / samples as f32;
                    }
                }
                for d in 0..ACTION_DIM {
                    se[d] += f64::from(avg[d] - g[d]).powi(2);
                    se_first += f64::from(first[d] - g[d]).powi(2);
                    se_mean += f64::from(st.mean[d] - g[d]).powi(2);
                }
                n += 1;
            }
        }
    }
    let denom = (n * ACTION_DIM).max(1) as f64;
    Ok(OpenLoop {
        mse: se.iter().sum::<f64>() / denom,
        mse_first_sample: se_first / denom,
        mean_action_mse: se_mean / denom,
        per_dim: se.iter().map(|s| s / n.max(1) as f64).collect(),
    })
}
