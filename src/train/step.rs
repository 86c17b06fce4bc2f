//! One optimiser step, shared by `videovla train` and `videovla bench train`: per micro-batch
//! loss → backward → gradient accumulation (mean over micro-batches), then global-norm
//! clipping (`torch.nn.utils.clip_grad_norm_`) → AdamW; data-parallel ranks average their
//! gradients before the clipping ([`step_distributed`]). A non-finite loss or gradient norm
//! applies nothing and is reported, so the caller decides (the trainer skips and counts it).

use super::dist::{bucket, GradReducer};
use super::optim::{clip_grad_norm, global_norm, AdamW, GradAccum};
use crate::models::transformer::GradSink;
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use std::time::Instant;

/// The loss of one micro-batch.
pub struct MicroLoss {
    /// Scalar loss to differentiate.
    pub total: Tensor,
    pub video: f64,
    pub action: f64,
    /// Where checkpointed transformer blocks put their parameters' gradients during the
    /// backward (`Transformer::forward_checkpointed`); None without checkpointing.
    pub sink: Option<GradSink>,
}

impl MicroLoss {
    pub fn new(total: Tensor, video: f64, action: f64) -> Self {
        Self {
            total,
            video,
            action,
            sink: None,
        }
    }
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
    /// Seconds in [loss (forward), backward + accumulation, all-reduce + clipping + AdamW].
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
    micro: impl FnMut(usize) -> Result<MicroLoss>,
) -> Result<StepOutcome> {
    run(opt, o, None, micro)
}

/// One data-parallel step: this rank's micro-batches as [`step`], then the losses and a
/// non-finite flag are summed over the ranks (so every rank takes the same decision: a
/// non-finite loss anywhere skips the update everywhere, and no rank leaves a collective
/// the others wait in), then the gradients are averaged over the ranks in buckets
/// ([`bucket::mean_over_ranks`], as torch DDP) before the clipping and AdamW every rank
/// applies identically. A rank stops computing after its own non-finite loss but still
/// joins the flag reduction.
pub fn step_distributed(
    opt: &mut AdamW,
    o: &StepOptions,
    reducer: &dyn GradReducer,
    micro: impl FnMut(usize) -> Result<MicroLoss>,
) -> Result<StepOutcome> {
    run(opt, o, Some(reducer), micro)
}

fn run(
    opt: &mut AdamW,
    o: &StepOptions,
    reducer: Option<&dyn GradReducer>,
    mut micro: impl FnMut(usize) -> Result<MicroLoss>,
) -> Result<StepOutcome> {
    let mut phase_s = [0f64; 3];
    let mut acc = GradAccum::new(opt.vars().len());
    let mut sums = [0f64; 3];
    let mut local_bad = None;
    for j in 0..o.grad_accum.max(1) {
        let t0 = Instant::now();
        let l = micro(j)?;
        let total = l.total.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        let t1 = Instant::now();
        phase_s[0] += (t1 - t0).as_secs_f64();
        if !total.is_finite() {
            local_bad = Some(format!("loss {total} (micro-batch {j})"));
            break;
        }
        sums[0] += total;
        sums[1] += l.video;
        sums[2] += l.action;
        let mut grads = l.total.backward()?;
        if let Some(sink) = &l.sink {
            sink.drain_into(&mut grads)?;
        }
        acc.add(
            opt.vars()
                .iter()
                .map(|(_, v)| grads.get(v.as_tensor()).cloned())
                .collect(),
        )?;
        phase_s[1] += t1.elapsed().as_secs_f64();
    }
    let t2 = Instant::now();
    let mut a = o.grad_accum.max(1) as f64;
    let mut g = match reducer {
        None => {
            if let Some(what) = local_bad {
                return Ok(StepOutcome::NonFinite { what });
            }
            acc.mean(opt.vars())?
        }
        Some(red) => {
            let dev = opt
                .vars()
                .first()
                .map_or(Device::Cpu, |(_, v)| v.device().clone());
            let flags = [
                f64::from(u8::from(local_bad.is_some())),
                sums[0],
                sums[1],
                sums[2],
            ];
            let all = red
                .all_reduce_sum(&Tensor::new(&flags, &dev)?)?
                .to_vec1::<f64>()?;
            if all.len() != flags.len() {
                return Err(Error::msg(format!(
                    "all-reduce of the step's losses: {} values back for {}",
                    all.len(),
                    flags.len()
                )));
            }
            if all[0] > 0.0 {
                let what = local_bad.unwrap_or_else(|| {
                    format!(
                        "loss on {} of {} ranks (rank {} was finite)",
                        all[0],
                        red.world_size(),
                        red.rank()
                    )
                });
                return Ok(StepOutcome::NonFinite { what });
            }
            sums = [all[1], all[2], all[3]];
            a *= red.world_size() as f64;
            bucket::mean_over_ranks(&acc.mean(opt.vars())?, red, bucket::DEFAULT_BUCKET_BYTES)?
        }
    };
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
    Ok(StepOutcome::Applied(StepStats {
        loss: sums[0] / a,
        video_loss: sums[1] / a,
        action_loss: sums[2] / a,
        grad_norm,
        phase_s,
    }))
}

