//! CPU f32 fast path for the VAE's per-frame convolutions (3D causal convs and the 2D convs of
//! the up/down samplers): im2col of a band of output rows with whole-row memcpys, then one
//! GEMM `[C_out, K] x [K, pixels]` straight into the output, bias pre-filled; bands of all frames
//! are spread over the worker threads; small "same" convs take the bit-identical direct kernel of
//! `conv_direct.rs` instead. candle 0.11's CPU conv2d builds its im2col one element at
//! a time and spent ~70% of a decode there (perf), hence this kernel. Other devices/dtypes use
//! candle's conv2d. Inference only: the result is not tracked for backprop, so `layers.rs` calls
//! these kernels only when no input or weight tracks gradients.

use super::conv_direct::{forward_rows, pad_planes, Geometry};
use candle_core::{DType, Device, Storage, Tensor};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

/// im2col band budget per thread, in f32 elements (8 MiB: fits the L2+L3 of one core's share).
const COL_BUDGET: usize = 1 << 21;

/// Output pixels per task of the direct kernel: enough work per task to hide the hand-off,
/// enough tasks to keep the threads of a small frame busy.
const DIRECT_BAND_PIXELS: usize = 2048;

/// A convolution over frames: `[B, T_in, C, H, W]` -> `[B, T_in - k_t + 1, C_out, H_out, W_out]`
/// (temporal taps over consecutive frames, spatial zero padding, no time padding).
#[derive(Debug, Clone)]
pub struct CpuFrameConv {
    /// `[C_out, K]`, K ordered (k_t, C_in, k_h, k_w).
    w: Arc<Vec<f32>>,
    bias: Arc<Vec<f32>>,
    co: usize,
    c: usize,
    kt: usize,
    kh: usize,
    kw: usize,
    stride: usize,
    pad: usize,
    /// The direct kernel of `conv_direct.rs` where it applies (`false`: im2col + GEMM always).
    direct: bool,
}

pub(crate) struct SendPtr(pub(crate) *mut f32);
// SAFETY: tasks write disjoint output regions (one band of one frame each).
unsafe impl Sync for SendPtr {}
unsafe impl Send for SendPtr {}

impl SendPtr {
    pub(crate) fn get(&self) -> *mut f32 {
        self.0
    }
}

fn cpu_f32(t: &Tensor) -> candle_core::Result<Vec<f32>> {
    t.flatten_all()?.to_vec1::<f32>()
}

impl CpuFrameConv {
    /// `weight` `[C_out, C_in, k_t, k_h, k_w]`; `None` unless the weights are f32 on the CPU.
    pub fn new(
        weight: &Tensor,
        bias: &Tensor,
        stride: usize,
        pad: usize,
    ) -> candle_core::Result<Option<Self>> {
        if !weight.device().is_cpu() || weight.dtype() != DType::F32 {
            return Ok(None);
        }
        let (co, c, kt, kh, kw) = weight.dims5()?;
        let w = cpu_f32(&weight.permute((0, 2, 1, 3, 4))?.contiguous()?)?;
        Ok(Some(Self {
            w: Arc::new(w),
            bias: Arc::new(cpu_f32(bias)?),
            co,
            c,
            kt,
            kh,
            kw,
            stride,
            pad,
            direct: true,
        }))
    }

    /// Chooses whether the direct kernel may run (it is bit-identical to im2col + GEMM).
    pub(crate) fn with_direct(mut self, direct: bool) -> Self {
        self.direct = direct;
        self
    }

    /// Input channels.
    pub(crate) fn channels(&self) -> usize {
        self.c
    }

    /// Temporal kernel size (input frames per output frame).
    pub(crate) fn temporal_taps(&self) -> usize {
        self.kt
    }

    /// `(H_out, W_out)` of `h × w` input frames.
    fn output_hw(&self, h: usize, w: usize) -> (usize, usize) {
        (
            (h + 2 * self.pad - self.kh) / self.stride + 1,
            (w + 2 * self.pad - self.kw) / self.stride + 1,
        )
    }

