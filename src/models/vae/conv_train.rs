//! The differentiable twin of `conv.rs`'s fused frame convolution, for training on the CPU:
//! a candle custom op whose forward is the same kernel and whose backward is `∂W = Σ_frames ∂Y ·
//! colᵀ`, `∂X = col2im(Wᵀ · ∂Y)` and `∂b = Σ ∂Y` (by the direct kernels of `conv_direct.rs` where
//! they apply, bit-identical to im2col + GEMM). candle's own CPU path
//! (conv2d + conv_transpose2d in its backward) made one demo VAE step take ~25 s; this one is the
//! same arithmetic as `torch.nn.functional.conv3d`'s backward. The bias is inside the op: as a
//! candle broadcast-add its gradient went through candle's single-threaded strided sum.

use super::conv::{par_tasks, CpuFrameConv, SendPtr};
use super::conv_direct::{
    input_grad_frame, pad_planes, pixel_offsets, weight_grad_block, weight_grad_frame,
};
use crate::util::cpu::f32_slice;
use candle_core::{CpuStorage, CustomOp3, Device, Layout, Shape, Storage, Tensor};

/// `[B, T_in, C, H, W]` (frame-major, time already padded) conv `[C_out, C, k_t, k_h, k_w]`
/// plus bias `[C_out]` -> `[B, T_in - k_t + 1, C_out, H_out, W_out]`, recorded for backprop.
/// CPU f32 only.
pub fn frame_conv_train(
    x: &Tensor,
    w: &Tensor,
    bias: &Tensor,
    stride: usize,
    pad: usize,
) -> candle_core::Result<Tensor> {
    x.contiguous()?.apply_op3(
        &w.contiguous()?,
        &bias.contiguous()?,
        FrameConvOp {
            stride,
            pad,
            direct: true,
        },
    )
}

struct FrameConvOp {
    stride: usize,
    pad: usize,
    /// The direct kernels where they apply (`false`: im2col + GEMM throughout, for tests).
    direct: bool,
}

fn cpu_tensor(s: &CpuStorage, l: &Layout, what: &str) -> candle_core::Result<Tensor> {
    let data = f32_slice(s, l, "frame conv (train)", what)?;
    Tensor::from_slice(data, l.shape(), &Device::Cpu)
}

impl FrameConvOp {
    fn kernel(&self, w: &Tensor, bias: &Tensor) -> candle_core::Result<CpuFrameConv> {
        CpuFrameConv::new(w, bias, self.stride, self.pad)?
            .map(|c| c.with_direct(self.direct))
            .ok_or_else(|| candle_core::Error::Msg("frame conv (train): CPU f32 weights".into()))
    }
}

