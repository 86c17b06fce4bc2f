//! `CogVideoXEncoder3D` and `CogVideoXDecoder3D` (diffusers
//! `models/autoencoders/autoencoder_kl_cogvideox.py`); both run on frame-major chunks with the
//! causal-conv caches of `layers.rs`.

use super::config::VaeConfig;
use super::layers::{
    CausalConv3d, ConvCache, Downsample3d, GroupNorm3d, ResnetBlock3d, SlotAlloc, SpatialNorm3d,
    Upsample3d, ZqMemo,
};
use candle_core::Tensor;
use candle_nn::VarBuilder;

/// Kernel of conv_in / conv_out.
const IO_KERNEL: usize = 3;
/// Both mid blocks have two resnets (`CogVideoXMidBlock3D(num_layers=2)`).
const MID_LAYERS: usize = 2;
/// Encoder `norm_out` is built with a literal `eps=1e-6` upstream.
const ENCODER_NORM_OUT_EPS: f64 = 1e-6;

struct DownBlock {
    resnets: Vec<ResnetBlock3d>,
    downsampler: Option<Downsample3d>,
}

/// `CogVideoXEncoder3D`; works on frame-major chunks.
pub struct Encoder3d {
    conv_in: CausalConv3d,
    down_blocks: Vec<DownBlock>,
    mid: Vec<ResnetBlock3d>,
    norm_out: GroupNorm3d,
    conv_out: CausalConv3d,
    cache_names: Vec<String>,
}

