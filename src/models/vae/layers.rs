//! Building blocks of the CogVideoX VAE (diffusers `autoencoder_kl_cogvideox.py`,
//! `downsampling.py::CogVideoXDownsample3D`, `upsampling.py::CogVideoXUpsample3D`).
//!
//! Activations inside the VAE are kept frame-major, `[B, T, C, H, W]`, so every per-frame 2D
//! convolution runs on a `[B·T, C, H, W]` view without a permute; the public API converts from
//! and to PyTorch's `[B, C, T, H, W]` once per call.
//!
//! Training: the fused CPU kernels of `conv.rs` have no backward, so every layer takes them only
//! when neither its input nor its weights track gradients ([`untracked`]); otherwise candle's
//! differentiable ops run (as `transformer/activation.rs` gates its kernels). Derived weights
//! (temporal taps, the fused `conv_y | conv_b`) are built from the weights at construction, so a
//! model is rebuilt from its variables after each optimiser update.

use super::conv::{group_norm_act, group_norm_candle, upsample2x_frames, CpuFrameConv};
use super::conv_train::frame_conv_train;
use super::norm_train::group_norm_train;
use candle_core::{DType, Tensor, D};
use candle_nn::VarBuilder;

/// Explicit convolution caches, one slot per causal conv with a temporal kernel > 1 (upstream's
/// nested `conv_cache` dicts, flattened). A slot holds the last `k_t - 1` frames of that conv's
/// time-padded input, `[B, k_t - 1, C, H, W]`, and is handed to the next frame chunk.
#[derive(Debug, Clone, Default)]
pub struct ConvCache {
    slots: Vec<Option<Tensor>>,
}

impl ConvCache {
    pub fn new(num_slots: usize) -> Self {
        Self {
            slots: vec![None; num_slots],
        }
    }

    /// The cached frames of slot `i` (frame-major `[B, k_t-1, C, H, W]`), if a chunk ran.
    pub fn get(&self, i: usize) -> Option<&Tensor> {
        self.slots.get(i).and_then(|s| s.as_ref())
    }

    pub fn len(&self) -> usize {
        self.slots.len()
    }

    pub fn is_empty(&self) -> bool {
        self.slots.is_empty()
    }
}

/// Hands out cache slots while a network is built, recording the key path of each conv.
#[derive(Debug, Default)]
pub(crate) struct SlotAlloc {
    pub names: Vec<String>,
}

impl SlotAlloc {
    fn alloc(&mut self, name: String) -> usize {
        self.names.push(name);
        self.names.len() - 1
    }
}

/// `[B, T, C, H, W]` -> `[B·T, C, H, W]` (copies only when the view is strided).
fn frames(x: &Tensor) -> candle_core::Result<(Tensor, usize, usize)> {
    let (b, t, c, h, w) = x.dims5()?;
    Ok((x.reshape((b * t, c, h, w))?, b, t))
}

/// `[B·T, C, H, W]` -> `[B, T, C, H, W]`.
fn unframes(y: &Tensor, b: usize, t: usize) -> candle_core::Result<Tensor> {
    let (_, c, h, w) = y.dims4()?;
    y.reshape((b, t, c, h, w))
}

/// Whether the fused forward-only CPU kernels may run: no tensor involved tracks gradients
/// (a tracked input or weight reaching them would silently cut the autograd graph).
pub fn untracked(ts: &[&Tensor]) -> bool {
    ts.iter().all(|t| !t.track_op())
}

fn add_bias4(y: &Tensor, bias: &Tensor) -> candle_core::Result<Tensor> {
    y.broadcast_add(&bias.reshape((1, bias.elem_count(), 1, 1))?)
}

/// `conv(x) + bias` through the differentiable CPU conv of `conv_train.rs` (tracked CPU f32
/// tensors; candle's CPU conv2d backward is far slower); `None` elsewhere.
fn train_conv(
    x: &Tensor,
    w5: &Tensor,
    bias: &Tensor,
    stride: usize,
    pad: usize,
) -> candle_core::Result<Option<Tensor>> {
    if !(CpuFrameConv::accepts(x) && CpuFrameConv::accepts(w5)) {
        return Ok(None);
    }
    Ok(Some(frame_conv_train(x, w5, bias, stride, pad)?))
}

fn untracked1(t: &Tensor) -> bool {
    !t.track_op()
}