impl CustomOp3 for FrameConvOp {
    fn name(&self) -> &'static str {
        "vae-frame-conv"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let x = f32_slice(s1, l1, "frame conv (train)", "input")?;
        let w = cpu_tensor(s2, l2, "weight")?;
        let bias = cpu_tensor(s3, l3, "bias")?;
        let (b, t, c, h, wd) = l1.shape().dims5()?;
        let conv = self.kernel(&w, &bias)?;
        if c != conv.channels() || t < conv.temporal_taps() {
            candle_core::bail!(
                "frame conv (train): input {:?} for weights {:?}",
                l1.dims(),
                l2.dims()
            );
        }
        let y = conv.forward_slices(&[(x, t)], (b, c, h, wd), None);
        let shape = conv.output_shape(b, t, h, wd);
        Ok((CpuStorage::F32(y), shape))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        bias: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (b, tp, c, h, wd) = x.dims5()?;
        let (co, _, kt, kh, kw) = w.dims5()?;
        let (_, t_out, _, ho, wo) = grad.dims5()?;
        let conv = self.kernel(w, bias)?;
        let k = kt * c * kh * kw;
        let p = ho * wo;
        let frame_in = c * h * wd;
        // The input and ∂Y read in place (both are contiguous here): no copy of either per conv.
        let (xc, gc) = (x.contiguous()?, grad.contiguous()?);
        let (xg, xl) = xc.storage_and_layout();
        let (gg, gl) = gc.storage_and_layout();
        let (xd, gd) = match (&*xg, &*gg) {
            (Storage::Cpu(xs), Storage::Cpu(gs)) => (
                f32_slice(xs, xl, "frame conv (train)", "input")?,
                f32_slice(gs, gl, "frame conv (train)", "output gradient")?,
            ),
            _ => candle_core::bail!("frame conv (train): CPU tensors expected"),
        };
        // W as [C_out, K] with K ordered (k_t, C, k_h, k_w), im2col's row order.
        let wk = conv.weights();
        let mut dx = vec![0f32; xd.len()];
        let mut dw = vec![0f32; b * co * k];
        let (dxp, dwp) = (SendPtr(dx.as_mut_ptr()), SendPtr(dw.as_mut_ptr()));
        let geo = conv.geometry(h, wd);
        let direct_dx = self.direct && geo.direct(self.stride, kh, kw);
        let dw_block = weight_grad_block(&geo, self.stride, kh, kw).filter(|_| self.direct);
        let pf = geo.padded_frame();
        // Scratch per task. ∂W: the sample's zero-padded frames and ∂Yᵀ (direct) or an im2col
        // matrix (GEMM); ∂X: a zero-padded ∂Y frame (direct) or a ∂col matrix (GEMM).
        let w_len = if dw_block.is_some() {
            tp * pf + p * co
        } else {
            k * p
        };
        let x_len = if direct_dx {
            co * geo.hp() * geo.wp()
        } else {
            k * p
        };
        let (offs, pix) = match dw_block {
            Some(_) => (geo.tap_offsets(), pixel_offsets(&geo)),
            None => (Vec::new(), Vec::new()),
        };
        // One task per sample: its input frames and its ∂W partial are its own.
        par_tasks(b, w_len + x_len, |bi, scratch| {
            let (wbuf, xbuf) = scratch.split_at_mut(w_len);
            // SAFETY: task bi alone touches sample bi's ∂X frames and ∂W partial.
            let dxs = unsafe {
                std::slice::from_raw_parts_mut(dxp.get().add(bi * tp * frame_in), tp * frame_in)
            };
            let dws = unsafe { std::slice::from_raw_parts_mut(dwp.get().add(bi * co * k), co * k) };
            let xs = &xd[bi * tp * frame_in..][..tp * frame_in];
            if dw_block.is_some() {
                pad_planes(xs, h, wd, geo.pad, &mut wbuf[..tp * pf]);
            }
            for ti in 0..t_out {
                let g = &gd[(bi * t_out + ti) * co * p..][..co * p];
                match dw_block {
                    Some(block) => {
                        let (xp, gt) = wbuf.split_at_mut(tp * pf);
                        transpose(g, co, p, gt);
                        weight_grad_frame(&geo, &offs, &pix, block, &xp[ti * pf..], gt, dws);
                    }
                    None => {
                        let srcs: Vec<&[f32]> = (0..kt)
                            .map(|i| &xs[(ti + i) * frame_in..][..frame_in])
                            .collect();
                        conv.im2col(&srcs, h, wd, wo, 0, ho, wbuf);
                        weight_grad_gemm(g, wbuf, co, k, p, dws);
                    }
                }
                let dxf = &mut dxs[ti * frame_in..];
                if direct_dx {
                    pad_planes(g, ho, wo, geo.pad, xbuf);
                    input_grad_frame(&geo, wk, xbuf, dxf);
                } else {
                    col_grad_gemm(wk, g, co, k, p, xbuf);
                    conv.col2im(xbuf, h, wd, wo, ho, dxf);
                }
            }
        });
        // ∂b[co] = Σ over samples, frames and pixels of ∂Y.
        let mut db = vec![0f64; co];
        for (i, plane) in gd.chunks_exact(p).enumerate() {
            db[i % co] += plane.iter().map(|&v| v as f64).sum::<f64>();
        }
        let db: Vec<f32> = db.into_iter().map(|v| v as f32).collect();
        let dx = Tensor::from_vec(dx, x.shape(), &Device::Cpu)?;
        let dw = Tensor::from_vec(dw, (b, co, kt, c, kh, kw), &Device::Cpu)?
            .sum(0)?
            .permute((0, 2, 1, 3, 4))?
            .contiguous()?;
        Ok((
            Some(dx),
            Some(dw),
            Some(Tensor::from_vec(db, co, &Device::Cpu)?),
        ))
    }
}

/// `dst[j·rows + i] = src[i·cols + j]` for a `[rows, cols]` matrix.
fn transpose(src: &[f32], rows: usize, cols: usize, dst: &mut [f32]) {
    for (i, row) in src.chunks_exact(cols).take(rows).enumerate() {
        for (j, &v) in row.iter().enumerate() {
            dst[j * rows + i] = v;
        }
    }
}

