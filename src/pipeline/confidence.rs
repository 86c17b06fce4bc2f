//! Imagination-based confidence: `samples` chunks drawn for one observation and instruction
//! with different sampler noise (one batched denoise), and their agreement. Where the model is
//! unsure, its imagined futures and its action chunks disagree; the spread of both is reported
//! beside the chunk that is closest to the others (the medoid), which is the one executed.

use crate::{Error, Result};
use candle_core::{DType, Tensor};

/// Most chunks one request may draw (`--samples`).
pub const MAX_SAMPLES: usize = 64;

/// Agreement of the chunks drawn for each request of a batch.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Agreement {
    /// Chunks drawn per request.
    pub samples: usize,
    /// Per request: which sample was kept (the medoid of the action chunks).
    pub chosen: Vec<usize>,
    /// Per request: mean RMS distance of the action chunks to their mean, in the model's
    /// normalised action units.
    pub action_spread: Vec<f64>,
    /// Per request: the same for the imagined video latents, relative to their RMS.
    pub latent_spread: Vec<f64>,
    /// Per request: `1 / (1 + action_spread)`, in (0, 1]; only its order carries meaning.
    pub confidence: Vec<f64>,
}

/// Checks a `--samples` value.
pub fn check_samples(n: usize) -> Result<()> {
    if (1..=MAX_SAMPLES).contains(&n) {
        Ok(())
    } else {
        Err(Error::msg(format!(
            "--samples {n}: expected 1..={MAX_SAMPLES} chunks per request"
        )))
    }
}

/// `x` `[B, ...]` repeated `n` times along the batch, sample-major: row `s·B + r` is sample `s`
/// of request `r`.
pub fn repeat_batch(x: &Tensor, n: usize) -> Result<Tensor> {
    if n == 1 {
        return Ok(x.clone());
    }
    Ok(Tensor::cat(&vec![x; n], 0)?)
}

/// Per request, the host copies of its `n` samples, from a sample-major `[n·B, ...]` tensor.
fn per_request(x: &Tensor, n: usize) -> Result<Vec<Vec<Vec<f32>>>> {
    let nb = x.dim(0)?;
    if n == 0 || !nb.is_multiple_of(n) {
        return Err(Error::msg(format!(
            "confidence: batch {nb} is not a multiple of {n} samples"
        )));
    }
    let b = nb / n;
    let rows: Vec<Vec<f32>> = x.to_dtype(DType::F32)?.flatten_from(1)?.to_vec2()?;
    Ok((0..b)
        .map(|r| (0..n).map(|s| rows[s * b + r].clone()).collect())
        .collect())
}

