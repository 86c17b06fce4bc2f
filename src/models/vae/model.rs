//! `AutoencoderKLCogVideoX`: frame batching with conv caches and optional spatial tiling around
//! the encoder and decoder of `coders.rs`.

use super::coders::{Decoder3d, Encoder3d};
use super::config::VaeConfig;
use super::distribution::DiagonalGaussian;
use super::layers::PointConv;
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

/// `AutoencoderKLCogVideoX.num_sample_frames_batch_size`.
pub const SAMPLE_FRAMES_BATCH: usize = 8;
/// `AutoencoderKLCogVideoX.num_latent_frames_batch_size`.
pub const LATENT_FRAMES_BATCH: usize = 2;
/// Upstream tiling overlap defaults (`tile_overlap_factor_height/width`).
const TILE_OVERLAP_HEIGHT: f64 = 1.0 / 6.0;
const TILE_OVERLAP_WIDTH: f64 = 1.0 / 5.0;

/// The frame ranges `_encode` / `_decode` feed to the network: `max(T // fb, 1)` chunks of `fb`
/// frames, the first one absorbing the remainder (`T % fb`).
pub fn frame_chunks(t: usize, fb: usize) -> Vec<(usize, usize)> {
    let n = (t / fb).max(1);
    let rem = t % fb;
    (0..n)
        .map(|i| (fb * i + if i == 0 { 0 } else { rem }, fb * (i + 1) + rem))
        .map(|(a, b)| (a, b.min(t)))
        .collect()
}

/// `[B, C, T, H, W]` (PyTorch layout) -> frame-major `[B, T, C, H, W]`.
pub fn to_frame_major(x: &Tensor) -> candle_core::Result<Tensor> {
    x.permute((0, 2, 1, 3, 4))?.contiguous()
}

/// Frame-major `[B, T, C, H, W]` -> `[B, C, T, H, W]`.
pub fn from_frame_major(x: &Tensor) -> candle_core::Result<Tensor> {
    x.permute((0, 2, 1, 3, 4))?.contiguous()
}

/// Spatial tiling (`enable_tiling`): tiles of the given pixel size overlapping by the given
/// fractions, blended linearly, exactly as upstream `tiled_encode` / `tiled_decode`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tiling {
    pub tile_sample_min_height: usize,
    pub tile_sample_min_width: usize,
    pub tile_overlap_factor_height: f64,
    pub tile_overlap_factor_width: f64,
}

impl Tiling {
    /// Upstream defaults: half of `sample_height` / `sample_width`, overlaps 1/6 and 1/5.
    pub fn from_config(cfg: &VaeConfig) -> Self {
        Self {
            tile_sample_min_height: cfg.sample_height / 2,
            tile_sample_min_width: cfg.sample_width / 2,
            tile_overlap_factor_height: TILE_OVERLAP_HEIGHT,
            tile_overlap_factor_width: TILE_OVERLAP_WIDTH,
        }
    }

    fn latent_min(&self, spatial: usize) -> (usize, usize) {
        // int(tile_sample_min / 2 ** (len(block_out_channels) - 1))
        (
            self.tile_sample_min_height / spatial,
            self.tile_sample_min_width / spatial,
        )
    }