    /// The output shape `[B, T - k_t + 1, C_out, H_out, W_out]` of `[B, T, C, H, W]` input.
    pub(crate) fn output_shape(
        &self,
        b: usize,
        t: usize,
        h: usize,
        w: usize,
    ) -> candle_core::Shape {
        let (ho, wo) = self.output_hw(h, w);
        (b, t + 1 - self.kt, self.co, ho, wo).into()
    }

    /// Whether `x` can take this path (CPU, f32).
    pub fn accepts(x: &Tensor) -> bool {
        x.device().is_cpu() && x.dtype() == DType::F32
    }

    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.forward_parts(&[x], None)
    }

    /// The conv over the frames of `parts` concatenated along T (no copy of the concatenation),
    /// optionally adding `residual` `[B, T_out, C_out, H_out, W_out]` (fused into the GEMM's
    /// pre-filled destination, like `conv(x) + residual`).
    pub fn forward_parts(
        &self,
        parts: &[&Tensor],
        residual: Option<&Tensor>,
    ) -> candle_core::Result<Tensor> {
        let (b, _, c, h, w) = parts[0].dims5()?;
        let mut tp = 0;
        for p in parts {
            let (pb, pt, pc, ph, pw) = p.dims5()?;
            if (pb, pc, ph, pw) != (b, c, h, w) || pc != self.c {
                candle_core::bail!(
                    "frame conv: expected parts [{b}, T, {}, {h}, {w}], got {:?}",
                    self.c,
                    p.dims()
                );
            }
            tp += pt;
        }
        if tp < self.kt {
            candle_core::bail!(
                "frame conv: {tp} frames for a temporal kernel of {}",
                self.kt
            );
        }
        let (ho, wo) = self.output_hw(h, w);
        let t_out = tp - self.kt + 1;
        let conts = parts
            .iter()
            .map(|p| p.contiguous())
            .collect::<candle_core::Result<Vec<_>>>()?;
        let guards: Vec<_> = conts.iter().map(|p| p.storage_and_layout()).collect();
        let mut slices: Vec<(&[f32], usize)> = Vec::with_capacity(parts.len());
        for ((st, l), p) in guards.iter().zip(conts.iter()) {
            match &**st {
                Storage::Cpu(s) => {
                    slices.push((&s.as_slice::<f32>()?[l.start_offset()..], p.dim(1)?))
                }
                _ => candle_core::bail!("frame conv: CPU tensor expected"),
            }
        }
        let res = match residual {
            Some(r) => {
                if r.dims() != [b, t_out, self.co, ho, wo] {
                    candle_core::bail!(
                        "frame conv: residual {:?} does not match the output",
                        r.dims()
                    );
                }
                Some(r.contiguous()?.flatten_all()?.to_vec1::<f32>()?)
            }
            None => None,
        };
        let out = self.forward_slices(&slices, (b, c, h, w), res.as_deref());
        drop(guards);
        Tensor::from_vec(out, (b, t_out, self.co, ho, wo), &Device::Cpu)
    }

    /// The conv over frame-major `[B, T_i, C, H, W]` data `parts` (`(data, T_i)`, concatenated
    /// along T; shapes checked by the caller), plus `residual` of the output's shape.
    pub(crate) fn forward_slices(
        &self,
        slices: &[(&[f32], usize)],
        (b, c, h, w): (usize, usize, usize, usize),
        res: Option<&[f32]>,
    ) -> Vec<f32> {
        let tp: usize = slices.iter().map(|s| s.1).sum();
        let (ho, wo) = self.output_hw(h, w);
        let t_out = tp - self.kt + 1;
        let plane_out = ho * wo;
        let frame_out = self.co * plane_out;
        let frame_in = c * h * w;
        // Frame `f` (of the virtual concatenation) of sample `bi`.
        let frame = |bi: usize, mut f: usize| -> &[f32] {
            for &(data, pt) in slices {
                if f < pt {
                    return &data[(bi * pt + f) * frame_in..][..frame_in];
                }
                f -= pt;
            }
            unreachable!("frame index checked against tp")
        };
        let k = self.kt * self.c * self.kh * self.kw;
        let geo = self.geometry(h, w);
        if self.direct && geo.direct(self.stride, self.kh, self.kw) {
            return self.forward_direct(&geo, b, tp, &frame, res);
        }
        let rows_per_band = (COL_BUDGET / (k * wo).max(1)).clamp(1, ho);
        let n_bands = ho.div_ceil(rows_per_band);
        let mut out = vec![0f32; b * t_out * frame_out];
        let n_tasks = b * t_out * n_bands;
        let out_ptr = SendPtr(out.as_mut_ptr());
        let col_len = k * rows_per_band * wo;
        par_tasks(n_tasks, col_len, |task, col| {
            let band = task % n_bands;
            let fo = task / n_bands; // bi * t_out + t
            let (bi, ti) = (fo / t_out, fo % t_out);
            let y0 = band * rows_per_band;
            let y1 = (y0 + rows_per_band).min(ho);
            let p = (y1 - y0) * wo;
            let srcs: Vec<&[f32]> = (0..self.kt).map(|i| frame(bi, ti + i)).collect();
            self.im2col(&srcs, h, w, wo, y0, y1, &mut col[..k * p]);
            // SAFETY: this task owns rows y0..y1 of every channel of output frame `fo`.
            unsafe {
                let base = fo * frame_out + y0 * wo;
                let dst = out_ptr.get().add(base);
                self.prefill(dst, res.map(|r| &r[base..]), plane_out, p);
                gemm::gemm(
                    self.co,
                    p,
                    k,
                    dst,
                    1,
                    plane_out as isize,
                    true,
                    self.w.as_ptr(),
                    1,
                    k as isize,
                    col.as_ptr(),
                    1,
                    p as isize,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    gemm::Parallelism::None,
                );
            }
        });
        out
    }

    /// Fills `len` outputs of every channel plane (`plane_out` apart from `dst`) with the bias,
    /// or with `res` (laid out like `dst`) + bias: the destination the GEMM / direct kernel adds
    /// the conv onto.
    ///
    /// # Safety
    /// `dst` must hold `C_out` planes of `len` writable outputs, `plane_out` apart, owned by the
    /// caller.
    unsafe fn prefill(&self, dst: *mut f32, res: Option<&[f32]>, plane_out: usize, len: usize) {
        for co in 0..self.co {
            let row = std::slice::from_raw_parts_mut(dst.add(co * plane_out), len);
            let bv = self.bias[co];
            match res {
                Some(r) => {
                    let rr = &r[co * plane_out..][..len];
                    row.iter_mut().zip(rr).for_each(|(d, &x)| *d = x + bv);
                }
                None => row.fill(bv),
            }
        }
    }

    /// `W` as `[C_out, K]`, K ordered (k_t, C_in, k_h, k_w): im2col's row order.
    pub(crate) fn weights(&self) -> &[f32] {
        &self.w
    }

    /// The shape seen by the direct kernels (`conv_direct.rs`), for `h × w` input frames.
    pub(crate) fn geometry(&self, h: usize, w: usize) -> Geometry {
        Geometry {
            c: self.c,
            co: self.co,
            kt: self.kt,
            k: self.kh,
            pad: self.pad,
            h,
            w,
        }
    }

    /// The forward through the direct kernel: every input frame zero-padded once, then bands of
    /// output rows over the worker threads, as the GEMM path.
    fn forward_direct<'a>(
        &self,
        geo: &Geometry,
        b: usize,
        tp: usize,
        frame: &(dyn Fn(usize, usize) -> &'a [f32] + Sync),
        res: Option<&[f32]>,
    ) -> Vec<f32> {
        let (h, w) = (geo.h, geo.w);
        let pf = geo.padded_frame();
        let mut padded = vec![0f32; b * tp * pf];
        for (i, dst) in padded.chunks_exact_mut(pf).enumerate() {
            pad_planes(frame(i / tp, i % tp), h, w, self.pad, dst);
        }
        let offs = geo.tap_offsets();
        let t_out = tp - self.kt + 1;
        let plane_out = h * w;
        let frame_out = self.co * plane_out;
        let rows_per_band = (DIRECT_BAND_PIXELS / w).clamp(1, h);
        let n_bands = h.div_ceil(rows_per_band);
        let mut out = vec![0f32; b * t_out * frame_out];
        let out_ptr = SendPtr(out.as_mut_ptr());
        par_tasks(b * t_out * n_bands, 0, |task, _| {
            let band = task % n_bands;
            let fo = task / n_bands;
            let (bi, ti) = (fo / t_out, fo % t_out);
            let y0 = band * rows_per_band;
            let y1 = (y0 + rows_per_band).min(h);
            // SAFETY: this task owns rows y0..y1 of every channel of output frame `fo`; the
            // padded frames ti..ti + k_t of sample bi hold every tap of those rows.
            unsafe {
                let dst = out_ptr.get().add(fo * frame_out);
                let base = fo * frame_out + y0 * w;
                self.prefill(
                    dst.add(y0 * w),
                    res.map(|r| &r[base..]),
                    plane_out,
                    (y1 - y0) * w,
                );
                let src = padded.as_ptr().add((bi * tp + ti) * pf);
                forward_rows(geo, &self.w, &offs, src, y0, y1, dst, plane_out);
            }
        });
        out
    }

    /// Rows `(k_t, c, k_h, k_w)` x pixels of output rows `y0..y1`; `srcs` are the `k_t` input
    /// frames `[C, H, W]` of the output frame.
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn im2col(
        &self,
        srcs: &[&[f32]],
        h: usize,
        w: usize,
        wo: usize,
        y0: usize,
        y1: usize,
        col: &mut [f32],
    ) {
        let p = (y1 - y0) * wo;
        let (s, pad) = (self.stride, self.pad as isize);
        let mut r = 0;
        for src in srcs.iter().take(self.kt) {
            for ci in 0..self.c {
                let plane = &src[ci * h * w..][..h * w];
                for ky in 0..self.kh {
                    for kx in 0..self.kw {
                        let dst = &mut col[r * p..(r + 1) * p];
                        r += 1;
                        let dx = kx as isize - pad;
                        // Output columns whose input column lies inside the row (stride 1).
                        let lo = (-dx).clamp(0, wo as isize) as usize;
                        let hi = (w as isize - dx).clamp(0, wo as isize) as usize;
                        for (oy, drow) in (y0..y1).zip(dst.chunks_exact_mut(wo)) {
                            let iy = (oy * s) as isize + ky as isize - pad;
                            if iy < 0 || iy >= h as isize {
                                drow.fill(0.0);
                                continue;
                            }
                            let srow = &plane[iy as usize * w..][..w];
                            if s == 1 {
                                drow[..lo].fill(0.0);
                                if hi > lo {
                                    let a = (lo as isize + dx) as usize;
                                    drow[lo..hi].copy_from_slice(&srow[a..a + (hi - lo)]);
                                }
                                drow[hi.max(lo)..].fill(0.0);
                            } else {
                                for (ox, d) in drow.iter_mut().enumerate() {
                                    let ix = (ox * s) as isize + dx;
                                    *d = if ix >= 0 && ix < w as isize {
                                        srow[ix as usize]
                                    } else {
                                        0.0
                                    };
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

impl CpuFrameConv {
    /// The adjoint of [`Self::im2col`] over all `ho` output rows: adds each column entry back
    /// onto the input pixel it was copied from; `dst` holds the `k_t` input frames `[C, H, W]`
    /// of the output frame (the backward of the conv w.r.t. its input).
    pub(crate) fn col2im(
        &self,
        col: &[f32],
        h: usize,
        w: usize,
        wo: usize,
        ho: usize,
        dst: &mut [f32],
    ) {
        let p = ho * wo;
        let (s, pad) = (self.stride, self.pad as isize);
        let frame_in = self.c * h * w;
        let mut r = 0;
        for ti in 0..self.kt {
            for ci in 0..self.c {
                let plane = &mut dst[ti * frame_in + ci * h * w..][..h * w];
                for ky in 0..self.kh {
                    for kx in 0..self.kw {
                        let src = &col[r * p..(r + 1) * p];
                        r += 1;
                        let dx = kx as isize - pad;
                        // As im2col: the output columns whose input column is inside the row.
                        let lo = (-dx).clamp(0, wo as isize) as usize;
                        let hi = (w as isize - dx).clamp(0, wo as isize) as usize;
                        for (oy, srow) in src.chunks_exact(wo).enumerate() {
                            let iy = (oy * s) as isize + ky as isize - pad;
                            if iy < 0 || iy >= h as isize {
                                continue;
                            }
                            let row = &mut plane[iy as usize * w..][..w];
                            if s == 1 {
                                if hi > lo {
                                    let a = (lo as isize + dx) as usize;
                                    for (d, &g) in
                                        row[a..a + (hi - lo)].iter_mut().zip(&srow[lo..hi])
                                    {
                                        *d += g;
                                    }
                                }
                                continue;
                            }
                            for (ox, &g) in srow.iter().enumerate() {
                                let ix = (ox * s) as isize + kx as isize - pad;
                                if ix >= 0 && ix < w as isize {
                                    row[ix as usize] += g;
                                }
                            }
                        }
                    }
                }
            }
        }
    }
}

/// Runs `f(task, scratch)` for every task index on rayon's worker pool (candle's thread count),
/// each worker with a scratch buffer of `scratch_len` floats that `f` must write before reading
/// (it holds an earlier call's data). The pool's threads persist: spawning OS threads per call
/// cost ~1000 thread starts per second in VAE training; the scratch persists per thread, as a
/// fresh zeroed buffer per call cost page faults and a memset of megabytes per conv.
pub(crate) fn par_tasks(n_tasks: usize, scratch_len: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    thread_local! {
        static SCRATCH: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    }
    let threads = candle_core::utils::get_num_threads().clamp(1, n_tasks.max(1));
    let next = AtomicUsize::new(0);
    let run = |scratch: &mut [f32]| loop {
        let task = next.fetch_add(1, Ordering::Relaxed);
        if task >= n_tasks {
            break;
        }
        f(task, scratch);
    };
    let work = || {
        SCRATCH.with(|cell| match cell.try_borrow_mut() {
            Ok(mut buf) => {
                if buf.len() < scratch_len {
                    buf.resize(scratch_len, 0.0);
                }
                run(&mut buf[..scratch_len]);
            }
            // A nested call on this thread: a buffer of its own.
            Err(_) => run(&mut vec![0f32; scratch_len]),
        })
    };
    if threads == 1 {
        work();
    } else {
        rayon::scope(|s| {
            for _ in 0..threads {
                s.spawn(|_| work());
            }
        });
    }
}

/// Calls `f` with the f32 data of a contiguous CPU tensor.
pub(crate) fn with_cpu_slice<R>(t: &Tensor, f: impl FnOnce(&[f32]) -> R) -> candle_core::Result<R> {
    let t = t.contiguous()?;
    let (st, l) = t.storage_and_layout();
    match &*st {
        Storage::Cpu(s) => Ok(f(
            &s.as_slice::<f32>()?[l.start_offset()..][..t.elem_count()]
        )),
        _ => candle_core::bail!("CPU tensor expected"),
    }
}

/// `nn.GroupNorm(x)·γ + β` on frame-major `[B, T, C, H, W]` with candle ops, in the inputs' dtype,
/// on any device: statistics per (sample, group) over the group's channels and all T·H·W. The
/// path off the CPU kernels, and the reference they are tested against.
pub(crate) fn group_norm_candle(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    groups: usize,
    eps: f64,
) -> candle_core::Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    let per = (c / groups) * h * w;
    let n = (t * per) as f64;
    let xg = x.reshape((b, t, groups, per))?;
    let mean = (xg.sum_keepdim(3)?.sum_keepdim(1)? / n)?;
    let xc = xg.broadcast_sub(&mean)?;
    let var = (xc.sqr()?.sum_keepdim(3)?.sum_keepdim(1)? / n)?;
    let inv = (var + eps)?.sqrt()?.recip()?;
    let y = xc.broadcast_mul(&inv)?.reshape((b, t, c, h, w))?;
    y.broadcast_mul(&gamma.reshape((1, 1, c, 1, 1))?)?
        .broadcast_add(&beta.reshape((1, 1, c, 1, 1))?)
}

/// GroupNorm's (mean, rstd) of every (sample, group) of frame-major `[B, T, C, plane]` f32
/// data, `dims` = (B, T, C, plane): over the group's channels and all T·plane, accumulated in
/// f64 in two passes (mean, then the centred variance), one task per (sample, group).
pub(crate) fn group_stats(
    xd: &[f32],
    dims: (usize, usize, usize, usize),
    groups: usize,
    eps: f64,
) -> Vec<(f64, f64)> {
    let (b, t, c, plane) = dims;
    let cg = c / groups;
    let n = (t * cg * plane) as f64;
    let mut stats = vec![(0f64, 0f64); b * groups];
    let sp = SendPtr(stats.as_mut_ptr() as *mut f32);
    par_tasks(b * groups, 0, |task, _| {
        let (bi, g) = (task / groups, task % groups);
        let chunk = |ti: usize| &xd[((bi * t + ti) * c + g * cg) * plane..][..cg * plane];
        let mut s = 0f64;
        for ti in 0..t {
            s += chunk(ti).iter().map(|&v| v as f64).sum::<f64>();
        }
        let mean = s / n;
        let mut v = 0f64;
        for ti in 0..t {
            v += chunk(ti)
                .iter()
                .map(|&x| (x as f64 - mean).powi(2))
                .sum::<f64>();
        }
        let rstd = 1.0 / (v / n + eps).sqrt();
        // SAFETY: one task per stats entry.
        unsafe { *(sp.get() as *mut (f64, f64)).add(task) = (mean, rstd) };
    });
    stats
}

/// Fused `GroupNorm` (+ optional SpatialNorm `· y + b`) (+ optional SiLU) on frame-major
/// `[B, T, C, H, W]` f32 CPU data. Statistics per (sample, group) over the group's channels and
/// all T·H·W, accumulated in f64 (two passes: mean, then centred variance); the output is
/// `x·a + b'` with `a = rstd·γ`, `b' = β − mean·a`, as PyTorch's CPU GroupNorm kernel writes it.
/// `yb` is `[B, T, 2C, H, W]`: channels `[0, C)` scale, `[C, 2C)` shift.
pub(crate) fn group_norm_act(
    x: &Tensor,
    gamma: &[f32],
    beta: &[f32],
    groups: usize,
    eps: f64,
    yb: Option<&Tensor>,
    silu: bool,
) -> candle_core::Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    if let Some(yb) = yb {
        if yb.dims() != [b, t, 2 * c, h, w] {
            candle_core::bail!(
                "spatial norm: scale/shift {:?} vs features {:?}",
                yb.dims(),
                x.dims()
            );
        }
    }
    let yb = yb.map(|y| y.contiguous()).transpose()?;
    let dims = (b, t, c, h * w);
    let out = with_cpu_slice(x, |xd| match &yb {
        Some(y) => with_cpu_slice(y, |ybd| {
            group_norm_planes(xd, dims, groups, eps, gamma, beta, Some(ybd), silu)
        }),
        None => Ok(group_norm_planes(
            xd, dims, groups, eps, gamma, beta, None, silu,
        )),
    })??;
    Tensor::from_vec(out, (b, t, c, h, w), &Device::Cpu)
}

/// The arithmetic of [`group_norm_act`] on frame-major `[B, T, C, plane]` f32 data, `dims` =
/// (B, T, C, plane), `ybd` the SpatialNorm scale/shift `[B, T, 2C, plane]`: statistics, then
/// one task per (b, t, c) plane writing `x·a + b'` (· y + b) (SiLU). The training op's forward
/// runs it too, so training and inference normalise with the same bits.
#[allow(clippy::too_many_arguments)]
pub(crate) fn group_norm_planes(
    xd: &[f32],
    dims: (usize, usize, usize, usize),
    groups: usize,
    eps: f64,
    gamma: &[f32],
    beta: &[f32],
    ybd: Option<&[f32]>,
    silu: bool,
) -> Vec<f32> {
    let (b, t, c, plane) = dims;
    let cg = c / groups;
    let stats = group_stats(xd, dims, groups, eps);
    let mut out = vec![0f32; xd.len()];
    let op = SendPtr(out.as_mut_ptr());
    par_tasks(b * t * c, 0, |task, _| {
        let ci = task % c;
        let bt = task / c;
        let bi = bt / t;
        let (mean, rstd) = stats[bi * groups + ci / cg];
        let a = (rstd * gamma[ci] as f64) as f32;
        let sh = beta[ci] - (mean as f32) * a;
        let src = &xd[task * plane..][..plane];
        // SAFETY: one task per output plane.
        let dst = unsafe { std::slice::from_raw_parts_mut(op.get().add(task * plane), plane) };
        match ybd {
            Some(ybd) => {
                let ys = &ybd[(bt * 2 * c + ci) * plane..][..plane];
                let bs = &ybd[(bt * 2 * c + c + ci) * plane..][..plane];
                for i in 0..plane {
                    let v = (src[i] * a + sh) * ys[i] + bs[i];
                    dst[i] = if silu { v / (1.0 + (-v).exp()) } else { v };
                }
            }
            None => {
                for i in 0..plane {
                    let v = src[i] * a + sh;
                    dst[i] = if silu { v / (1.0 + (-v).exp()) } else { v };
                }
            }
        }
    });
    out
}

/// Nearest ×2 in H and W of the frames `src_frames` of a frame-major `[B, T, C, H, W]` f32 CPU
/// tensor (output frame i of each sample copies input frame `src_frames[i]`).
pub(crate) fn upsample2x_frames(x: &Tensor, src_frames: &[u32]) -> candle_core::Result<Tensor> {
    let (b, t, c, h, w) = x.dims5()?;
    let t2 = src_frames.len();
    let (h2, w2) = (2 * h, 2 * w);
    with_cpu_slice(x, |xd| {
        let mut out = vec![0f32; b * t2 * c * h2 * w2];
        let op = SendPtr(out.as_mut_ptr());
        par_tasks(b * t2 * c, 0, |task, _| {
            let ci = task % c;
            let bt = task / c;
            let (bi, ti) = (bt / t2, bt % t2);
            let src = &xd[((bi * t + src_frames[ti] as usize) * c + ci) * h * w..][..h * w];
            // SAFETY: one task per output plane.
            let dst =
                unsafe { std::slice::from_raw_parts_mut(op.get().add(task * h2 * w2), h2 * w2) };
            for y in 0..h {
                let srow = &src[y * w..][..w];
                let (r0, r1) = dst[2 * y * w2..][..2 * w2].split_at_mut(w2);
                for (x, &v) in srow.iter().enumerate() {
                    r0[2 * x] = v;
                    r0[2 * x + 1] = v;
                }
                r1.copy_from_slice(r0);
            }
        });
        Tensor::from_vec(out, (b, t2, c, h2, w2), &Device::Cpu)
    })?
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::test_util::max_abs_diff as max_diff;

    /// Reference: sum over temporal taps of candle's conv2d (the non-CPU path of the VAE).
    fn reference(x: &Tensor, w: &Tensor, bias: &Tensor, stride: usize, pad: usize) -> Tensor {
        let (b, tp, c, h, wd) = x.dims5().unwrap();
        let kt = w.dim(2).unwrap();
        let t_out = tp - kt + 1;
        let mut acc: Option<Tensor> = None;
        for i in 0..kt {
            let xs = x
                .narrow(1, i, t_out)
                .unwrap()
                .reshape((b * t_out, c, h, wd))
                .unwrap();
            let wi = w
                .narrow(2, i, 1)
                .unwrap()
                .squeeze(2)
                .unwrap()
                .contiguous()
                .unwrap();
            let y = xs.conv2d(&wi, pad, stride, 1, 1).unwrap();
            acc = Some(match acc {
                None => y,
                Some(a) => (a + y).unwrap(),
            });
        }
        let y = acc.unwrap();
        let (_, co, ho, wo) = y.dims4().unwrap();
        y.broadcast_add(&bias.reshape((1, co, 1, 1)).unwrap())
            .unwrap()
            .reshape((b, t_out, co, ho, wo))
            .unwrap()
    }

    #[test]
    fn frame_conv_matches_candle_conv2d() {
        let dev = Device::Cpu;
        for (kt, k, stride, pad, h, w) in
            [(3, 3, 1, 1, 7, 5), (1, 3, 2, 0, 9, 8), (1, 1, 1, 0, 4, 6)]
        {
            let x = Tensor::randn(0f32, 1., (2, 4, 3, h, w), &dev).unwrap();
            let wt = Tensor::randn(0f32, 1., (5, 3, kt, k, k), &dev).unwrap();
            let bias = Tensor::randn(0f32, 1., 5, &dev).unwrap();
            let f = CpuFrameConv::new(&wt, &bias, stride, pad).unwrap().unwrap();
            let want = reference(&x, &wt, &bias, stride, pad);
            assert!(max_diff(&f.forward(&x).unwrap(), &want) < 1e-4);
            // Split input parts + fused residual.
            let res = Tensor::randn(0f32, 1., want.dims(), &dev).unwrap();
            let a = x.narrow(1, 0, 1).unwrap();
            let b = x.narrow(1, 1, 3).unwrap();
            let got = f.forward_parts(&[&a, &b], Some(&res)).unwrap();
            assert!(max_diff(&got, &(want + res).unwrap()) < 1e-4);
        }
    }

    #[test]
    fn fused_group_norm_and_upsample_match_candle_ops() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (2, 3, 4, 5, 6), &dev).unwrap();
        let yb = Tensor::randn(0f32, 1., (2, 3, 8, 5, 6), &dev).unwrap();
        let g: Vec<f32> = vec![1.5, 0.5, -1.0, 2.0];
        let b: Vec<f32> = vec![0.1, -0.2, 0.3, 0.0];
        let got = group_norm_act(&x, &g, &b, 2, 1e-6, Some(&yb), true).unwrap();
        // Reference with candle ops.
        let gt = Tensor::new(g.as_slice(), &dev).unwrap();
        let bt = Tensor::new(b.as_slice(), &dev).unwrap();
        let y = group_norm_candle(&x, &gt, &bt, 2, 1e-6).unwrap();
        let y = (y * yb.narrow(2, 0, 4).unwrap()).unwrap() + yb.narrow(2, 4, 4).unwrap();
        let want = y.unwrap().silu().unwrap();
        assert!(max_diff(&got, &want) < 1e-5);

        let up = upsample2x_frames(&x, &[0, 1, 1, 2, 2]).unwrap();
        let idx = Tensor::new(&[0u32, 1, 1, 2, 2], &dev).unwrap();
        let want = x
            .index_select(&idx, 1)
            .unwrap()
            .reshape((10, 4, 5, 6))
            .unwrap()
            .upsample_nearest2d(10, 12)
            .unwrap()
            .reshape((2, 5, 4, 10, 12))
            .unwrap();
        assert_eq!(max_diff(&up, &want), 0.0);
    }
}