/// `∂W[co, K] += ∂Y[co, P] · col[K, P]ᵀ` by GEMM.
fn weight_grad_gemm(g: &[f32], col: &[f32], co: usize, k: usize, p: usize, dw: &mut [f32]) {
    assert!(g.len() >= co * p && col.len() >= k * p && dw.len() >= co * k);
    // SAFETY: plain row-major buffers of the sizes asserted.
    unsafe {
        gemm::gemm(
            co,
            k,
            p,
            dw.as_mut_ptr(),
            1,
            k as isize,
            true,
            g.as_ptr(),
            1,
            p as isize,
            col.as_ptr(),
            p as isize,
            1,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `∂col[K, P] = Wᵀ[K, co] · ∂Y[co, P]` by GEMM (`wk` is W as `[co, K]`).
fn col_grad_gemm(wk: &[f32], g: &[f32], co: usize, k: usize, p: usize, dcol: &mut [f32]) {
    assert!(wk.len() >= co * k && g.len() >= co * p && dcol.len() >= k * p);
    // SAFETY: plain row-major buffers of the sizes asserted.
    unsafe {
        gemm::gemm(
            k,
            p,
            co,
            dcol.as_mut_ptr(),
            1,
            p as isize,
            false,
            wk.as_ptr(),
            k as isize,
            1,
            g.as_ptr(),
            1,
            p as isize,
            0.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Var;

    /// The op's gradients equal candle's conv2d autograd (a sum of per-tap 2D convs plus bias).
    #[test]
    fn gradients_match_candle_conv2d() {
        let dev = Device::Cpu;
        for (kt, kk, stride, pad, h, w) in
            [(3, 3, 1, 1, 6, 5), (1, 3, 2, 0, 7, 7), (1, 1, 1, 0, 3, 4)]
        {
            let x =
                Var::from_tensor(&Tensor::randn(0f32, 1., (2, 4, 3, h, w), &dev).unwrap()).unwrap();
            let wt = Var::from_tensor(&Tensor::randn(0f32, 1., (5, 3, kt, kk, kk), &dev).unwrap())
                .unwrap();
            let bias = Var::from_tensor(&Tensor::randn(0f32, 1., 5, &dev).unwrap()).unwrap();
            let y = frame_conv_train(x.as_tensor(), wt.as_tensor(), bias.as_tensor(), stride, pad)
                .unwrap();
            let (_, t_out, _, ho, wo) = y.dims5().unwrap();
            let gy = Tensor::randn(0f32, 1., y.dims(), &dev).unwrap();
            let g = (y * &gy).unwrap().sum_all().unwrap().backward().unwrap();
            let mut acc: Option<Tensor> = None;
            for i in 0..kt {
                let xs = x
                    .as_tensor()
                    .narrow(1, i, t_out)
                    .unwrap()
                    .reshape((2 * t_out, 3, h, w))
                    .unwrap();
                let wi = wt.as_tensor().narrow(2, i, 1).unwrap().squeeze(2).unwrap();
                let yi = xs
                    .conv2d(&wi.contiguous().unwrap(), pad, stride, 1, 1)
                    .unwrap();
                acc = Some(match acc {
                    None => yi,
                    Some(a) => (a + yi).unwrap(),
                });
            }
            let r = acc
                .unwrap()
                .reshape((2, t_out, 5, ho, wo))
                .unwrap()
                .broadcast_add(&bias.as_tensor().reshape((1, 1, 5, 1, 1)).unwrap())
                .unwrap();
            let gr = (r * &gy).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [x.as_tensor(), wt.as_tensor(), bias.as_tensor()] {
                let d = crate::test_util::max_abs_diff(g.get(v).unwrap(), gr.get(v).unwrap());
                assert!(d < 1e-3, "k_t {kt} k {kk} stride {stride}: {d}");
            }
        }
    }

    /// The direct ∂X and ∂W kernels give the im2col + GEMM gradients bit for bit.
    #[test]
    fn direct_backward_is_bit_identical_to_im2col_gemm() {
        // Without AVX2 + FMA the direct kernels do not run: nothing to compare.
        if !super::super::conv_direct::kernels_available() {
            return;
        }
        let dev = Device::Cpu;
        let bits = |t: &Tensor| -> Vec<u32> {
            let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            v.into_iter().map(f32::to_bits).collect()
        };
        for (c, co, kt, k, pad, h, w) in [
            (8, 8, 3, 3, 1, 7, 19),
            (16, 16, 1, 3, 1, 6, 13),
            (3, 8, 3, 3, 1, 5, 24),
            (8, 5, 3, 3, 1, 4, 9),
        ] {
            let x = Var::from_tensor(&Tensor::randn(0f32, 1., (2, kt + 2, c, h, w), &dev).unwrap())
                .unwrap();
            let wt = Var::from_tensor(&Tensor::randn(0f32, 0.3, (co, c, kt, k, k), &dev).unwrap())
                .unwrap();
            let bias = Var::from_tensor(&Tensor::randn(0f32, 1., co, &dev).unwrap()).unwrap();
            let gy = Tensor::randn(0f32, 1., (2, 3, co, h, w), &dev).unwrap();
            let grads = |direct: bool| {
                let y = x
                    .as_tensor()
                    .apply_op3(
                        wt.as_tensor(),
                        bias.as_tensor(),
                        FrameConvOp {
                            stride: 1,
                            pad,
                            direct,
                        },
                    )
                    .unwrap();
                (y * &gy).unwrap().sum_all().unwrap().backward().unwrap()
            };
            let (gd, gg) = (grads(true), grads(false));
            for v in [x.as_tensor(), wt.as_tensor(), bias.as_tensor()] {
                assert!(
                    bits(gd.get(v).unwrap()) == bits(gg.get(v).unwrap()),
                    "C {c} C_out {co} k_t {kt} {h}x{w}: direct gradient differs from GEMM"
                );
            }
        }
    }
}
