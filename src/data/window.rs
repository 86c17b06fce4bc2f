//! Training windows: from step t, the observation frame plus future frames (stride s, count
//! `num_frames` = 4k+1 so the causal VAE maps them to k+1 latents) and K actions.
//!
//! Past the episode end (OpenVLA `chunk_act_obs` semantics): frames repeat the last frame,
//! actions hold the last gripper value and have zero motion — zero *after* normalisation, as
//! OpenVLA pads — and the masks say which entries are real.

use super::image::{decode_rgb, resize_cover_crop};
use super::rlds::{Episode, Values};
use super::stats::DimStats;
use super::transforms::{instruction, ActionOrder, StdEpisode, ACTION_DIM, GRIPPER_DIM};
use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WindowSpec {
    /// Frames per window including the observation frame; must be 4k+1 (VideoVLA: 49).
    pub num_frames: usize,
    /// Steps between consecutive frames.
    pub frame_stride: usize,
    /// Actions per window (VideoVLA: 6).
    pub action_chunk: usize,
    /// Output frame size (VideoVLA: 256x256).
    pub height: usize,
    pub width: usize,
    pub action_order: ActionOrder,
}

impl Default for WindowSpec {
    fn default() -> Self {
        Self {
            num_frames: 49,
            frame_stride: 1,
            action_chunk: 6,
            height: 256,
            width: 256,
            action_order: ActionOrder::TranslationFirst,
        }
    }
}

/// The temporal compression of the causal VAE: 1 + 4k frames → 1 + k latents.
pub const VAE_TIME_STRIDE: usize = 4;

/// Validity per *latent* frame: latent 0 is pixel frame 0, latent j ≥ 1 covers pixel frames
/// 4(j-1)+1 ..= 4j (the causal VAE's grouping); valid when all of them are real frames.
pub fn latent_frame_mask(frame_mask: &[bool]) -> Vec<bool> {
    let stride = VAE_TIME_STRIDE;
    let n = (frame_mask.len().saturating_sub(1)) / stride + 1;
    (0..n)
        .map(|j| {
            if j == 0 {
                frame_mask.first().copied().unwrap_or(false)
            } else {
                frame_mask[(j - 1) * stride + 1..=j * stride]
                    .iter()
                    .all(|&m| m)
            }
        })
        .collect()
}

impl WindowSpec {
    pub fn validate(&self) -> Result<()> {
        if self.num_frames == 0 || !(self.num_frames - 1).is_multiple_of(VAE_TIME_STRIDE) {
            return Err(Error::field(
                "num_frames",
                self.num_frames,
                "4k+1 (1, 5, 9, ..., 49)",
            ));
        }
        if self.frame_stride == 0 {
            return Err(Error::field("frame_stride", 0, ">= 1"));
        }
        if self.action_chunk == 0 {
            return Err(Error::field("action_chunk", 0, ">= 1"));
        }
        if self.height == 0 || self.width == 0 {
            return Err(Error::field("height/width", 0, ">= 1"));
        }
        Ok(())
    }

    /// Bytes one window holds (f32 frames + actions), for sizing the loader buffer.
    pub fn window_bytes(&self) -> usize {
        self.num_frames * 3 * self.height * self.width * 4 + self.action_chunk * ACTION_DIM * 4
    }
}

/// One training sample.
#[derive(Debug, Clone, PartialEq)]
pub struct Window {
    pub dataset: String,
    pub episode: usize,
    /// Start step (in the standardised episode).
    pub step: usize,
    pub instruction: String,
    /// `[num_frames, 3, height, width]` in [-1, 1]; frame 0 is the observation. Empty when the
    /// window was built without its frames (see [`make_windows`]).
    pub frames: Vec<f32>,
    pub frame_mask: Vec<bool>,
    /// `[action_chunk]` normalised 7-D actions in the configured order.
    pub actions: Vec<[f32; ACTION_DIM]>,
    pub action_mask: Vec<bool>,
}

impl Window {
    /// Frames as a `[F, 3, H, W]` tensor.
    pub fn frames_tensor(
        &self,
        spec: &WindowSpec,
        dev: &candle_core::Device,
    ) -> Result<candle_core::Tensor> {
        if self.frames.is_empty() {
            return Err(Error::msg(format!(
                "{} episode {} step {}: the window was built without its frames",
                self.dataset, self.episode, self.step
            )));
        }
        Ok(candle_core::Tensor::from_slice(
            &self.frames,
            (spec.num_frames, 3, spec.height, spec.width),
            dev,
        )?)
    }
    /// Actions as a `[K, 7]` tensor.
    pub fn actions_tensor(&self, dev: &candle_core::Device) -> Result<candle_core::Tensor> {
        let flat: Vec<f32> = self.actions.iter().flatten().copied().collect();
        Ok(candle_core::Tensor::from_vec(
            flat,
            (self.actions.len(), ACTION_DIM),
            dev,
        )?)
    }
}

/// Frame indices (clamped) and validity for a window starting at `t` of an `n`-step episode.
pub fn frame_indices(n: usize, t: usize, spec: &WindowSpec) -> (Vec<usize>, Vec<bool>) {
    (0..spec.num_frames)
        .map(|i| {
            let j = t + i * spec.frame_stride;
            if j < n {
                (j, true)
            } else {
                (n - 1, false)
            }
        })
        .unzip()
}

