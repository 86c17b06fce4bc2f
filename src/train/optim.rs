//! AdamW with decoupled weight decay, gradient accumulation and global-norm clipping, with the
//! semantics of `torch.optim.AdamW` (single-tensor path, `amsgrad=False`) and
//! `torch.nn.utils.clip_grad_norm_`; state saved as safetensors.

use crate::{Error, Result};
use candle_core::{DType, Device, Tensor, Var};
use std::collections::HashMap;
use std::path::Path;

/// `clip_grad_norm_`'s epsilon in `max_norm / (total_norm + 1e-6)`.
pub const CLIP_EPS: f64 = 1e-6;
/// Name of the step counter in `optimizer.safetensors`.
const STEP_KEY: &str = "__step__";

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWParams {
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

/// AdamW over named variables (order fixed by name).
pub struct AdamW {
    vars: Vec<(String, Var)>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    /// Optimiser steps taken (torch's per-parameter `step`, shared here).
    pub step: u64,
    pub params: AdamWParams,
}

impl AdamW {
    pub fn new(vars: Vec<(String, Var)>, params: AdamWParams) -> Result<Self> {
        let m = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        // Separate storages: the CPU update writes the moments in place.
        let v = vars
            .iter()
            .map(|(_, v)| v.as_tensor().zeros_like())
            .collect::<candle_core::Result<Vec<_>>>()?;
        Ok(Self {
            vars,
            m,
            v,
            step: 0,
            params,
        })
    }

    pub fn vars(&self) -> &[(String, Var)] {
        &self.vars
    }

    /// One update with learning rate `lr` from `grads` (same order as `vars`), as
    /// `torch.optim.adamw._single_tensor_adamw`: p ← p(1 − lr·wd); m ← β1 m + (1−β1) g;
    /// v ← β2 v + (1−β2) g²; p ← p − (lr / (1−β1^t)) · m / (√v / √(1−β2^t) + ε).
    pub fn step(&mut self, grads: &[Tensor], lr: f64) -> Result<()> {
        if grads.len() != self.vars.len() {
            return Err(Error::msg(format!(
                "AdamW: {} gradients for {} parameters",
                grads.len(),
                self.vars.len()
            )));
        }
        self.step += 1;
        let p = self.params;
        let t = self.step as i32;
        let bc1 = 1.0 - p.beta1.powi(t);
        let bc2_sqrt = (1.0 - p.beta2.powi(t)).sqrt();
        let step_size = lr / bc1;
        for (i, (name, var)) in self.vars.iter().enumerate() {
            let g = grads[i].to_dtype(DType::F32)?;
            if g.dims() != var.dims() {
                return Err(Error::msg(format!(
                    "AdamW: gradient of `{name}` is {:?}, parameter {:?}",
                    g.dims(),
                    var.dims()
                )));
            }
            let k = StepConsts {
                p,
                lr,
                bc2_sqrt,
                step_size,
            };
            let w = var.as_tensor();
            if in_place::usable(w, &self.m[i], &self.v[i], &g) {
                in_place::step(w, &self.m[i], &self.v[i], &g.contiguous()?, k.rounded())?;
                continue;
            }
            let (w, m, v) = tensor_update(w, &self.m[i], &self.v[i], &g, k)?;
            var.set(&w)?;
            self.m[i] = m;
            self.v[i] = v;
        }
        Ok(())
    }

    /// `m.{name}`, `v.{name}` and the step counter.
    pub fn state_tensors(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (i, (name, _)) in self.vars.iter().enumerate() {
            out.insert(format!("m.{name}"), self.m[i].clone());
            out.insert(format!("v.{name}"), self.v[i].clone());
        }
        out.insert(
            STEP_KEY.to_string(),
            Tensor::new(&[self.step as f64], &Device::Cpu)?,
        );
        Ok(out)
    }

    pub fn save(&self, path: &Path) -> Result<()> {
        candle_core::safetensors::save(&self.state_tensors()?, path)?;
        Ok(())
    }

    /// Restores the moments and step of a saved state (every parameter must be present).
    pub fn load(&mut self, path: &Path) -> Result<()> {
        let dev = self
            .vars
            .first()
            .map(|(_, v)| v.device().clone())
            .unwrap_or(Device::Cpu);
        let t = candle_core::safetensors::load(path, &dev)?;
        let get = |k: &str| {
            t.get(k)
                .cloned()
                .ok_or_else(|| Error::checkpoint(path, format!("optimizer state lacks `{k}`")))
        };
        for (i, (name, var)) in self.vars.iter().enumerate() {
            let m = get(&format!("m.{name}"))?;
            let v = get(&format!("v.{name}"))?;
            if m.dims() != var.dims() || v.dims() != var.dims() {
                return Err(Error::checkpoint(
                    path,
                    format!(
                        "optimizer state of `{name}` is {:?}, parameter {:?}",
                        m.dims(),
                        var.dims()
                    ),
                ));
            }
            self.m[i] = m;
            self.v[i] = v;
        }
        self.step = get(STEP_KEY)?.to_vec1::<f64>()?[0] as u64;
        Ok(())
    }
}

/// The per-step scalars of one AdamW update.
#[derive(Clone, Copy)]
struct StepConsts {
    p: AdamWParams,
    lr: f64,
    bc2_sqrt: f64,
    step_size: f64,
}

impl StepConsts {
    /// Rounded to f32 as candle's `affine` rounds them (for the in-place kernels).
    fn rounded(self) -> in_place::Consts {
        let p = self.p;
        in_place::Consts {
            one_minus_beta1: (1.0 - p.beta1) as f32,
            beta2: p.beta2 as f32,
            one_minus_beta2: (1.0 - p.beta2) as f32,
            inv_bc2_sqrt: (1.0 / self.bc2_sqrt) as f32,
            eps: p.eps as f32,
            step_size: self.step_size as f32,
            decay: (p.weight_decay != 0.0).then_some((1.0 - self.lr * p.weight_decay) as f32),
        }
    }
}

/// The update with candle ops, any device: returns the new (w, m, v).
fn tensor_update(
    w: &Tensor,
    m: &Tensor,
    v: &Tensor,
    g: &Tensor,
    k: StepConsts,
) -> Result<(Tensor, Tensor, Tensor)> {
    let p = k.p;
    let w = if p.weight_decay != 0.0 {
        (w * (1.0 - k.lr * p.weight_decay))?
    } else {
        w.clone()
    };
    // torch: exp_avg.lerp_(grad, 1 - beta1) == m + (1-β1)(g - m).
    let m = (m + ((g - m)? * (1.0 - p.beta1))?)?;
    let v = ((v * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?;
    let denom = ((v.sqrt()? / k.bc2_sqrt)? + p.eps)?;
    let upd = ((&m / &denom)? * k.step_size)?;
    Ok(((w - upd)?, m, v))
}

/// The AdamW update on CPU f32 tensors in place: three passes over the parameter, its moments
/// and its gradient instead of ten candle ops with a fresh tensor each. The float operations are
/// those of the tensor path, in the same order (candle's `affine` is `x·mul + add` in f32), so
/// both paths give the same bits.
mod in_place {
    use crate::util::cpu::{f32_slice, f32_slice_mut};
    use candle_core::{CpuStorage, InplaceOp2, InplaceOp3, Layout, Tensor};
    use rayon::prelude::*;

    /// The op's name in errors.
    const OP: &str = "AdamW";
    /// Elements per parallel work item.
    const CHUNK: usize = 1 << 15;

    /// The step's constants, rounded to f32 as the tensor path's `affine` rounds them.
    #[derive(Clone, Copy)]
    pub struct Consts {
        pub one_minus_beta1: f32,
        pub beta2: f32,
        pub one_minus_beta2: f32,
        pub inv_bc2_sqrt: f32,
        pub eps: f32,
        pub step_size: f32,
        pub decay: Option<f32>,
    }

    /// CPU, f32, contiguous, and the fused kernels on.
    pub fn usable(w: &Tensor, m: &Tensor, v: &Tensor, g: &Tensor) -> bool {
        crate::models::transformer::fused::fused_enabled()
            && [w, m, v, g].iter().all(|t| {
                t.device().is_cpu() && t.dtype() == candle_core::DType::F32 && t.elem_count() > 0
            })
            && [w, m, v].iter().all(|t| t.is_contiguous())
    }

    /// `m ← m + (g − m)·(1 − β1)`.
    struct Moment1(Consts);
    /// `v ← v·β2 + g²·(1 − β2)`.
    struct Moment2(Consts);
    /// `w ← w·decay − (m / (√v·inv_bc2 + ε))·step_size`.
    struct Update(Consts);

    impl InplaceOp2 for Moment1 {
        fn name(&self) -> &'static str {
            "videovla-adamw-m"
        }
        fn cpu_fwd(
            &self,
            d: &mut CpuStorage,
            dl: &Layout,
            g: &CpuStorage,
            gl: &Layout,
        ) -> candle_core::Result<()> {
            let (m, g) = (
                f32_slice_mut(d, dl, OP, "state")?,
                f32_slice(g, gl, OP, "gradient")?,
            );
            let c = self.0.one_minus_beta1;
            m.par_chunks_mut(CHUNK)
                .zip(g.par_chunks(CHUNK))
                .for_each(|(m, g)| {
                    m.iter_mut().zip(g).for_each(|(m, &g)| *m += (g - *m) * c);
                });
            Ok(())
        }
    }

    impl InplaceOp2 for Moment2 {
        fn name(&self) -> &'static str {
            "videovla-adamw-v"
        }
        fn cpu_fwd(
            &self,
            d: &mut CpuStorage,
            dl: &Layout,
            g: &CpuStorage,
            gl: &Layout,
        ) -> candle_core::Result<()> {
            let (v, g) = (
                f32_slice_mut(d, dl, OP, "state")?,
                f32_slice(g, gl, OP, "gradient")?,
            );
            let Consts {
                beta2,
                one_minus_beta2,
                ..
            } = self.0;
            v.par_chunks_mut(CHUNK)
                .zip(g.par_chunks(CHUNK))
                .for_each(|(v, g)| {
                    v.iter_mut()
                        .zip(g)
                        .for_each(|(v, &g)| *v = *v * beta2 + g * g * one_minus_beta2);
                });
            Ok(())
        }
    }

    impl InplaceOp3 for Update {
        fn name(&self) -> &'static str {
            "videovla-adamw-update"
        }
        fn cpu_fwd(
            &self,
            d: &mut CpuStorage,
            dl: &Layout,
            m: &CpuStorage,
            ml: &Layout,
            v: &CpuStorage,
            vl: &Layout,
        ) -> candle_core::Result<()> {
            let (w, m, v) = (
                f32_slice_mut(d, dl, OP, "state")?,
                f32_slice(m, ml, OP, "m")?,
                f32_slice(v, vl, OP, "v")?,
            );
            let c = self.0;
            w.par_chunks_mut(CHUNK)
                .zip(m.par_chunks(CHUNK).zip(v.par_chunks(CHUNK)))
                .for_each(|(w, (m, v))| {
                    for ((w, &m), &v) in w.iter_mut().zip(m).zip(v) {
                        let denom = v.sqrt() * c.inv_bc2_sqrt + c.eps;
                        let upd = m / denom * c.step_size;
                        let decayed = match c.decay {
                            Some(k) => *w * k,
                            None => *w,
                        };
                        *w = decayed - upd;
                    }
                });
            Ok(())
        }
    }

    /// One update of `w` with moments `m`, `v` and gradient `g`, all in place.
    pub fn step(w: &Tensor, m: &Tensor, v: &Tensor, g: &Tensor, c: Consts) -> crate::Result<()> {
        if w.dims() != m.dims() || w.dims() != v.dims() || w.dims() != g.dims() {
            return Err(crate::Error::msg(format!(
                "AdamW: parameter {:?}, moments {:?} / {:?}, gradient {:?}",
                w.dims(),
                m.dims(),
                v.dims(),
                g.dims()
            )));
        }
        m.inplace_op2(g, &Moment1(c))?;
        v.inplace_op2(g, &Moment2(c))?;
        w.inplace_op3(m, v, &Update(c))?;
        Ok(())
    }
}

