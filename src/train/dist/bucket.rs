//! Bucketed gradient all-reduce, as torch DDP's `Reducer`: the gradients, in parameter order,
//! are packed into contiguous f32 buckets of bounded size (`bucket_cap_mb`, 25 MiB by
//! default), each bucket is summed over the ranks in one collective call, divided by the world
//! size and split back into the gradients' shapes and dtypes. Few large calls keep NCCL near
//! its bandwidth; the bound keeps the extra memory at one bucket. Packing is plain candle
//! tensor ops, so it runs on any device.

use super::job::GradReducer;
use crate::{Error, Result};
use candle_core::{DType, Tensor};
use std::ops::Range;

/// torch DDP's default `bucket_cap_mb`.
pub const DEFAULT_BUCKET_BYTES: usize = 25 << 20;

/// Consecutive index ranges of `sizes` (element counts) whose sums stay within `cap`
/// elements; a tensor larger than `cap` is a bucket of its own.
pub fn buckets(sizes: &[usize], cap: usize) -> Vec<Range<usize>> {
    let mut out = Vec::new();
    let (mut start, mut filled) = (0, 0);
    for (i, &n) in sizes.iter().enumerate() {
        if i > start && filled + n > cap {
            out.push(start..i);
            (start, filled) = (i, 0);
        }
        filled += n;
    }
    if start < sizes.len() {
        out.push(start..sizes.len());
    }
    out
}

/// One 1-D f32 tensor holding `ts` one after the other.
pub fn flatten(ts: &[Tensor]) -> Result<Tensor> {
    let flat = ts
        .iter()
        .map(|t| t.to_dtype(DType::F32)?.flatten_all())
        .collect::<candle_core::Result<Vec<_>>>()?;
    Ok(Tensor::cat(&flat, 0)?)
}

/// Splits a [`flatten`]ed tensor back into the shapes and dtypes of `like`.
pub fn unflatten(flat: &Tensor, like: &[Tensor]) -> Result<Vec<Tensor>> {
    let total: usize = like.iter().map(Tensor::elem_count).sum();
    if flat.dims() != [total] {
        return Err(Error::msg(format!(
            "gradient bucket: {:?} elements for {total} gradient values",
            flat.dims()
        )));
    }
    let mut at = 0;
    like.iter()
        .map(|t| {
            let n = t.elem_count();
            let part = flat
                .narrow(0, at, n)?
                .reshape(t.dims())?
                .to_dtype(t.dtype())?;
            at += n;
            Ok(part)
        })
        .collect()
}

/// The mean over the ranks of each gradient (same order, shapes and dtypes), in buckets of at
/// most `cap_bytes` of f32.
pub fn mean_over_ranks(
    grads: &[Tensor],
    reducer: &dyn GradReducer,
    cap_bytes: usize,
) -> Result<Vec<Tensor>> {
    let sizes: Vec<usize> = grads.iter().map(Tensor::elem_count).collect();
    let world = reducer.world_size() as f64;
    let mut out = Vec::with_capacity(grads.len());
    for b in buckets(&sizes, (cap_bytes / 4).max(1)) {
        let part = &grads[b];
        let sum = reducer.all_reduce_sum(&flatten(part)?)?;
        out.extend(unflatten(&(sum / world)?, part)?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn buckets_keep_order_and_bound_their_size() {
        assert_eq!(buckets(&[], 4), Vec::<Range<usize>>::new());
        assert_eq!(buckets(&[2, 2, 2], 4), vec![0..2, 2..3]);
        assert_eq!(buckets(&[5, 1, 1, 9, 3], 4), vec![0..1, 1..3, 3..4, 4..5]);
        assert_eq!(buckets(&[1, 1, 1], 100), vec![0..3]);
        let sizes = [3, 7, 1, 1, 8, 2, 2, 2, 5];
        let bs = buckets(&sizes, 6);
        let covered: Vec<usize> = bs.iter().flat_map(|r| r.clone()).collect();
        assert_eq!(covered, (0..sizes.len()).collect::<Vec<_>>());
        for r in &bs {
            let n: usize = sizes[r.clone()].iter().sum();
            assert!(n <= 6 || r.len() == 1, "{r:?} holds {n}");
        }
    }

    #[test]
    fn flatten_and_unflatten_round_trip_exactly() {
        let dev = Device::Cpu;
        let a = Tensor::new(&[[1.5f32, -2.25], [3.0, 1e-30]], &dev).unwrap();
        let b = Tensor::new(&[0.1f32, f32::MAX, -0.0], &dev).unwrap();
        let c = Tensor::new(&[[[0.3f64]]], &dev)
            .unwrap()
            .to_dtype(DType::BF16)
            .unwrap();
        let ts = [a, b, c];
        let flat = flatten(&ts).unwrap();
        assert_eq!(flat.dims(), [8]);
        let back = unflatten(&flat, &ts).unwrap();
        for (x, y) in ts.iter().zip(&back) {
            assert_eq!(x.dims(), y.dims());
            assert_eq!(x.dtype(), y.dtype());
            let bits = |t: &Tensor| -> Vec<u32> {
                t.to_dtype(DType::F32)
                    .unwrap()
                    .flatten_all()
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap()
                    .iter()
                    .map(|v| v.to_bits())
                    .collect()
            };
            assert_eq!(bits(x), bits(y));
        }
        assert!(unflatten(&flat.narrow(0, 0, 7).unwrap(), &ts).is_err());
    }

    /// A job of `world` identical ranks, each call logged (the reducer of one process that
    /// stands for all of them).
    struct Identical {
        world: usize,
        calls: std::cell::RefCell<Vec<usize>>,
    }

    impl GradReducer for Identical {
        fn rank(&self) -> usize {
            0
        }
        fn world_size(&self) -> usize {
            self.world
        }
        fn all_reduce_sum(&self, t: &Tensor) -> Result<Tensor> {
            self.calls.borrow_mut().push(t.elem_count());
            Ok((t * self.world as f64)?)
        }
    }

    #[test]
    fn the_mean_of_identical_ranks_is_the_gradient_itself_in_bounded_calls() {
        let dev = Device::Cpu;
        let grads: Vec<Tensor> = [vec![4usize, 3], vec![5], vec![2, 2], vec![1]]
            .iter()
            .enumerate()
            .map(|(i, s)| {
                Tensor::arange(0f32, s.iter().product::<usize>() as f32, &dev)
                    .unwrap()
                    .affine(0.5, i as f64)
                    .unwrap()
                    .reshape(s.as_slice())
                    .unwrap()
            })
            .collect();
        let r = Identical {
            world: 4,
            calls: Default::default(),
        };
        let mean = mean_over_ranks(&grads, &r, 4 * 12).unwrap();
        assert_eq!(*r.calls.borrow(), vec![12, 10]);
        for (g, m) in grads.iter().zip(&mean) {
            assert_eq!(g.dims(), m.dims());
            assert_eq!(
                g.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
                m.flatten_all().unwrap().to_vec1::<f32>().unwrap()
            );
        }
    }
}