/// Normalised, ordered, padded actions `t..t+K` and their mask.
pub fn action_chunk(
    std: &StdEpisode,
    t: usize,
    spec: &WindowSpec,
    stats: Option<&DimStats>,
) -> (Vec<[f32; ACTION_DIM]>, Vec<bool>) {
    let n = std.actions.len();
    let prep = |mut a: [f32; ACTION_DIM]| {
        spec.action_order.apply(&mut a);
        if let Some(s) = stats {
            s.normalize(&mut a);
        }
        a
    };
    let last = prep(std.actions[n - 1]);
    (0..spec.action_chunk)
        .map(|j| {
            if t + j < n {
                (prep(std.actions[t + j]), true)
            } else {
                let mut pad = [0f32; ACTION_DIM];
                pad[GRIPPER_DIM] = last[GRIPPER_DIM];
                (pad, false)
            }
        })
        .unzip()
}

/// Builds the windows starting at `starts` of one episode, decoding each needed frame once.
/// Only the windows whose start `decode` accepts get their frames: a trainer whose VAE latents
/// of a window are memoised skips its JPEG decoding and resizing.
#[allow(clippy::too_many_arguments)]
pub fn make_windows(
    dataset: &str,
    episode: usize,
    raw: &Episode,
    std: &StdEpisode,
    image_key: &str,
    instruction_key: &str,
    spec: &WindowSpec,
    stats: Option<&DimStats>,
    starts: &[usize],
    decode: &dyn Fn(usize) -> bool,
) -> Result<Vec<Window>> {
    let n = std.actions.len();
    if n == 0 {
        return Ok(Vec::new());
    }
    let Values::Images(images) = raw.step(image_key)? else {
        return Err(Error::msg(format!(
            "{dataset}: step key `{image_key}` is not an image"
        )));
    };
    let frame_len = 3 * spec.height * spec.width;
    let mut cache: HashMap<usize, Vec<f32>> = HashMap::new();
    let mut out = Vec::with_capacity(starts.len());
    for &t in starts {
        if t >= n {
            return Err(Error::msg(format!(
                "{dataset} episode {episode}: start {t} >= {n} steps"
            )));
        }
        let (idx, frame_mask) = frame_indices(n, t, spec);
        let decoded = if decode(t) { idx.as_slice() } else { &[] };
        let mut frames = Vec::with_capacity(decoded.len() * frame_len);
        for &j in decoded {
            let raw_step = std.source_steps[j];
            if let std::collections::hash_map::Entry::Vacant(slot) = cache.entry(raw_step) {
                let bytes = images.get(raw_step).ok_or_else(|| {
                    Error::msg(format!(
                        "{dataset} episode {episode}: no frame for step {raw_step}"
                    ))
                })?;
                let img = decode_rgb(bytes).map_err(|e| {
                    Error::msg(format!("{dataset} episode {episode} step {raw_step}: {e}"))
                })?;
                slot.insert(resize_cover_crop(&img, spec.height, spec.width));
            }
            frames.extend_from_slice(&cache[&raw_step]);
        }
        let (actions, action_mask) = action_chunk(std, t, spec, stats);
        out.push(Window {
            dataset: dataset.to_string(),
            episode,
            step: t,
            instruction: instruction(raw, instruction_key, std.source_steps[t])?,
            frames,
            frame_mask,
            actions,
            action_mask,
        });
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latent_mask_groups_frames_as_the_causal_vae() {
        let m = [true, true, true, true, true, true, true, false, false];
        assert_eq!(latent_frame_mask(&m), vec![true, true, false]);
        assert_eq!(latent_frame_mask(&[true]), vec![true]);
    }

    #[test]
    fn indices_pad_at_episode_end() {
        let spec = WindowSpec {
            num_frames: 5,
            frame_stride: 2,
            ..Default::default()
        };
        let (i, m) = frame_indices(6, 1, &spec);
        assert_eq!(i, vec![1, 3, 5, 5, 5]);
        assert_eq!(m, vec![true, true, true, false, false]);
        assert!(WindowSpec {
            num_frames: 48,
            ..Default::default()
        }
        .validate()
        .is_err());
    }

    #[test]
    fn actions_hold_gripper_and_zero_motion() {
        let std = StdEpisode {
            actions: vec![
                [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 1.0],
                [1., 2., 3., 4., 5., 6., 0.0],
            ],
            source_steps: vec![0, 1],
        };
        let spec = WindowSpec {
            action_chunk: 4,
            action_order: ActionOrder::RotationFirst,
            ..Default::default()
        };
        let (a, m) = action_chunk(&std, 1, &spec, None);
        assert_eq!(m, vec![true, false, false, false]);
        assert_eq!(a[0], [4., 5., 6., 1., 2., 3., 0.0]);
        assert_eq!(a[1], [0.0; 7]);
        let (a, _) = action_chunk(&std, 0, &spec, None);
        assert_eq!(
            a[2],
            [0., 0., 0., 0., 0., 0., 0.0],
            "gripper held at the last real value"
        );
    }
}