fn mean(samples: &[Vec<f32>]) -> Vec<f64> {
    let mut m = vec![0f64; samples[0].len()];
    for s in samples {
        for (a, &v) in m.iter_mut().zip(s) {
            *a += v as f64;
        }
    }
    m.iter_mut().for_each(|a| *a /= samples.len() as f64);
    m
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (sum, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    (sum / n.max(1) as f64).sqrt()
}

/// Mean RMS distance of the samples to their mean, and the RMS of the mean.
fn spread(samples: &[Vec<f32>]) -> (f64, f64) {
    let m = mean(samples);
    let d = samples
        .iter()
        .map(|s| rms(s.iter().zip(&m).map(|(&v, &c)| v as f64 - c)))
        .sum::<f64>()
        / samples.len() as f64;
    (d, rms(m.iter().copied()))
}

/// The sample with the least summed squared distance to the others (the first on ties).
fn medoid(samples: &[Vec<f32>]) -> usize {
    let cost = |i: usize| -> f64 {
        samples
            .iter()
            .map(|t| {
                samples[i]
                    .iter()
                    .zip(t)
                    .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
                    .sum::<f64>()
            })
            .sum()
    };
    (0..samples.len())
        .map(|i| (i, cost(i)))
        .fold(
            (0, f64::INFINITY),
            |best, (i, c)| if c < best.1 { (i, c) } else { best },
        )
        .0
}

/// The agreement of `n` sample-major chunks: `actions` `[n·B, K, D]`, `latents` `[n·B, F, ...]`.
pub fn agreement(actions: &Tensor, latents: &Tensor, n: usize) -> Result<Agreement> {
    let acts = per_request(actions, n)?;
    let lats = per_request(latents, n)?;
    let mut a = Agreement {
        samples: n,
        chosen: vec![],
        action_spread: vec![],
        latent_spread: vec![],
        confidence: vec![],
    };
    for (act, lat) in acts.iter().zip(&lats) {
        let (sa, _) = spread(act);
        let (sl, scale) = spread(lat);
        a.chosen.push(medoid(act));
        a.action_spread.push(sa);
        a.latent_spread
            .push(if scale > 0.0 { sl / scale } else { sl });
        a.confidence.push(1.0 / (1.0 + sa));
    }
    Ok(a)
}

/// Rows `chosen[r]·B + r` of a sample-major `[n·B, ...]` tensor: `[B, ...]`.
pub fn select(x: &Tensor, n: usize, chosen: &[usize]) -> Result<Tensor> {
    let b = x.dim(0)? / n.max(1);
    if chosen.len() != b {
        return Err(Error::msg(format!(
            "confidence: {} choices for a batch of {b}",
            chosen.len()
        )));
    }
    let idx: Vec<u32> = chosen
        .iter()
        .enumerate()
        .map(|(r, &s)| (s * b + r) as u32)
        .collect();
    let idx = Tensor::new(idx.as_slice(), x.device())?;
    Ok(x.index_select(&idx, 0)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn t(rows: &[[f32; 2]]) -> Tensor {
        let flat: Vec<f32> = rows.iter().flatten().copied().collect();
        Tensor::from_vec(flat, (rows.len(), 2), &Device::Cpu).unwrap()
    }

    /// Two requests, three samples each (sample-major rows s·2 + r): request 0's samples agree,
    /// request 1's spread out; hand-computed spreads and medoids.
    #[test]
    fn spreads_medoids_and_selection_by_hand() {
        // request 0: (1,1), (1,1), (1,1); request 1: (0,0), (3,0), (1,0)
        let x = t(&[[1., 1.], [0., 0.], [1., 1.], [3., 0.], [1., 1.], [1., 0.]]);
        let a = agreement(&x, &x, 3).unwrap();
        assert_eq!(a.chosen, vec![0, 2]);
        assert_eq!(a.action_spread[0], 0.0);
        assert_eq!(a.confidence[0], 1.0);
        // mean (4/3, 0); distances |x - m| = 4/3, 5/3, 1/3 over 2 elements -> rms = d/sqrt 2
        let want = (4.0 / 3.0 + 5.0 / 3.0 + 1.0 / 3.0) / 3.0 / 2f64.sqrt();
        assert!(
            (a.action_spread[1] - want).abs() < 1e-12,
            "{:?}",
            a.action_spread
        );
        // relative to the RMS of the mean (4/3, 0) = (4/3)/sqrt 2
        let rel = want / (4.0 / 3.0 / 2f64.sqrt());
        assert!((a.latent_spread[1] - rel).abs() < 1e-12);
        assert!(a.confidence[1] < a.confidence[0]);
        let s = select(&x, 3, &a.chosen).unwrap();
        assert_eq!(
            s.to_vec2::<f32>().unwrap(),
            vec![vec![1., 1.], vec![1., 0.]]
        );
    }

    #[test]
    fn repeat_is_sample_major_and_bad_counts_are_refused() {
        let x = t(&[[1., 2.], [3., 4.]]);
        let r = repeat_batch(&x, 2).unwrap();
        assert_eq!(
            r.to_vec2::<f32>().unwrap(),
            vec![vec![1., 2.], vec![3., 4.], vec![1., 2.], vec![3., 4.]]
        );
        assert!(agreement(&x, &x, 3).is_err());
        assert!(check_samples(0).is_err() && check_samples(MAX_SAMPLES + 1).is_err());
        check_samples(MAX_SAMPLES).unwrap();
    }
}
