//! The differentiable twin of `conv.rs::group_norm_act` for training on the CPU (same forward): `nn.GroupNorm`
//! on frame-major `[B, T, C, H, W]` as one candle custom op with its own backward. Written with
//! candle ops, every broadcast of the mean, the rstd, γ and β reduces its gradient through
//! candle's single-threaded strided sum (a third of a demo VAE step in `perf`); this backward is
//! the closed form PyTorch's `native_group_norm_backward` uses, in two passes per (sample, group).

use super::conv::{group_norm_planes, group_stats, par_tasks, with_cpu_slice, SendPtr};
use crate::util::cpu::f32_slice;
use candle_core::{CpuStorage, CustomOp3, Device, Layout, Shape, Tensor};

/// `GroupNorm(x)·γ + β` with statistics per (sample, group) over the group's channels and all
/// T·H·W, recorded for backprop. `x` `[B, T, C, H, W]`, `γ`, `β` `[C]`; CPU f32.
pub fn group_norm_train(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    groups: usize,
    eps: f64,
) -> candle_core::Result<Tensor> {
    let c = x.dim(2)?;
    if groups == 0 || c % groups != 0 || gamma.dims() != [c] || beta.dims() != [c] {
        candle_core::bail!(
            "group norm (train): {groups} groups, γ {:?}, β {:?} for features {:?}",
            gamma.dims(),
            beta.dims(),
            x.dims()
        );
    }
    x.contiguous()?.apply_op3(
        &gamma.contiguous()?,
        &beta.contiguous()?,
        GroupNormOp { groups, eps },
    )
}

struct GroupNormOp {
    groups: usize,
    eps: f64,
}

/// Sizes of the group view of `[B, T, C, H, W]`.
struct Dims {
    b: usize,
    t: usize,
    c: usize,
    cg: usize,
    plane: usize,
}

impl GroupNormOp {
    fn dims(&self, shape: &Shape) -> candle_core::Result<Dims> {
        let (b, t, c, h, w) = shape.dims5()?;
        Ok(Dims {
            b,
            t,
            c,
            cg: c / self.groups,
            plane: h * w,
        })
    }

    /// (mean, rstd) of every (sample, group), as the inference kernel computes them.
    fn stats(&self, d: &Dims, xd: &[f32]) -> Vec<(f64, f64)> {
        group_stats(xd, (d.b, d.t, d.c, d.plane), self.groups, self.eps)
    }
}

impl CustomOp3 for GroupNormOp {
    fn name(&self) -> &'static str {
        "vae-group-norm"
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
        const OP: &str = "group norm (train)";
        let xd = f32_slice(s1, l1, OP, "input")?;
        let gamma = f32_slice(s2, l2, OP, "γ")?;
        let beta = f32_slice(s3, l3, OP, "β")?;
        let d = self.dims(l1.shape())?;
        let dims = (d.b, d.t, d.c, d.plane);
        let out = group_norm_planes(xd, dims, self.groups, self.eps, gamma, beta, None, false);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    /// With x̂ = (x − μ)·rstd and ∂x̂ = ∂y·γ, per (sample, group) of N elements:
    /// ∂x = rstd·(∂x̂ − mean(∂x̂) − x̂·mean(∂x̂·x̂)); ∂γ = Σ ∂y·x̂, ∂β = Σ ∂y over B, T, H, W.
    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        _beta: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let d = self.dims(x.shape())?;
        let gm = gamma.to_vec1::<f32>()?;
        let g_n = self.groups;
        let n = (d.t * d.cg * d.plane) as f64;
        // Per (sample, channel) partial sums Σ ∂y and Σ ∂y·x̂, reduced over samples below.
        let mut sdy = vec![0f64; d.b * d.c];
        let mut sdyx = vec![0f64; d.b * d.c];
        let mut dx = vec![0f32; x.elem_count()];
        with_cpu_slice(x, |xd| {
            with_cpu_slice(grad, |gd| {
                let stats = self.stats(&d, xd);
                let (p1, p2) = (
                    SendPtr(sdy.as_mut_ptr() as *mut f32),
                    SendPtr(sdyx.as_mut_ptr() as *mut f32),
                );
                let pdx = SendPtr(dx.as_mut_ptr());
                par_tasks(d.b * g_n, 0, |task, _| {
                    let (bi, g) = (task / g_n, task % g_n);
                    let (mean, rstd) = stats[task];
                    let at = |ti: usize, k: usize| ((bi * d.t + ti) * d.c + g * d.cg + k) * d.plane;
                    // SAFETY: task (bi, g) alone owns channels g·cg.. of sample bi, in the
                    // partial sums and in ∂x.
                    let (s1, s2) = unsafe {
                        (
                            std::slice::from_raw_parts_mut(
                                (p1.get() as *mut f64).add(bi * d.c + g * d.cg),
                                d.cg,
                            ),
                            std::slice::from_raw_parts_mut(
                                (p2.get() as *mut f64).add(bi * d.c + g * d.cg),
                                d.cg,
                            ),
                        )
                    };
                    for ti in 0..d.t {
                        for k in 0..d.cg {
                            let o = at(ti, k);
                            let (xs, gs) = (&xd[o..][..d.plane], &gd[o..][..d.plane]);
                            let (mut a, mut bsum) = (0f64, 0f64);
                            for (&xv, &gv) in xs.iter().zip(gs) {
                                a += gv as f64;
                                bsum += gv as f64 * (xv as f64 - mean);
                            }
                            s1[k] += a;
                            s2[k] += bsum * rstd;
                        }
                    }
                    let (mut m1, mut m2) = (0f64, 0f64);
                    for k in 0..d.cg {
                        let gk = gm[g * d.cg + k] as f64;
                        m1 += gk * s1[k];
                        m2 += gk * s2[k];
                    }
                    let (m1, m2) = (m1 / n, m2 / n);
                    for ti in 0..d.t {
                        for k in 0..d.cg {
                            let o = at(ti, k);
                            let gk = gm[g * d.cg + k] as f64;
                            // SAFETY: see above.
                            let dst = unsafe {
                                std::slice::from_raw_parts_mut(pdx.get().add(o), d.plane)
                            };
                            for ((dv, &xv), &gv) in dst
                                .iter_mut()
                                .zip(&xd[o..][..d.plane])
                                .zip(&gd[o..][..d.plane])
                            {
                                let xh = (xv as f64 - mean) * rstd;
                                *dv = (rstd * (gv as f64 * gk - m1 - xh * m2)) as f32;
                            }
                        }
                    }
                });
            })
        })??;
        let mut dgamma = vec![0f32; d.c];
        let mut dbeta = vec![0f32; d.c];
        for bi in 0..d.b {
            for ci in 0..d.c {
                dbeta[ci] += sdy[bi * d.c + ci] as f32;
                dgamma[ci] += sdyx[bi * d.c + ci] as f32;
            }
        }
        let dev = &Device::Cpu;
        Ok((
            Some(Tensor::from_vec(dx, x.shape(), dev)?),
            Some(Tensor::from_vec(dgamma, d.c, dev)?),
            Some(Tensor::from_vec(dbeta, d.c, dev)?),
        ))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::vae::conv::group_norm_candle;
    use crate::test_util::rel_l2;
    use candle_core::{DType, Var};