/// An input the fused kernels may take: f32 on the CPU, tracking no gradient.
fn fast_input(x: &Tensor) -> bool {
    CpuFrameConv::accepts(x) && !x.track_op()
}

/// The fused CPU conv for weights that track no gradient (trainable weights keep candle's
/// differentiable conv2d; the kernel also copies the weights, which an update would not reach).
fn fast_conv(
    w: &Tensor,
    bias: &Tensor,
    stride: usize,
    pad: usize,
) -> candle_core::Result<Option<CpuFrameConv>> {
    if untracked(&[w, bias]) {
        CpuFrameConv::new(w, bias, stride, pad)
    } else {
        Ok(None)
    }
}

/// A per-frame 2D convolution (`nn.Conv2d` applied to `[B·T, C, H, W]`).
#[derive(Debug, Clone)]
pub struct FrameConv2d {
    weight: Tensor,
    bias: Tensor,
    stride: usize,
    padding: usize,
    fast: Option<CpuFrameConv>,
}

impl FrameConv2d {
    pub fn new(
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        padding: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let weight = vb.get((cout, cin, k, k), "weight")?;
        let bias = vb.get(cout, "bias")?;
        let fast = fast_conv(&weight.unsqueeze(2)?, &bias, stride, padding)?;
        Ok(Self {
            weight,
            bias,
            stride,
            padding,
            fast,
        })
    }

    /// `[B, T, C, H, W]` -> `[B, T, C', H', W']`.
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if let Some(f) = self.fast.as_ref().filter(|_| fast_input(x)) {
            return f.forward(x);
        }
        let w5 = self.weight.unsqueeze(2)?;
        if let Some(y) = train_conv(x, &w5, &self.bias, self.stride, self.padding)? {
            return Ok(y);
        }
        let (xs, b, t) = frames(x)?;
        let y = xs.conv2d(&self.weight, self.padding, self.stride, 1, 1)?;
        unframes(&add_bias4(&y, &self.bias)?, b, t)
    }
}

/// A 1×1×1 convolution stored as `[C', C, 1, 1, 1]` (upstream `CogVideoXSafeConv3d(k=1)`, or a
/// `CogVideoXCausalConv3d` with kernel 1, whose time padding and cache are no-ops).
#[derive(Debug, Clone)]
pub struct PointConv {
    weight: Tensor,
    bias: Tensor,
    fast: Option<CpuFrameConv>,
}

impl PointConv {
    pub fn new(cin: usize, cout: usize, vb: VarBuilder) -> candle_core::Result<Self> {
        let w = vb.get((cout, cin, 1, 1, 1), "weight")?;
        Self::from_parts(w.reshape((cout, cin, 1, 1))?, vb.get(cout, "bias")?)
    }

    fn from_parts(weight: Tensor, bias: Tensor) -> candle_core::Result<Self> {
        let fast = fast_conv(&weight.unsqueeze(2)?, &bias, 1, 0)?;
        Ok(Self { weight, bias, fast })
    }

    /// Concatenates the output channels of two convs over the same input (one GEMM for both).
    fn fuse(a: &Self, b: &Self) -> candle_core::Result<Self> {
        Self::from_parts(
            Tensor::cat(&[&a.weight, &b.weight], 0)?,
            Tensor::cat(&[&a.bias, &b.bias], 0)?,
        )
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        if let Some(f) = self.fast.as_ref().filter(|_| fast_input(x)) {
            return f.forward(x);
        }
        if let Some(y) = train_conv(x, &self.weight.unsqueeze(2)?, &self.bias, 1, 0)? {
            return Ok(y);
        }
        let (xs, b, t) = frames(x)?;
        let y = xs.conv2d(&self.weight, 0, 1, 1, 1)?;
        unframes(&add_bias4(&y, &self.bias)?, b, t)
    }
}

/// `CogVideoXCausalConv3d` with `pad_mode="first"`, stride 1: the time axis is padded in front
/// with the conv cache (or `k_t - 1` copies of the first frame), H/W are zero-padded by
/// `(k-1)/2`, and the 3D conv runs as a sum of `k_t` per-frame 2D convs over time-shifted
/// views (the fastest of the strategies measured in `reference/candle.md` §2.1).
#[derive(Debug, Clone)]
pub struct CausalConv3d {
    /// `[C', C, k_t, k_h, k_w]`.
    weight: Tensor,
    /// `weight[:, :, kt]` for each temporal tap, `[C', C, k_h, k_w]`.
    taps: Vec<Tensor>,
    bias: Tensor,
    kt: usize,
    pad_hw: usize,
    slot: Option<usize>,
    fast: Option<CpuFrameConv>,
}