/// Total L2 norm over all gradients (√Σ‖g‖², f64 accumulation).
pub fn global_norm(grads: &[Tensor]) -> Result<f64> {
    let mut s = 0f64;
    for g in grads {
        let n = g
            .to_dtype(DType::F32)?
            .sqr()?
            .sum_all()?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?;
        s += n;
    }
    Ok(s.sqrt())
}

/// `clip_grad_norm_(grads, max_norm)`: scales every gradient by `max_norm / (norm + 1e-6)` when
/// that is below 1; returns the total norm before clipping.
pub fn clip_grad_norm(grads: &mut [Tensor], max_norm: f64) -> Result<f64> {
    let norm = global_norm(grads)?;
    let coef = max_norm / (norm + CLIP_EPS);
    if coef < 1.0 {
        for g in grads.iter_mut() {
            *g = (&*g * coef)?;
        }
    }
    Ok(norm)
}

/// Sums gradients over micro-batches; [`GradAccum::mean`] divides by the count.
pub struct GradAccum {
    sums: Vec<Option<Tensor>>,
    pub count: usize,
}

impl GradAccum {
    pub fn new(n: usize) -> Self {
        Self {
            sums: vec![None; n],
            count: 0,
        }
    }

    /// Adds one micro-batch's gradients (`None` = the parameter got no gradient: zero).
    pub fn add(&mut self, grads: Vec<Option<Tensor>>) -> Result<()> {
        for (s, g) in self.sums.iter_mut().zip(grads) {
            if let Some(g) = g {
                let g = g.to_dtype(DType::F32)?.detach();
                *s = Some(match s.take() {
                    Some(acc) => (acc + g)?,
                    None => g,
                });
            }
        }
        self.count += 1;
        Ok(())
    }

