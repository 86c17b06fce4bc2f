//! One optimiser step, shared by `videovla train` and `videovla bench train`: per micro-batch
//! loss → backward → gradient accumulation (mean over micro-batches), then global-norm
//! clipping (`torch.nn.utils.clip_grad_norm_`) → AdamW. A non-finite loss or gradient norm
//! applies nothing and is reported, so the caller decides (the trainer skips and counts it).

use super::optim::{clip_grad_norm, global_norm, AdamW, GradAccum};
use crate::Result;
use candle_core::{DType, Tensor};
use std::time::Instant;

/// The loss of one micro-batch.
pub struct MicroLoss {
    /// Scalar loss to differentiate.
    pub total: Tensor,
    pub video: f64,
    pub action: f64,
}

/// How the step runs.
#[derive(Debug, Clone, Copy)]
pub struct StepOptions {
    pub lr: f64,
    /// Micro-batches per step (>= 1).
    pub grad_accum: usize,
    /// Global-norm clipping threshold (None = off).
    pub clip: Option<f64>,
}

/// An applied step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepStats {
    /// Means over the micro-batches.
    pub loss: f64,
    pub video_loss: f64,
    pub action_loss: f64,
    /// Global gradient norm before clipping.
    pub grad_norm: f64,
    /// Seconds in [loss (forward), backward + accumulation, clipping + AdamW].
    pub phase_s: [f64; 3],
}

#[derive(Debug, Clone, PartialEq)]
pub enum StepOutcome {
    Applied(StepStats),
    /// Nothing was applied; `what` says which value was not finite.
    NonFinite {
        what: String,
    },
}

/// Runs one step over `opt`'s variables; `micro(j)` computes the loss of micro-batch j (it is
/// not called again after a non-finite loss).
pub fn step(
    opt: &mut AdamW,
    o: &StepOptions,
    mut micro: impl FnMut(usize) -> Result<MicroLoss>,
) -> Result<StepOutcome> {
    let mut phase_s = [0f64; 3];
    let mut acc = GradAccum::new(opt.vars().len());
    let mut sums = (0.0, 0.0, 0.0);
    for j in 0..o.grad_accum.max(1) {
        let t0 = Instant::now();
        let l = micro(j)?;
        let total = l.total.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        let t1 = Instant::now();
        phase_s[0] += (t1 - t0).as_secs_f64();
        if !total.is_finite() {
            return Ok(StepOutcome::NonFinite {
                what: format!("loss {total} (micro-batch {j})"),
            });
        }
        sums.0 += total;
        sums.1 += l.video;
        sums.2 += l.action;
        let grads = l.total.backward()?;
        acc.add(
            opt.vars()
                .iter()
                .map(|(_, v)| grads.get(v.as_tensor()).cloned())
                .collect(),
        )?;
        phase_s[1] += t1.elapsed().as_secs_f64();
    }
    let t2 = Instant::now();
    let mut g = acc.mean(opt.vars())?;
    let grad_norm = match o.clip {
        Some(c) => clip_grad_norm(&mut g, c)?,
        None => global_norm(&g)?,
    };
    if !grad_norm.is_finite() {
        return Ok(StepOutcome::NonFinite {
            what: format!("gradient norm {grad_norm}"),
        });
    }
    opt.step(&g, o.lr)?;
    phase_s[2] = t2.elapsed().as_secs_f64();
    let a = o.grad_accum.max(1) as f64;
    Ok(StepOutcome::Applied(StepStats {
        loss: sums.0 / a,
        video_loss: sums.1 / a,
        action_loss: sums.2 / a,
        grad_norm,
        phase_s,
    }))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::train::optim::AdamWParams;
    use candle_core::{Device, Var};

    fn sgd_like() -> AdamWParams {
        AdamWParams {
            beta1: 0.0,
            beta2: 0.0,
            eps: 0.0,
            weight_decay: 0.0,
        }
    }

    /// loss_j = sum(c_j * w): the gradient is c_j, so the applied gradient is their mean.
    fn run(o: &StepOptions, coefs: &[f32]) -> (StepOutcome, Vec<f32>, usize) {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::new(&[1f32, 1.0], &dev).unwrap()).unwrap();
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], sgd_like()).unwrap();
        let mut calls = 0;
        let out = step(&mut opt, o, |j| {
            calls += 1;
            let c = Tensor::new(&[coefs[j], coefs[j]], &dev)?;
            let total = (w.as_tensor() * c)?.sum_all()?;
            Ok(MicroLoss {
                video: 0.0,
                action: 0.0,
                total,
            })
        })
        .unwrap();
        (out, w.as_tensor().to_vec1::<f32>().unwrap(), calls)
    }

    #[test]
    fn accumulates_the_mean_gradient_then_clips() {
        let o = StepOptions {
            lr: 0.5,
            grad_accum: 2,
            clip: None,
        };
        let (out, w, calls) = run(&o, &[1.0, 3.0]);
        let s = match out {
            StepOutcome::Applied(s) => s,
            other => panic!("{other:?}"),
        };
        assert_eq!(calls, 2);
        // Mean loss (2 + 6) / 2; mean gradient (2, 2), norm sqrt(8).
        assert_eq!(s.loss, 4.0);
        assert!((s.grad_norm - 8f64.sqrt()).abs() < 1e-6, "{s:?}");
        // beta1 = beta2 = eps = 0: AdamW moves each weight by lr * sign(g).
        assert_eq!(w, vec![0.5, 0.5]);
        let clipped = StepOptions {
            clip: Some(1.0),
            ..o
        };
        let (out, _, _) = run(&clipped, &[1.0, 3.0]);
        let c = match out {
            StepOutcome::Applied(c) => c,
            other => panic!("{other:?}"),
        };
        assert_eq!(
            c.grad_norm, s.grad_norm,
            "the norm is reported before clipping"
        );
    }

    #[test]
    fn a_non_finite_loss_applies_nothing() {
        let o = StepOptions {
            lr: 0.5,
            grad_accum: 3,
            clip: Some(1.0),
        };
        let (out, w, calls) = run(&o, &[1.0, f32::NAN, 1.0]);
        assert!(
            matches!(&out, StepOutcome::NonFinite { what } if what.contains("micro-batch 1")),
            "{out:?}"
        );
        assert_eq!(calls, 2, "no micro-batch after the non-finite one");
        assert_eq!(w, vec![1.0, 1.0], "weights untouched");
        let (out, w, _) = run(&o, &[f32::INFINITY, 1.0, 1.0]);
        assert!(matches!(out, StepOutcome::NonFinite { .. }), "{out:?}");
        assert_eq!(w, vec![1.0, 1.0]);
    }
}