impl CausalConv3d {
    /// `vb` points at the `CogVideoXCausalConv3d` module; the weights live under `conv.`.
    pub(crate) fn new(
        cin: usize,
        cout: usize,
        k: usize,
        vb: VarBuilder,
        alloc: &mut SlotAlloc,
    ) -> candle_core::Result<Self> {
        let prefix = vb.prefix();
        let vb = vb.pp("conv");
        let w = vb.get((cout, cin, k, k, k), "weight")?;
        let taps = (0..k)
            .map(|i| w.narrow(2, i, 1)?.squeeze(2)?.contiguous())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let slot = (k > 1).then(|| alloc.alloc(prefix));
        let bias = vb.get(cout, "bias")?;
        let fast = fast_conv(&w, &bias, 1, (k - 1) / 2)?;
        Ok(Self {
            weight: w,
            taps,
            bias,
            kt: k,
            pad_hw: (k - 1) / 2,
            slot,
            fast,
        })
    }

    /// `CogVideoXCausalConv3d.forward(inputs, conv_cache)` on frame-major `[B, T, C, H, W]`.
    pub fn forward(&self, x: &Tensor, cache: &mut ConvCache) -> candle_core::Result<Tensor> {
        self.forward_add(x, cache, None)
    }

    /// `forward(x) + residual` (fused into the GEMM on the CPU fast path).
    pub fn forward_add(
        &self,
        x: &Tensor,
        cache: &mut ConvCache,
        residual: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let (b, t, c, h, w) = x.dims5()?;
        let Some(slot) = self.slot else {
            return self.conv(&[x], residual);
        };
        let keep = self.kt - 1;
        let front = match cache.slots[slot].take() {
            Some(prev) => prev,
            // fake_context_parallel_forward: [inputs[:, :, :1]] * (kernel_size - 1)
            None => x
                .narrow(1, 0, 1)?
                .broadcast_as((b, keep, c, h, w))?
                .contiguous()?,
        };
        // conv_cache = inputs[:, :, -k_t + 1:].clone() of the padded input: a real copy, so the
        // cache does not keep the whole chunk alive.
        let new_cache = if t >= keep {
            x.narrow(1, t - keep, keep)?.force_contiguous()?
        } else {
            Tensor::cat(&[&front.narrow(1, t, keep - t)?, x], 1)?
        };
        let y = self.conv(&[&front, x], residual)?;
        cache.slots[slot] = Some(new_cache);
        Ok(y)
    }

    /// The conv over the frames of `parts` concatenated along time (no time padding).
    fn conv(&self, parts: &[&Tensor], residual: Option<&Tensor>) -> candle_core::Result<Tensor> {
        if let Some(f) = &self.fast {
            if parts.iter().all(|p| fast_input(p)) && residual.is_none_or(untracked1) {
                return f.forward_parts(parts, residual);
            }
        }
        let padded = if parts.len() == 1 {
            parts[0].clone()
        } else {
            Tensor::cat(parts, 1)?
        };
        if let Some(y) = train_conv(&padded, &self.weight, &self.bias, 1, self.pad_hw)? {
            return match residual {
                Some(r) => y + r,
                None => Ok(y),
            };
        }
        let (b, tp, c, h, w) = padded.dims5()?;
        let t_out = tp + 1 - self.kt;
        let mut acc: Option<Tensor> = None;
        for (i, tap) in self.taps.iter().enumerate() {
            let xs = padded.narrow(1, i, t_out)?.reshape((b * t_out, c, h, w))?;
            let y = xs.conv2d(tap, self.pad_hw, 1, 1, 1)?;
            acc = Some(match acc {
                None => y,
                Some(a) => (a + y)?,
            });
        }
        let y = unframes(&add_bias4(&acc.expect("k_t >= 1"), &self.bias)?, b, t_out)?;
        match residual {
            Some(r) => y + r,
            None => Ok(y),
        }
    }
}