    /// Forward and all three gradients equal the f64 candle-op graph's (odd sizes, groups of
    /// one and of several channels, several frames).
    #[test]
    fn gradients_match_candle_ops() {
        let dev = Device::Cpu;
        for (bs, t, c, groups, h, w) in [(2, 3, 6, 3, 5, 7), (1, 1, 4, 4, 3, 3), (3, 2, 8, 2, 4, 1)]
        {
            let x = Tensor::randn(0.3f32, 2., (bs, t, c, h, w), &dev).unwrap();
            let g = Tensor::randn(1f32, 0.5, c, &dev).unwrap();
            let b = Tensor::randn(0f32, 0.5, c, &dev).unwrap();
            let gy = Tensor::randn(0f32, 1., (bs, t, c, h, w), &dev).unwrap();
            let vars = |dt: DType| -> Vec<Var> {
                [&x, &g, &b]
                    .iter()
                    .map(|t| Var::from_tensor(&t.to_dtype(dt).unwrap()).unwrap())
                    .collect()
            };
            let (vars, vars64) = (vars(DType::F32), vars(DType::F64));
            let y = group_norm_train(
                vars[0].as_tensor(),
                vars[1].as_tensor(),
                vars[2].as_tensor(),
                groups,
                1e-6,
            )
            .unwrap();
            let grads = (&y * &gy).unwrap().sum_all().unwrap().backward().unwrap();
            let r = group_norm_candle(
                vars64[0].as_tensor(),
                vars64[1].as_tensor(),
                vars64[2].as_tensor(),
                groups,
                1e-6,
            )
            .unwrap();
            let gy64 = gy.to_dtype(DType::F64).unwrap();
            let rgrads = (&r * &gy64).unwrap().sum_all().unwrap().backward().unwrap();
            // Compared in f32: the f64 reference rounded once.
            let rel = |a: &Tensor, b: &Tensor| rel_l2(a, &b.to_dtype(DType::F32).unwrap());
            assert!(rel(&y, &r) < 1e-6, "forward {}", rel(&y, &r));
            for (i, (v, v64)) in vars.iter().zip(&vars64).enumerate() {
                let e = rel(
                    grads.get(v.as_tensor()).unwrap(),
                    rgrads.get(v64.as_tensor()).unwrap(),
                );
                assert!(
                    e < 1e-5,
                    "{bs}x{t}x{c}/{groups}x{h}x{w} input {i}: rel-L2 {e}"
                );
            }
        }
    }

    /// Groups that do not divide the channels are refused with the shapes named.
    #[test]
    fn bad_groups_refused() {
        let x = Tensor::zeros((1, 1, 6, 2, 2), DType::F32, &Device::Cpu).unwrap();
        let g = Tensor::ones(6, DType::F32, &Device::Cpu).unwrap();
        let e = group_norm_train(&x, &g, &g, 4, 1e-6)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("4 groups") && e.contains("[1, 1, 6, 2, 2]"),
            "{e}"
        );
    }
}