impl Encoder3d {
    pub fn new(cfg: &VaeConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let mut alloc = SlotAlloc::default();
        let ch = &cfg.block_out_channels;
        let (g, eps) = (cfg.norm_num_groups, cfg.norm_eps);
        let level = cfg.temporal_compress_level();
        let conv_in = CausalConv3d::new(
            cfg.in_channels,
            ch[0],
            IO_KERNEL,
            vb.pp("conv_in"),
            &mut alloc,
        )?;
        let mut down_blocks = Vec::with_capacity(ch.len());
        let mut out_c = ch[0];
        for (i, &c) in ch.iter().enumerate() {
            let in_c = out_c;
            out_c = c;
            let vbb = vb.pp("down_blocks").pp(i);
            let resnets = (0..cfg.layers_per_block)
                .map(|j| {
                    let cin = if j == 0 { in_c } else { out_c };
                    ResnetBlock3d::new(
                        cin,
                        out_c,
                        g,
                        eps,
                        None,
                        vbb.pp("resnets").pp(j),
                        &mut alloc,
                    )
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            let downsampler = if i + 1 < ch.len() {
                Some(Downsample3d::new(
                    out_c,
                    i < level,
                    vbb.pp("downsamplers").pp(0),
                )?)
            } else {
                None
            };
            down_blocks.push(DownBlock {
                resnets,
                downsampler,
            });
        }
        let last = *ch.last().expect("validated");
        let mid = (0..MID_LAYERS)
            .map(|j| {
                ResnetBlock3d::new(
                    last,
                    last,
                    g,
                    eps,
                    None,
                    vb.pp("mid_block").pp("resnets").pp(j),
                    &mut alloc,
                )
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let norm_out = GroupNorm3d::new(last, g, ENCODER_NORM_OUT_EPS, vb.pp("norm_out"))?;
        let conv_out = CausalConv3d::new(
            last,
            2 * cfg.latent_channels,
            IO_KERNEL,
            vb.pp("conv_out"),
            &mut alloc,
        )?;
        Ok(Self {
            conv_in,
            down_blocks,
            mid,
            norm_out,
            conv_out,
            cache_names: alloc.names,
        })
    }

    /// An empty cache for the first chunk (upstream `conv_cache=None`).
    pub fn new_cache(&self) -> ConvCache {
        ConvCache::new(self.cache_names.len())
    }

    /// Module path of each cache slot (e.g. `conv_in`, `down_blocks.0.resnets.0.conv1`).
    pub fn cache_names(&self) -> &[String] {
        &self.cache_names
    }

    /// `CogVideoXEncoder3D.forward(sample, conv_cache)`: frame-major `[B, T, C_in, H, W]` ->
    /// moments `[B, T', 2·latent, H/8, W/8]`; `cache` is read and replaced.
    pub fn forward(&self, x: &Tensor, cache: &mut ConvCache) -> candle_core::Result<Tensor> {
        let mut memo = ZqMemo::default();
        let mut h = self.conv_in.forward(x, cache)?;
        for block in &self.down_blocks {
            for r in &block.resnets {
                h = r.forward(&h, None, cache, &mut memo)?;
            }
            if let Some(d) = &block.downsampler {
                h = d.forward(&h)?;
            }
        }
        for r in &self.mid {
            h = r.forward(&h, None, cache, &mut memo)?;
        }
        let h = self.norm_out.forward_silu(&h)?;
        self.conv_out.forward(&h, cache)
    }
}

struct UpBlock {
    resnets: Vec<ResnetBlock3d>,
    upsampler: Option<Upsample3d>,
}

/// `CogVideoXDecoder3D`; works on frame-major chunks.
pub struct Decoder3d {
    conv_in: CausalConv3d,
    mid: Vec<ResnetBlock3d>,
    up_blocks: Vec<UpBlock>,
    norm_out: SpatialNorm3d,
    conv_out: CausalConv3d,
    cache_names: Vec<String>,
}

impl Decoder3d {
    pub fn new(cfg: &VaeConfig, vb: VarBuilder) -> candle_core::Result<Self> {
        let mut alloc = SlotAlloc::default();
        let rev: Vec<usize> = cfg.block_out_channels.iter().rev().copied().collect();
        let (g, eps, zc) = (cfg.norm_num_groups, cfg.norm_eps, cfg.latent_channels);
        let level = cfg.temporal_compress_level();
        let conv_in = CausalConv3d::new(zc, rev[0], IO_KERNEL, vb.pp("conv_in"), &mut alloc)?;
        let mid = (0..MID_LAYERS)
            .map(|j| {
                ResnetBlock3d::new(
                    rev[0],
                    rev[0],
                    g,
                    eps,
                    Some(zc),
                    vb.pp("mid_block").pp("resnets").pp(j),
                    &mut alloc,
                )
            })
            .collect::<candle_core::Result<Vec<_>>>()?;
        let mut up_blocks = Vec::with_capacity(rev.len());
        let mut out_c = rev[0];
        for (i, &c) in rev.iter().enumerate() {
            let prev = out_c;
            out_c = c;
            let vbb = vb.pp("up_blocks").pp(i);
            // Up blocks have layers_per_block + 1 resnets.
            let resnets = (0..cfg.layers_per_block + 1)
                .map(|j| {
                    let cin = if j == 0 { prev } else { out_c };
                    ResnetBlock3d::new(
                        cin,
                        out_c,
                        g,
                        eps,
                        Some(zc),
                        vbb.pp("resnets").pp(j),
                        &mut alloc,
                    )
                })
                .collect::<candle_core::Result<Vec<_>>>()?;
            let upsampler = if i + 1 < rev.len() {
                Some(Upsample3d::new(
                    out_c,
                    i < level,
                    vbb.pp("upsamplers").pp(0),
                )?)
            } else {
                None
            };
            up_blocks.push(UpBlock { resnets, upsampler });
        }
        let last = *rev.last().expect("validated");
        let norm_out = SpatialNorm3d::new(last, zc, g, vb.pp("norm_out"))?;
        let conv_out = CausalConv3d::new(
            last,
            cfg.out_channels,
            IO_KERNEL,
            vb.pp("conv_out"),
            &mut alloc,
        )?;
        Ok(Self {
            conv_in,
            mid,
            up_blocks,
            norm_out,
            conv_out,
            cache_names: alloc.names,
        })
    }

    pub fn new_cache(&self) -> ConvCache {
        ConvCache::new(self.cache_names.len())
    }

    pub fn cache_names(&self) -> &[String] {
        &self.cache_names
    }

    /// `CogVideoXDecoder3D.forward(sample, conv_cache)`: frame-major latent chunk
    /// `[B, T, latent, h, w]` -> frames `[B, T_out, C_out, 8h, 8w]`; every SpatialNorm3D is
    /// conditioned on this chunk.
    pub fn forward(&self, z: &Tensor, cache: &mut ConvCache) -> candle_core::Result<Tensor> {
        let mut memo = ZqMemo::default();
        let mut h = self.conv_in.forward(z, cache)?;
        for r in &self.mid {
            h = r.forward(&h, Some(z), cache, &mut memo)?;
        }
        for block in &self.up_blocks {
            for r in &block.resnets {
                h = r.forward(&h, Some(z), cache, &mut memo)?;
            }
            if let Some(u) = &block.upsampler {
                h = u.forward(&h)?;
            }
        }
        let h = self.norm_out.forward(&h, z, &mut memo, true)?;
        self.conv_out.forward(&h, cache)
    }
}