/// `nn.GroupNorm` over a frame-major 5D chunk: statistics per (sample, group) over the group's
/// channels × all T × H × W of the chunk, as upstream's GroupNorm on `[B, C, T, H, W]`; computed
/// in f32 whatever the weight dtype.
#[derive(Debug, Clone)]
pub struct GroupNorm3d {
    weight: Tensor,
    bias: Tensor,
    groups: usize,
    eps: f64,
    /// Host copies of γ, β for the fused CPU kernel.
    host: Option<(Vec<f32>, Vec<f32>)>,
}

impl GroupNorm3d {
    pub fn new(
        channels: usize,
        groups: usize,
        eps: f64,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let weight = vb.get(channels, "weight")?.to_dtype(DType::F32)?;
        let bias = vb.get(channels, "bias")?.to_dtype(DType::F32)?;
        let host = if weight.device().is_cpu() && untracked(&[&weight, &bias]) {
            Some((weight.to_vec1::<f32>()?, bias.to_vec1::<f32>()?))
        } else {
            None
        };
        Ok(Self {
            weight,
            bias,
            groups,
            eps,
            host,
        })
    }

    /// The normalised, affine-transformed `x` in f32 (candle ops; any device).
    fn forward_f32(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = x.to_dtype(DType::F32)?;
        group_norm_candle(&x, &self.weight, &self.bias, self.groups, self.eps)
    }

    /// `GroupNorm(x)`, then `· y + b` when `yb` = `[B, T, 2C, H, W]` (SpatialNorm3D), then SiLU
    /// when `silu`; one fused pass on the CPU (f32), candle ops elsewhere.
    fn forward_fused(
        &self,
        x: &Tensor,
        yb: Option<&Tensor>,
        silu: bool,
    ) -> candle_core::Result<Tensor> {
        if let Some((g, b)) = &self.host {
            if fast_input(x) && yb.is_none_or(fast_input) {
                return group_norm_act(x, g, b, self.groups, self.eps, yb, silu);
            }
        }
        let c = x.dim(2)?;
        let mut y = if CpuFrameConv::accepts(&self.weight) {
            group_norm_train(
                &x.to_dtype(DType::F32)?,
                &self.weight,
                &self.bias,
                self.groups,
                self.eps,
            )?
        } else {
            self.forward_f32(x)?
        };
        if let Some(yb) = yb {
            let yb = yb.to_dtype(DType::F32)?;
            y = y.mul(&yb.narrow(2, 0, c)?)?.add(&yb.narrow(2, c, c)?)?;
        }
        if silu {
            y = y.silu()?;
        }
        y.to_dtype(x.dtype())
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_fused(x, None, false)
    }

    /// `SiLU(GroupNorm(x))`.
    pub fn forward_silu(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_fused(x, None, true)
    }
}

/// Source indices of PyTorch's legacy `mode="nearest"` resize from `n_in` to `n_out`
/// (`aten/src/ATen/native/UpSample.h::nearest_idx`: float scale `in/out`, floor, clamp).
pub fn nearest_indices(n_in: usize, n_out: usize) -> Vec<u32> {
    if n_in == n_out {
        return (0..n_out as u32).collect();
    }
    if n_out == 2 * n_in {
        return (0..n_out as u32).map(|i| i >> 1).collect();
    }
    let scale = n_in as f32 / n_out as f32;
    (0..n_out)
        .map(|i| ((i as f32 * scale).floor() as usize).min(n_in - 1) as u32)
        .collect()
}

fn select(x: &Tensor, dim: usize, idx: Vec<u32>) -> candle_core::Result<Tensor> {
    if idx.len() == x.dim(dim)? && idx.iter().enumerate().all(|(i, &j)| i as u32 == j) {
        return Ok(x.clone());
    }
    let ids = Tensor::new(idx, x.device())?;
    // index_select only takes contiguous inputs.
    x.contiguous()?.index_select(&ids, dim)
}

/// `F.interpolate(zq, size=(T, H, W))` (nearest) on frame-major `[B, T, C, H, W]`.
fn interpolate_nearest(zq: &Tensor, t: usize, h: usize, w: usize) -> candle_core::Result<Tensor> {
    let (_, tz, _, hz, wz) = zq.dims5()?;
    let z = select(zq, 1, nearest_indices(tz, t))?;
    let z = select(&z, 3, nearest_indices(hz, h))?;
    select(&z, 4, nearest_indices(wz, w))
}

