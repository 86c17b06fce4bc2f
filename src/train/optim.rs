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
        let v = m.clone();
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
            let w = var.as_tensor();
            let w = if p.weight_decay != 0.0 {
                (w * (1.0 - lr * p.weight_decay))?
            } else {
                w.clone()
            };
            // torch: exp_avg.lerp_(grad, 1 - beta1) == m + (1-β1)(g - m).
            let m = (&self.m[i] + ((&g - &self.m[i])? * (1.0 - p.beta1))?)?;
            let v = ((&self.v[i] * p.beta2)? + (g.sqr()? * (1.0 - p.beta2))?)?;
            let denom = ((v.sqrt()? / bc2_sqrt)? + p.eps)?;
            let upd = ((&m / &denom)? * step_size)?;
            var.set(&(w - upd)?)?;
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
