//! The differentiable twin of `conv.rs`'s fused frame convolution, for training on the CPU:
//! a candle custom op whose forward is the same im2col + GEMM kernel and whose backward is
//! `∂W = Σ_frames ∂Y · colᵀ`, `∂X = col2im(Wᵀ · ∂Y)` and `∂b = Σ ∂Y`. candle's own CPU path
//! (conv2d + conv_transpose2d in its backward) made one demo VAE step take ~25 s; this one is the
//! same arithmetic as `torch.nn.functional.conv3d`'s backward. The bias is inside the op: as a
//! candle broadcast-add its gradient went through candle's single-threaded strided sum.

use super::conv::{par_tasks, CpuFrameConv, SendPtr};
use crate::util::cpu::f32_slice;
use candle_core::{CpuStorage, CustomOp3, Device, Layout, Shape, Tensor};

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
        FrameConvOp { stride, pad },
    )
}

struct FrameConvOp {
    stride: usize,
    pad: usize,
}

fn cpu_tensor(s: &CpuStorage, l: &Layout, what: &str) -> candle_core::Result<Tensor> {
    let data = f32_slice(s, l, "frame conv (train)", what)?;
    Tensor::from_slice(data, l.shape(), &Device::Cpu)
}

impl FrameConvOp {
    fn kernel(&self, w: &Tensor, bias: &Tensor) -> candle_core::Result<CpuFrameConv> {
        CpuFrameConv::new(w, bias, self.stride, self.pad)?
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
        let x = cpu_tensor(s1, l1, "input")?;
        let w = cpu_tensor(s2, l2, "weight")?;
        let bias = cpu_tensor(s3, l3, "bias")?;
        let y = self.kernel(&w, &bias)?.forward(&x)?;
        let shape = y.shape().clone();
        Ok((CpuStorage::F32(y.flatten_all()?.to_vec1::<f32>()?), shape))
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
        let xd = x.flatten_all()?.to_vec1::<f32>()?;
        let gd = grad.contiguous()?.flatten_all()?.to_vec1::<f32>()?;
        // W as [C_out, K] with K ordered (k_t, C, k_h, k_w), im2col's row order.
        let wk = w
            .permute((0, 2, 1, 3, 4))?
            .contiguous()?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let mut dx = vec![0f32; xd.len()];
        let mut dw = vec![0f32; b * co * k];
        let (dxp, dwp) = (SendPtr(dx.as_mut_ptr()), SendPtr(dw.as_mut_ptr()));
        // One task per sample: its input frames and its ∂W partial are its own.
        par_tasks(b, 2 * k * p, |bi, scratch| {
            let (col, dcol) = scratch.split_at_mut(k * p);
            // SAFETY: task bi alone touches sample bi's ∂X frames and ∂W partial.
            let dxs = unsafe {
                std::slice::from_raw_parts_mut(dxp.get().add(bi * tp * frame_in), tp * frame_in)
            };
            let dws = unsafe { std::slice::from_raw_parts_mut(dwp.get().add(bi * co * k), co * k) };
            for ti in 0..t_out {
                let srcs: Vec<&[f32]> = (0..kt)
                    .map(|i| &xd[(bi * tp + ti + i) * frame_in..][..frame_in])
                    .collect();
                conv.im2col(&srcs, h, wd, wo, 0, ho, col);
                let g = &gd[(bi * t_out + ti) * co * p..][..co * p];
                // SAFETY: plain row-major buffers of the sizes gemm is told.
                unsafe {
                    // ∂W[co, K] += ∂Y[co, P] · col[K, P]ᵀ
                    gemm::gemm(
                        co,
                        k,
                        p,
                        dws.as_mut_ptr(),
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
                    // ∂col[K, P] = Wᵀ[K, co] · ∂Y[co, P]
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
                conv.col2im(dcol, h, wd, wo, ho, &mut dxs[ti * frame_in..]);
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
}