/// The latent `zq` resized to a feature map's (T, H, W) as `CogVideoXSpatialNorm3D.forward`
/// does (for odd T > 1 the first frame is resized on its own).
pub fn spatial_norm_zq(zq: &Tensor, t: usize, h: usize, w: usize) -> candle_core::Result<Tensor> {
    let tz = zq.dim(1)?;
    if t > 1 && t % 2 == 1 {
        let first = interpolate_nearest(&zq.narrow(1, 0, 1)?, 1, h, w)?;
        let rest = interpolate_nearest(&zq.narrow(1, 1, tz - 1)?, t - 1, h, w)?;
        Tensor::cat(&[&first, &rest], 1)
    } else {
        interpolate_nearest(zq, t, h, w)
    }
}

/// Resized `zq` per feature-map shape, shared by every SpatialNorm3D of one decoder chunk (the
/// resize only depends on the target shape).
#[derive(Default)]
pub struct ZqMemo {
    entries: Vec<((usize, usize, usize), Tensor)>,
}

impl ZqMemo {
    pub fn get(
        &mut self,
        zq: &Tensor,
        t: usize,
        h: usize,
        w: usize,
    ) -> candle_core::Result<Tensor> {
        if let Some((_, z)) = self.entries.iter().find(|(k, _)| *k == (t, h, w)) {
            return Ok(z.clone());
        }
        let z = spatial_norm_zq(zq, t, h, w)?;
        self.entries.push(((t, h, w), z.clone()));
        Ok(z)
    }
}

/// `CogVideoXSpatialNorm3D`: `GroupNorm(f) * conv_y(zq) + conv_b(zq)` (GroupNorm eps is 1e-6
/// regardless of `norm_eps`, as upstream hard-codes it).
#[derive(Debug, Clone)]
pub struct SpatialNorm3d {
    norm_layer: GroupNorm3d,
    /// conv_y and conv_b fused along output channels (built from their weights: the
    /// concatenation is recorded by autograd, so training reaches both).
    conv_yb: PointConv,
}

/// Upstream `CogVideoXSpatialNorm3D` builds its GroupNorm with a literal `eps=1e-6`.
const SPATIAL_NORM_EPS: f64 = 1e-6;

impl SpatialNorm3d {
    pub fn new(
        f_channels: usize,
        zq_channels: usize,
        groups: usize,
        vb: VarBuilder,
    ) -> candle_core::Result<Self> {
        let norm_layer =
            GroupNorm3d::new(f_channels, groups, SPATIAL_NORM_EPS, vb.pp("norm_layer"))?;
        let conv_y = PointConv::new(zq_channels, f_channels, vb.pp("conv_y").pp("conv"))?;
        let conv_b = PointConv::new(zq_channels, f_channels, vb.pp("conv_b").pp("conv"))?;
        Ok(Self {
            norm_layer,
            conv_yb: PointConv::fuse(&conv_y, &conv_b)?,
        })
    }

    /// `CogVideoXSpatialNorm3D.forward(f, zq)`, then SiLU when `silu`.
    pub fn forward(
        &self,
        f: &Tensor,
        zq: &Tensor,
        memo: &mut ZqMemo,
        silu: bool,
    ) -> candle_core::Result<Tensor> {
        let (_, t, _, h, w) = f.dims5()?;
        let z = memo.get(zq, t, h, w)?;
        let yb = self.conv_yb.forward(&z)?;
        self.norm_layer.forward_fused(f, Some(&yb), silu)
    }
}

/// A resnet norm: GroupNorm in the encoder, SpatialNorm3D in the decoder.
#[derive(Debug, Clone)]
pub enum Norm {
    Group(GroupNorm3d),
    Spatial(SpatialNorm3d),
}

impl Norm {
    /// `SiLU(norm(x [, zq]))`.
    fn forward_silu(
        &self,
        x: &Tensor,
        zq: Option<&Tensor>,
        memo: &mut ZqMemo,
    ) -> candle_core::Result<Tensor> {
        match (self, zq) {
            (Norm::Group(n), _) => n.forward_silu(x),
            (Norm::Spatial(n), Some(z)) => n.forward(x, z, memo, true),
            (Norm::Spatial(_), None) => candle_core::bail!("SpatialNorm3D needs the latent zq"),
        }
    }
}

/// `CogVideoXResnetBlock3D` with `temb_channels=0`, dropout 0, `conv_shortcut=False` (how both
/// the encoder and the decoder build it).
#[derive(Debug, Clone)]
pub struct ResnetBlock3d {
    norm1: Norm,
    conv1: CausalConv3d,
    norm2: Norm,
    conv2: CausalConv3d,
    conv_shortcut: Option<PointConv>,
}