/// A run's non-finite bookkeeping for one step's outcome: resets or counts the consecutive and
/// skipped non-finite steps, warns (above `bar`) on a skipped update, and stops training after
/// `max` in a row (`kept()`: what is left on disk, named in the error). Returns the applied stats.
pub fn tally(
    outcome: StepOutcome,
    step: usize,
    consecutive: &mut usize,
    skipped: &mut usize,
    max: usize,
    bar: &indicatif::ProgressBar,
    kept: impl FnOnce() -> Option<String>,
) -> Result<Option<StepStats>> {
    match outcome {
        StepOutcome::Applied(st) => {
            *consecutive = 0;
            Ok(Some(st))
        }
        StepOutcome::NonFinite { what } => {
            *consecutive += 1;
            *skipped += 1;
            let n = *consecutive;
            bar.suspend(|| {
                tracing::warn!("step {step}: non-finite {what}, update skipped ({n} in a row)")
            });
            if n < max {
                return Ok(None);
            }
            let kept = kept().map_or(String::new(), |k| format!(" ({k})"));
            Err(Error::msg(format!(
                "step {step}: non-finite {what}; {n} consecutive non-finite steps \
                 (max_consecutive_nonfinite), training stopped{kept}"
            )))
        }
    }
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
            Ok(MicroLoss::new(total, 0.0, 0.0))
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

    /// A test-only job of `world` ranks as threads: each deposits its tensor, all wait, each
    /// sums the deposits in rank order, all wait again before the next call.
    struct Threads {
        rank: usize,
        world: usize,
        slots: std::sync::Arc<(std::sync::Mutex<Vec<Option<Tensor>>>, std::sync::Barrier)>,
    }

    impl GradReducer for Threads {
        fn rank(&self) -> usize {
            self.rank
        }
        fn world_size(&self) -> usize {
            self.world
        }
        fn all_reduce_sum(&self, t: &Tensor) -> Result<Tensor> {
            let (slots, barrier) = &*self.slots;
            slots.lock().unwrap()[self.rank] = Some(t.clone());
            barrier.wait();
            let sum = slots
                .lock()
                .unwrap()
                .iter()
                .map(|x| x.clone().expect("every rank deposited"))
                .reduce(|a, b| (a + b).unwrap())
                .expect("world >= 1");
            barrier.wait();
            Ok(sum)
        }
    }

    fn job(world: usize) -> Vec<Threads> {
        let slots = std::sync::Arc::new((
            std::sync::Mutex::new(vec![None; world]),
            std::sync::Barrier::new(world),
        ));
        (0..world)
            .map(|rank| Threads {
                rank,
                world,
                slots: slots.clone(),
            })
            .collect()
    }

    /// AdamW whose update depends on the gradient's scale (large eps), over `steps` steps of
    /// loss_j = sum(c_j * w^2) with this rank's micro-batch coefficient vectors `coefs`.
    fn train(
        coefs: &[[f32; 3]],
        grad_accum: usize,
        steps: usize,
        reducer: Option<&dyn GradReducer>,
    ) -> (Vec<StepOutcome>, Vec<u32>, usize) {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::new(&[1f32, -2.0, 0.5], &dev).unwrap()).unwrap();
        let p = AdamWParams {
            beta1: 0.9,
            beta2: 0.99,
            eps: 0.5,
            weight_decay: 0.1,
        };
        let mut opt = AdamW::new(vec![("w".into(), w.clone())], p).unwrap();
        let o = StepOptions {
            lr: 0.1,
            grad_accum,
            clip: Some(3.0),
        };
        let mut calls = 0;
        let mut outs = Vec::new();
        for _ in 0..steps {
            let micro = |j: usize| {
                calls += 1;
                let c = Tensor::new(&coefs[j], &dev)?;
                let total = (w.as_tensor().sqr()? * c)?.sum_all()?;
                Ok(MicroLoss::new(total, 0.0, 0.0))
            };
            let out = match reducer {
                Some(r) => step_distributed(&mut opt, &o, r, micro),
                None => step(&mut opt, &o, micro),
            };
            outs.push(out.unwrap());
        }
        let bits = w
            .as_tensor()
            .to_vec1::<f32>()
            .unwrap()
            .iter()
            .map(|x| x.to_bits())
            .collect();
        (outs, bits, calls)
    }

    #[test]
    fn two_ranks_apply_the_update_of_one_process_with_their_mean_gradient() {
        let c = [[1.0f32, 0.5, -3.0], [0.25, 4.0, 2.0]];
        let single = train(&c, 2, 3, None);
        let ranks: Vec<_> = std::thread::scope(|s| {
            let hs: Vec<_> = job(2)
                .into_iter()
                .map(|r| {
                    let mine = [c[r.rank]];
                    s.spawn(move || train(&mine, 1, 3, Some(&r as &dyn GradReducer)))
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (rank, (outs, bits, _)) in ranks.iter().enumerate() {
            assert_eq!(
                bits, &single.1,
                "rank {rank}: weights differ from one process"
            );
            for (o, s) in outs.iter().zip(&single.0) {
                let (StepOutcome::Applied(o), StepOutcome::Applied(s)) = (o, s) else {
                    panic!("{o:?} / {s:?}");
                };
                assert_eq!((o.loss, o.grad_norm), (s.loss, s.grad_norm), "rank {rank}");
            }
        }
        // The job's update is not one rank's own: alone, rank 0 lands elsewhere.
        assert_ne!(train(&[c[0]], 1, 3, None).1, single.1);
    }

    #[test]
    fn a_non_finite_loss_on_one_rank_skips_the_step_on_every_rank() {
        let good = [[1.0f32, 1.0, 1.0], [2.0, 2.0, 2.0]];
        let bad = [[f32::NAN, 1.0, 1.0], [2.0, 2.0, 2.0]];
        let start: Vec<u32> = [1f32, -2.0, 0.5].iter().map(|x| x.to_bits()).collect();
        let ranks: Vec<_> = std::thread::scope(|s| {
            let hs: Vec<_> = job(2)
                .into_iter()
                .map(|r| {
                    let mine = if r.rank == 1 { bad } else { good };
                    s.spawn(move || train(&mine, 2, 1, Some(&r as &dyn GradReducer)))
                })
                .collect();
            hs.into_iter().map(|h| h.join().unwrap()).collect()
        });
        for (rank, (outs, bits, calls)) in ranks.iter().enumerate() {
            let StepOutcome::NonFinite { what } = &outs[0] else {
                panic!("rank {rank}: {:?}", outs[0]);
            };
            assert_eq!(bits, &start, "rank {rank}: weights changed");
            if rank == 1 {
                assert!(what.contains("micro-batch 0"), "{what}");
                assert_eq!(*calls, 1, "no micro-batch after the local non-finite one");
            } else {
                assert!(what.contains("1 of 2 ranks"), "{what}");
                assert_eq!(*calls, 2);
            }
        }
    }
}