    /// Rejects settings upstream cannot run (a zero tile step loops forever / raises there).
    fn validate(&self, spatial: usize) -> Result<()> {
        for (name, f) in [
            (
                "tile_overlap_factor_height",
                self.tile_overlap_factor_height,
            ),
            ("tile_overlap_factor_width", self.tile_overlap_factor_width),
        ] {
            if f.is_nan() || f <= 0.0 || f >= 1.0 {
                return Err(Error::field(name, f, "in (0, 1)"));
            }
        }
        let (lh, lw) = self.latent_min(spatial);
        let steps = [
            (
                "tile_sample_min_height",
                self.tile_sample_min_height,
                lh,
                self.tile_overlap_factor_height,
            ),
            (
                "tile_sample_min_width",
                self.tile_sample_min_width,
                lw,
                self.tile_overlap_factor_width,
            ),
        ];
        for (name, px, lat, f) in steps {
            if (px as f64 * (1.0 - f)) as usize == 0 || (lat as f64 * (1.0 - f)) as usize == 0 {
                return Err(Error::field(
                    name,
                    px,
                    format!(
                        "a tile of at least {} pixels (the tile step in pixels and in latents must be >= 1)",
                        spatial * 2
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// Which halves of the VAE to build: a policy only encodes observations, so predict/serve/train
/// leave the decoder (the larger half) unloaded and `imagine` loads it after the DiT is dropped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VaeParts {
    Both,
    Encoder,
    Decoder,
}

impl VaeParts {
    fn encoder(self) -> bool {
        matches!(self, Self::Both | Self::Encoder)
    }

    fn decoder(self) -> bool {
        matches!(self, Self::Both | Self::Decoder)
    }
}

/// `AutoencoderKLCogVideoX`: the CogVideoX 3D causal VAE. Latent scaling (`scaling_factor`) is
/// left to callers.
pub struct AutoencoderKLCogVideoX {
    pub cfg: VaeConfig,
    encoder: Option<Encoder3d>,
    decoder: Option<Decoder3d>,
    quant_conv: Option<PointConv>,
    post_quant_conv: Option<PointConv>,
    tiling: Option<Tiling>,
    device: Device,
    dtype: DType,
}

impl AutoencoderKLCogVideoX {
    /// Builds the model from a VarBuilder rooted at the `vae/` state dict (`encoder.*`,
    /// `decoder.*`, optional `quant_conv.*` / `post_quant_conv.*`).
    pub fn new(cfg: &VaeConfig, vb: VarBuilder) -> Result<Self> {
        Self::new_parts(cfg, vb, VaeParts::Both)
    }

    /// [`Self::new`] building only `parts` (the other half's weights are never read).
    pub fn new_parts(cfg: &VaeConfig, vb: VarBuilder, parts: VaeParts) -> Result<Self> {
        cfg.validate()?;
        let (device, dtype) = (vb.device().clone(), vb.dtype());
        if device.is_cpu() && dtype == DType::BF16 {
            return Err(Error::msg(
                "the VAE cannot run in bf16 on the CPU: candle's CPU backend has no bf16 conv2d \
                 (use --dtype f32 or f16 on the CPU, or a CUDA device for bf16)",
            ));
        }
        let encoder = if parts.encoder() {
            Some(Encoder3d::new(cfg, vb.pp("encoder"))?)
        } else {
            None
        };
        let decoder = if parts.decoder() {
            Some(Decoder3d::new(cfg, vb.pp("decoder"))?)
        } else {
            None
        };
        // Upstream sizes both by out_channels (validate() demands out == latent when used).
        let q = 2 * cfg.out_channels;
        let quant_conv = if cfg.use_quant_conv && parts.encoder() {
            Some(PointConv::new(q, q, vb.pp("quant_conv"))?)
        } else {
            None
        };
        let post_quant_conv = if cfg.use_post_quant_conv && parts.decoder() {
            Some(PointConv::new(
                cfg.out_channels,
                cfg.out_channels,
                vb.pp("post_quant_conv"),
            )?)
        } else {
            None
        };
        Ok(Self {
            cfg: cfg.clone(),
            encoder,
            decoder,
            quant_conv,
            post_quant_conv,
            tiling: None,
            device,
            dtype,
        })
    }

    /// Loads `dir/config.json` + the weights of a diffusers `vae/` directory.
    pub fn load(dir: &std::path::Path, dtype: DType, device: &Device) -> Result<Self> {
        Self::load_parts(dir, dtype, device, VaeParts::Both)
    }

    /// [`Self::load`] of only the encoder or the decoder half.
    pub fn load_parts(
        dir: &std::path::Path,
        dtype: DType,
        device: &Device,
        parts: VaeParts,
    ) -> Result<Self> {
        let cfg = VaeConfig::from_path(dir)?;
        let files = crate::checkpoint::weight_files(dir)?;
        let vb = crate::checkpoint::var_builder(&files, dtype, device)?;
        Self::new_parts(&cfg, vb, parts).map_err(|e| match e {
            Error::Candle(c) => {
                Error::checkpoint(dir, format!("not a loadable AutoencoderKLCogVideoX: {c}"))
            }
            other => other,
        })
    }

    /// Turns on spatial tiling (`enable_tiling`); `None` turns it off.
    pub fn set_tiling(&mut self, tiling: Option<Tiling>) -> Result<()> {
        if let Some(t) = &tiling {
            t.validate(self.cfg.spatial_factor())?;
        }
        self.tiling = tiling;
        Ok(())
    }

    /// The encoder half; an error when the VAE was loaded decoder-only.
    pub fn encoder(&self) -> Result<&Encoder3d> {
        self.encoder.as_ref().ok_or_else(|| {
            Error::msg("this VAE was loaded without its encoder (VaeParts::Decoder): cannot encode")
        })
    }

    /// The decoder half; an error when the VAE was loaded encoder-only.
    pub fn decoder(&self) -> Result<&Decoder3d> {
        self.decoder.as_ref().ok_or_else(|| {
            Error::msg("this VAE was loaded without its decoder (VaeParts::Encoder): cannot decode")
        })
    }

    pub fn tiling(&self) -> Option<Tiling> {
        self.tiling
    }

    pub fn dtype(&self) -> DType {
        self.dtype
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Checks an encoder input `[B, C, T, H, W]`; errors name the nearest valid sizes.
    pub fn check_video_shape(&self, dims: &[usize]) -> Result<()> {
        let [_, c, t, h, w] = dims else {
            return Err(Error::msg(format!(
                "VAE input: expected a 5-D video [B, {}, T, H, W], got shape {dims:?}",
                self.cfg.in_channels
            )));
        };
        if *c != self.cfg.in_channels {
            return Err(Error::msg(format!(
                "VAE input: expected {} channels at dim 1 of [B, C, T, H, W], got shape {dims:?}",
                self.cfg.in_channels
            )));
        }
        let tf = self.cfg.temporal_factor();
        if *t == 0 || (t - 1) % tf != 0 {
            let lo = (t.saturating_sub(1) / tf) * tf + 1;
            return Err(Error::msg(format!(
                "VAE input: {t} frames; the causal VAE needs {tf}k+1 frames (nearest valid: {})",
                nearest_pair(lo, lo + tf, *t)
            )));
        }
        let s = self.cfg.spatial_factor();
        for (name, v) in [("height", *h), ("width", *w)] {
            if v == 0 || v % s != 0 {
                let lo = (v / s) * s;
                let nearest = if lo == 0 {
                    s.to_string()
                } else {
                    nearest_pair(lo, lo + s, v)
                };
                return Err(Error::msg(format!(
                    "VAE input: {name} {v} is not a multiple of {s} (nearest valid: {nearest})"
                )));
            }
        }
        Ok(())
    }

    /// Checks a decoder input `[B, latent, T, h, w]`.
    pub fn check_latent_shape(&self, dims: &[usize]) -> Result<()> {
        match dims {
            [_, c, t, h, w] if *c == self.cfg.latent_channels && *t > 0 && *h > 0 && *w > 0 => {
                Ok(())
            }
            _ => Err(Error::msg(format!(
                "VAE latents: expected [B, {}, T, h, w] with T, h, w >= 1, got shape {dims:?}",
                self.cfg.latent_channels
            ))),
        }
    }

    fn prepare(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        to_frame_major(&x.to_device(&self.device)?.to_dtype(self.dtype)?)
    }

    /// `_encode` without tiling on a frame-major video: frame chunks of 8 (first takes the
    /// remainder) with the conv cache carried across; returns frame-major moments.
    fn encode_frames(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let t = x.dim(1)?;
        let enc = self.encoder.as_ref().ok_or_else(|| {
            candle_core::Error::Msg("this VAE was loaded without its encoder".into())
        })?;
        let mut cache = enc.new_cache();
        let mut out = Vec::new();
        for (a, b) in frame_chunks(t, SAMPLE_FRAMES_BATCH) {
            let mut h = enc.forward(&x.narrow(1, a, b - a)?, &mut cache)?;
            if let Some(q) = &self.quant_conv {
                h = q.forward(&h)?;
            }
            out.push(h);
        }
        Tensor::cat(&out, 1)
    }

    /// `_decode` without tiling on frame-major latents: chunks of 2 latent frames (first takes
    /// the remainder) with the conv cache carried across.
    fn decode_frames(&self, z: &Tensor) -> candle_core::Result<Tensor> {
        let t = z.dim(1)?;
        let dec = self.decoder.as_ref().ok_or_else(|| {
            candle_core::Error::Msg("this VAE was loaded without its decoder".into())
        })?;
        let mut cache = dec.new_cache();
        let mut out = Vec::new();
        for (a, b) in frame_chunks(t, LATENT_FRAMES_BATCH) {
            let mut zc = z.narrow(1, a, b - a)?;
            if let Some(p) = &self.post_quant_conv {
                zc = p.forward(&zc)?;
            }
            out.push(dec.forward(&zc, &mut cache)?);
        }
        Tensor::cat(&out, 1)
    }

    /// Encoder moments `[B, 2·latent, T', H/8, W/8]` (PyTorch layout) of a video
    /// `[B, C, T, H, W]` in [-1, 1].
    pub fn encode_moments(&self, x: &Tensor) -> Result<Tensor> {
        self.encoder()?;
        self.check_video_shape(x.dims())?;
        let xf = self.prepare(x)?;
        let (_, _, _, h, w) = xf.dims5()?;
        let m = match self.tiling {
            Some(t) if w > t.tile_sample_min_width || h > t.tile_sample_min_height => {
                self.tiled(&xf, t, true)?
            }
            _ => self.encode_frames(&xf)?,
        };
        Ok(from_frame_major(&m)?)
    }

    /// `encode(x).latent_dist`.
    pub fn encode(&self, x: &Tensor) -> Result<DiagonalGaussian> {
        Ok(DiagonalGaussian::from_moments(&self.encode_moments(x)?)?)
    }

    /// `decode(z).sample`: latents `[B, latent, T, h, w]` (unscaled: divide diffusion latents
    /// by `scaling_factor` first) -> video `[B, C_out, T_out, 8h, 8w]`.
    pub fn decode(&self, z: &Tensor) -> Result<Tensor> {
        self.decoder()?;
        self.check_latent_shape(z.dims())?;
        let zf = self.prepare(z)?;
        let (_, _, _, h, w) = zf.dims5()?;
        let (lh, lw) = self
            .tiling
            .map(|t| t.latent_min(self.cfg.spatial_factor()))
            .unwrap_or((usize::MAX, usize::MAX));
        let y = match self.tiling {
            Some(t) if w > lw || h > lh => self.tiled(&zf, t, false)?,
            _ => self.decode_frames(&zf)?,
        };
        Ok(from_frame_major(&y)?)
    }

    /// `tiled_encode` / `tiled_decode` on frame-major tensors.
    fn tiled(&self, x: &Tensor, t: Tiling, encode: bool) -> candle_core::Result<Tensor> {
        let (_, _, _, h, w) = x.dims5()?;
        let (lh, lw) = t.latent_min(self.cfg.spatial_factor());
        let (sh, sw) = (t.tile_sample_min_height, t.tile_sample_min_width);
        let (fh, fw) = (t.tile_overlap_factor_height, t.tile_overlap_factor_width);
        // Input tile size / step, output blend extent / kept size, as upstream computes them.
        let (in_h, in_w, out_h, out_w) = if encode {
            (sh, sw, lh, lw)
        } else {
            (lh, lw, sh, sw)
        };
        let step_h = (in_h as f64 * (1.0 - fh)) as usize;
        let step_w = (in_w as f64 * (1.0 - fw)) as usize;
        let blend_h = (out_h as f64 * fh) as usize;
        let blend_w = (out_w as f64 * fw) as usize;
        let keep_h = out_h - blend_h;
        let keep_w = out_w - blend_w;
        let mut rows: Vec<Vec<Tensor>> = Vec::new();
        for i in (0..h).step_by(step_h) {
            let mut row = Vec::new();
            for j in (0..w).step_by(step_w) {
                let tile = x
                    .narrow(3, i, in_h.min(h - i))?
                    .narrow(4, j, in_w.min(w - j))?;
                row.push(if encode {
                    self.encode_frames(&tile)?
                } else {
                    self.decode_frames(&tile)?
                });
            }
            rows.push(row);
        }
        // Upstream blends in place, so later tiles blend with already-blended neighbours.
        let mut result_rows = Vec::with_capacity(rows.len());
        for i in 0..rows.len() {
            let mut kept = Vec::with_capacity(rows[i].len());
            for j in 0..rows[i].len() {
                let mut tile = rows[i][j].clone();
                if i > 0 {
                    tile = blend(&rows[i - 1][j], &tile, blend_h, 3)?;
                }
                if j > 0 {
                    tile = blend(&rows[i][j - 1], &tile, blend_w, 4)?;
                }
                rows[i][j] = tile.clone();
                let th = tile.dim(3)?.min(keep_h);
                let tw = tile.dim(4)?.min(keep_w);
                kept.push(tile.narrow(3, 0, th)?.narrow(4, 0, tw)?);
            }
            result_rows.push(Tensor::cat(&kept, 4)?);
        }
        Tensor::cat(&result_rows, 3)
    }
}

/// `blend_v` (dim 3) / `blend_h` (dim 4): the first `extent` rows of `b` fade in from the last
/// `extent` rows of `a` with weights `y / extent`.
fn blend(a: &Tensor, b: &Tensor, extent: usize, dim: usize) -> candle_core::Result<Tensor> {
    let (na, nb) = (a.dim(dim)?, b.dim(dim)?);
    let e = extent.min(na).min(nb);
    if e == 0 {
        return Ok(b.clone());
    }
    let mut shape = vec![1usize; 5];
    shape[dim] = e;
    // Python computes the weights in double; torch multiplies f32 tensors by them as f32.
    let wb: Vec<f32> = (0..e).map(|y| (y as f64 / e as f64) as f32).collect();
    let wa: Vec<f32> = (0..e).map(|y| (1.0 - y as f64 / e as f64) as f32).collect();
    let wb = Tensor::from_vec(wb, shape.as_slice(), b.device())?.to_dtype(b.dtype())?;
    let wa = Tensor::from_vec(wa, shape.as_slice(), b.device())?.to_dtype(b.dtype())?;
    let head = a
        .narrow(dim, na - e, e)?
        .broadcast_mul(&wa)?
        .add(&b.narrow(dim, 0, e)?.broadcast_mul(&wb)?)?;
    if e == nb {
        Ok(head)
    } else {
        Tensor::cat(&[&head, &b.narrow(dim, e, nb - e)?], dim)
    }
}

/// "a or b", whichever is closer to `v` (both when equally close).
fn nearest_pair(lo: usize, hi: usize, v: usize) -> String {
    let (dl, dh) = (v.abs_diff(lo), v.abs_diff(hi));
    match dl.cmp(&dh) {
        std::cmp::Ordering::Less => lo.to_string(),
        std::cmp::Ordering::Greater => hi.to_string(),
        std::cmp::Ordering::Equal => format!("{lo} or {hi}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_chunks_match_upstream_examples() {
        let enc49: Vec<_> = frame_chunks(49, 8);
        assert_eq!(enc49[0], (0, 9));
        assert_eq!(enc49.last(), Some(&(41, 49)));
        assert_eq!(
            frame_chunks(13, 2),
            vec![(0, 3), (3, 5), (5, 7), (7, 9), (9, 11), (11, 13)]
        );
        assert_eq!(frame_chunks(4, 2), vec![(0, 2), (2, 4)]);
        assert_eq!(frame_chunks(1, 8), vec![(0, 1)]);
        assert_eq!(frame_chunks(9, 8), vec![(0, 9)]);
        assert_eq!(frame_chunks(17, 8), vec![(0, 9), (9, 17)]);
    }

    #[test]
    fn shape_errors_name_nearest_sizes() {
        let vm = candle_nn::VarMap::new();
        let cfg: VaeConfig = serde_json::from_str(
            r#"{"block_out_channels":[8,8,8,8],"norm_num_groups":4,"latent_channels":4,"layers_per_block":1}"#,
        )
        .unwrap();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu);
        let vae = AutoencoderKLCogVideoX::new(&cfg, vb).unwrap();
        let e = vae
            .check_video_shape(&[1, 3, 8, 64, 64])
            .unwrap_err()
            .to_string();
        assert!(e.contains("nearest valid: 9"), "{e}");
        let e = vae
            .check_video_shape(&[1, 3, 7, 64, 64])
            .unwrap_err()
            .to_string();
        assert!(e.contains("5 or 9"), "{e}");
        let e = vae
            .check_video_shape(&[1, 3, 9, 60, 64])
            .unwrap_err()
            .to_string();
        assert!(e.contains("height 60") && e.contains("56 or 64"), "{e}");
        let e = vae
            .check_video_shape(&[1, 3, 9, 64, 3])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("width 3") && e.contains("nearest valid: 8"),
            "{e}"
        );
        vae.check_video_shape(&[2, 3, 1, 8, 16]).unwrap();
        assert!(vae.check_latent_shape(&[1, 16, 2, 4, 4]).is_err());
    }

    #[test]
    fn cpu_bf16_is_refused() {
        let vm = candle_nn::VarMap::new();
        let cfg: VaeConfig = serde_json::from_str(
            r#"{"block_out_channels":[8,8],"norm_num_groups":4,"latent_channels":4,"layers_per_block":1,"down_block_types":["CogVideoXDownBlock3D","CogVideoXDownBlock3D"],"up_block_types":["CogVideoXUpBlock3D","CogVideoXUpBlock3D"]}"#,
        )
        .unwrap();
        let vb = VarBuilder::from_varmap(&vm, DType::BF16, &Device::Cpu);
        let e = AutoencoderKLCogVideoX::new(&cfg, vb)
            .err()
            .unwrap()
            .to_string();
        assert!(e.contains("bf16"), "{e}");
    }
}