/// Kernel size of every resnet / in / out causal conv.
const RESNET_KERNEL: usize = 3;

impl ResnetBlock3d {
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        cin: usize,
        cout: usize,
        groups: usize,
        eps: f64,
        spatial_norm_dim: Option<usize>,
        vb: VarBuilder,
        alloc: &mut SlotAlloc,
    ) -> candle_core::Result<Self> {
        let norm = |c: usize, vb: VarBuilder| -> candle_core::Result<Norm> {
            Ok(match spatial_norm_dim {
                None => Norm::Group(GroupNorm3d::new(c, groups, eps, vb)?),
                Some(zc) => Norm::Spatial(SpatialNorm3d::new(c, zc, groups, vb)?),
            })
        };
        let norm1 = norm(cin, vb.pp("norm1"))?;
        let conv1 = CausalConv3d::new(cin, cout, RESNET_KERNEL, vb.pp("conv1"), alloc)?;
        let norm2 = norm(cout, vb.pp("norm2"))?;
        let conv2 = CausalConv3d::new(cout, cout, RESNET_KERNEL, vb.pp("conv2"), alloc)?;
        let conv_shortcut = if cin != cout {
            Some(PointConv::new(cin, cout, vb.pp("conv_shortcut"))?)
        } else {
            None
        };
        Ok(Self {
            norm1,
            conv1,
            norm2,
            conv2,
            conv_shortcut,
        })
    }

    pub fn forward(
        &self,
        x: &Tensor,
        zq: Option<&Tensor>,
        cache: &mut ConvCache,
        memo: &mut ZqMemo,
    ) -> candle_core::Result<Tensor> {
        let h = self.norm1.forward_silu(x, zq, memo)?;
        let h = self.conv1.forward(&h, cache)?;
        let h = self.norm2.forward_silu(&h, zq, memo)?;
        let x = match &self.conv_shortcut {
            Some(c) => c.forward(x)?,
            None => x.clone(),
        };
        // hidden_states + inputs, fused into conv2.
        self.conv2.forward_add(&h, cache, Some(&x))
    }
}

/// `CogVideoXDownsample3D` (kernel 3, stride 2, padding 0): optional ×2 time average (first
/// frame kept alone when T is odd), then a `(0, 1, 0, 1)` zero pad and a strided per-frame conv.
#[derive(Debug, Clone)]
pub struct Downsample3d {
    conv: FrameConv2d,
    compress_time: bool,
}

impl Downsample3d {
    pub fn new(channels: usize, compress_time: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            conv: FrameConv2d::new(channels, channels, 3, 2, 0, vb.pp("conv"))?,
            compress_time,
        })
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let x = if self.compress_time {
            let (b, t, c, h, w) = x.dims5()?;
            // avg_pool1d(kernel 2, stride 2) over time: mean of frame pairs (a trailing odd frame
            // would be dropped, as by avg_pool1d).
            let pairs = |x: &Tensor| -> candle_core::Result<Tensor> {
                let n = x.dim(1)? / 2;
                x.narrow(1, 0, 2 * n)?
                    .reshape((b, n, 2, c, h, w))?
                    .sum(2)?
                    .affine(0.5, 0.0)
            };
            if t % 2 == 1 {
                if t == 1 {
                    x.clone()
                } else {
                    let rest = pairs(&x.narrow(1, 1, t - 1)?)?;
                    Tensor::cat(&[&x.narrow(1, 0, 1)?, &rest], 1)?
                }
            } else {
                pairs(x)?
            }
        } else {
            x.clone()
        };
        let x = x.pad_with_zeros(D::Minus1, 0, 1)?.pad_with_zeros(3, 0, 1)?;
        self.conv.forward(&x)
    }
}

/// `CogVideoXUpsample3D` (kernel 3, stride 1, padding 1): nearest ×2 in H, W and, with
/// `compress_time`, ×2 in time except for the first frame of an odd-length chunk.
#[derive(Debug, Clone)]
pub struct Upsample3d {
    conv: FrameConv2d,
    compress_time: bool,
}

impl Upsample3d {
    pub fn new(channels: usize, compress_time: bool, vb: VarBuilder) -> candle_core::Result<Self> {
        Ok(Self {
            conv: FrameConv2d::new(channels, channels, 3, 1, 1, vb.pp("conv"))?,
            compress_time,
        })
    }