    /// Mean gradients (zeros where a parameter never got one), in `vars`' order.
    pub fn mean(self, vars: &[(String, Var)]) -> Result<Vec<Tensor>> {
        let n = self.count.max(1) as f64;
        self.sums
            .into_iter()
            .zip(vars)
            .map(|(s, (_, v))| match s {
                Some(s) => Ok((s / n)?),
                None => Ok(v.as_tensor().zeros_like()?),
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &Tensor, b: &Tensor, tol: f32) {
        let d = crate::test_util::max_abs_diff(a, b);
        assert!(d <= tol, "max |diff| {d} > {tol}");
    }

    #[test]
    fn in_place_update_equals_the_tensor_ops() {
        let mut rng = crate::util::rng::Rng::new(5);
        let mut t = |n: usize, s: f64| {
            let v: Vec<f32> = (0..n).map(|_| (rng.normal() * s) as f32).collect();
            Tensor::from_vec(v, n, &Device::Cpu).unwrap()
        };
        let n = 3 * (1 << 15) + 17;
        let w0 = t(n, 1.0);
        let (mut w, mut m, mut v) = (w0.copy().unwrap(), t(n, 0.1), t(n, 0.01).abs().unwrap());
        let (wi, mi, vi) = (w.copy().unwrap(), m.copy().unwrap(), v.copy().unwrap());
        let p = AdamWParams {
            beta1: 0.9,
            beta2: 0.95,
            eps: 1e-8,
            weight_decay: 1e-4,
        };
        for step in 1..=3 {
            let g = t(n, 1.0);
            let k = StepConsts {
                p,
                lr: 1e-3,
                bc2_sqrt: (1.0 - p.beta2.powi(step)).sqrt(),
                step_size: 1e-3 / (1.0 - p.beta1.powi(step)),
            };
            (w, m, v) = tensor_update(&w, &m, &v, &g, k).unwrap();
            in_place::step(&wi, &mi, &vi, &g, k.rounded()).unwrap();
        }
        for (a, b) in [(&wi, &w), (&mi, &m), (&vi, &v)] {
            assert_eq!(crate::test_util::max_abs_diff(a, b), 0.0);
        }
        assert!(
            crate::test_util::max_abs_diff(&wi, &w0) > 1e-4,
            "the update moved nothing"
        );
    }

    #[test]
    fn first_step_is_lr_times_sign() {
        // After one step m̂ = g, v̂ = g², so the update is lr·g/(|g|+ε) ≈ lr·sign(g), and the
        // decay multiplies by (1 − lr·wd) first.
        let v = Var::new(&[1.0f32, -2.0, 3.0], &Device::Cpu).unwrap();
        let mut o = AdamW::new(
            vec![("w".into(), v.clone())],
            AdamWParams {
                beta1: 0.9,
                beta2: 0.999,
                eps: 0.0,
                weight_decay: 0.5,
            },
        )
        .unwrap();
        let g = Tensor::new(&[0.3f32, 0.5, -7.0], &Device::Cpu).unwrap();
        o.step(&[g], 0.1).unwrap();
        let want = Tensor::new(&[0.95f32 - 0.1, -1.9 - 0.1, 2.85 + 0.1], &Device::Cpu).unwrap();
        close(v.as_tensor(), &want, 1e-6);
    }

    #[test]
    fn clip_scales_to_max_norm() {
        let mut g = vec![
            Tensor::new(&[3.0f32], &Device::Cpu).unwrap(),
            Tensor::new(&[4.0f32], &Device::Cpu).unwrap(),
        ];
        let n = clip_grad_norm(&mut g, 1.0).unwrap();
        assert!((n - 5.0).abs() < 1e-12);
        assert!((global_norm(&g).unwrap() - 1.0).abs() < 1e-6);
        let n = clip_grad_norm(&mut g, 10.0).unwrap();
        assert!((n - 1.0).abs() < 1e-6);
    }

    #[test]
    fn accumulation_averages() {
        let v = Var::new(&[0.0f32, 0.0], &Device::Cpu).unwrap();
        let vars = vec![("w".to_string(), v)];
        let mut a = GradAccum::new(1);
        a.add(vec![Some(
            Tensor::new(&[1.0f32, 2.0], &Device::Cpu).unwrap(),
        )])
        .unwrap();
        a.add(vec![Some(
            Tensor::new(&[3.0f32, 6.0], &Device::Cpu).unwrap(),
        )])
        .unwrap();
        let g = a.mean(&vars).unwrap();
        assert_eq!(g[0].to_vec1::<f32>().unwrap(), vec![2.0, 4.0]);
    }

    #[test]
    fn state_roundtrips() {
        let dir = tempfile::tempdir().unwrap();
        let p = AdamWParams {
            beta1: 0.9,
            beta2: 0.99,
            eps: 1e-8,
            weight_decay: 0.0,
        };
        let v = Var::new(&[1.0f32, 2.0], &Device::Cpu).unwrap();
        let mut o = AdamW::new(vec![("w".into(), v.clone())], p).unwrap();
        o.step(&[Tensor::new(&[0.1f32, -0.2], &Device::Cpu).unwrap()], 0.01)
            .unwrap();
        o.save(&dir.path().join("o.safetensors")).unwrap();
        let mut o2 = AdamW::new(vec![("w".into(), v)], p).unwrap();
        o2.load(&dir.path().join("o.safetensors")).unwrap();
        assert_eq!(o2.step, 1);
        close(&o2.m[0], &o.m[0], 0.0);
        close(&o2.v[0], &o.v[0], 0.0);
    }
}