    /// Source frame of each output frame.
    fn time_indices(&self, t: usize) -> Vec<u32> {
        if !self.compress_time || t == 1 {
            return (0..t as u32).collect();
        }
        if t % 2 == 1 {
            std::iter::once(0)
                .chain((1..t as u32).flat_map(|i| [i, i]))
                .collect()
        } else {
            (0..t as u32).flat_map(|i| [i, i]).collect()
        }
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        let (b, t, c, h, w) = x.dims5()?;
        if fast_input(x) {
            return self
                .conv
                .forward(&upsample2x_frames(x, &self.time_indices(t))?);
        }
        let x = select(x, 1, self.time_indices(t))?;
        let t2 = x.dim(1)?;
        let x = x
            .reshape((b * t2, c, h, w))?
            .upsample_nearest2d(2 * h, 2 * w)?
            .reshape((b, t2, c, 2 * h, 2 * w))?;
        self.conv.forward(&x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn nearest_matches_torch_rules() {
        assert_eq!(nearest_indices(2, 4), vec![0, 0, 1, 1]);
        assert_eq!(nearest_indices(3, 9), vec![0, 0, 0, 1, 1, 1, 2, 2, 2]);
        assert_eq!(nearest_indices(4, 3), vec![0, 1, 2]);
        assert_eq!(nearest_indices(1, 3), vec![0, 0, 0]);
    }

    #[test]
    fn causal_conv_cache_equals_one_pass() -> candle_core::Result<()> {
        // One pass over 5 frames == chunks [0:1], [1:3], [3:5] with the cache, on both the CPU
        // fast path (f32) and the generic candle path (f64).
        let dev = Device::Cpu;
        for dtype in [DType::F32, DType::F64] {
            let ts = std::collections::HashMap::from([
                (
                    "c.conv.weight".to_string(),
                    Tensor::randn(0f32, 1., (3, 2, 3, 3, 3), &dev)?,
                ),
                ("c.conv.bias".to_string(), Tensor::randn(0f32, 1., 3, &dev)?),
            ]);
            let vb = VarBuilder::from_tensors(ts, dtype, &dev);
            let mut alloc = SlotAlloc::default();
            let conv = CausalConv3d::new(2, 3, 3, vb.pp("c"), &mut alloc)?;
            assert_eq!(alloc.names, vec!["c".to_string()]);
            assert_eq!(conv.fast.is_some(), dtype == DType::F32);
            let x = Tensor::randn(0f32, 1., (2, 5, 2, 4, 4), &dev)?.to_dtype(dtype)?;
            let full = conv.forward(&x, &mut ConvCache::new(1))?;
            let mut cache = ConvCache::new(1);
            let parts = [(0, 1), (1, 2), (3, 2)]
                .iter()
                .map(|&(a, n)| conv.forward(&x.narrow(1, a, n)?, &mut cache))
                .collect::<candle_core::Result<Vec<_>>>()?;
            let chunked = Tensor::cat(&parts, 1)?;
            let d = (full - chunked)?
                .abs()?
                .flatten_all()?
                .max(0)?
                .to_dtype(DType::F32)?
                .to_scalar::<f32>()?;
            assert!(d < 1e-4, "{dtype:?}: {d}");
            assert_eq!(cache.get(0).unwrap().dims(), &[2, 2, 2, 4, 4]);
        }
        Ok(())
    }

    #[test]
    fn up_and_down_sample_time_rules() -> candle_core::Result<()> {
        let dev = Device::Cpu;
        let vm = candle_nn::VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let up = Upsample3d::new(4, true, vb.pp("u"))?;
        assert_eq!(up.time_indices(3), vec![0, 1, 1, 2, 2]);
        assert_eq!(up.time_indices(2), vec![0, 0, 1, 1]);
        assert_eq!(up.time_indices(1), vec![0]);
        let down = Downsample3d::new(4, true, vb.pp("d"))?;
        let x = Tensor::zeros((1, 9, 4, 8, 8), DType::F32, &dev)?;
        assert_eq!(down.forward(&x)?.dims(), &[1, 5, 4, 4, 4]);
        let x = Tensor::zeros((1, 8, 4, 8, 8), DType::F32, &dev)?;
        assert_eq!(down.forward(&x)?.dims(), &[1, 4, 4, 4, 4]);
        Ok(())
    }
}
