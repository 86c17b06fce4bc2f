//! Noise for the samplers and the training objective: a seeded generator ([`Rng`], reproducible
//! across platforms and crate versions) or an injected list of tensors consumed in the
//! sampler's documented draw order (tests replay the reference's recorded draws this way).

use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use std::collections::VecDeque;

pub use crate::util::rng::Rng;

/// Whether a draw is rounded to bf16 (the release draws the initial action noise with
/// `randn_like` of a bf16 placeholder and casts it back to f32).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quantize {
    None,
    Bf16,
}

/// Where noise comes from.
#[derive(Debug)]
pub enum NoiseSource {
    Seeded(Rng),
    /// Tensors consumed front to back; each must have the requested shape.
    Injected(VecDeque<Tensor>),
}

impl NoiseSource {
    pub fn seeded(seed: u64) -> Self {
        Self::Seeded(Rng::new(seed))
    }

    pub fn injected(draws: impl IntoIterator<Item = Tensor>) -> Self {
        Self::Injected(draws.into_iter().collect())
    }

    /// Remaining injected draws (0 for a seeded source).
    pub fn remaining(&self) -> usize {
        match self {
            Self::Seeded(_) => 0,
            Self::Injected(q) => q.len(),
        }
    }

    /// A standard-normal f32 tensor of `shape`; `what` names the draw in errors.
    pub fn draw(
        &mut self,
        shape: &[usize],
        q: Quantize,
        device: &Device,
        what: &str,
    ) -> Result<Tensor> {
        let t = match self {
            Self::Seeded(rng) => {
                let n: usize = shape.iter().product();
                let v: Vec<f32> = (0..n).map(|_| rng.normal() as f32).collect();
                Tensor::from_vec(v, shape, device)?
            }
            Self::Injected(queue) => {
                let t = queue.pop_front().ok_or_else(|| {
                    Error::msg(format!(
                        "injected noise exhausted: no tensor left for {what} {shape:?}"
                    ))
                })?;
                if t.dims() != shape {
                    return Err(Error::msg(format!(
                        "injected noise for {what}: expected shape {shape:?}, found {:?}",
                        t.dims()
                    )));
                }
                t.to_dtype(DType::F32)?.to_device(device)?
            }
        };
        Ok(match q {
            Quantize::None => t,
            Quantize::Bf16 => t.to_dtype(DType::BF16)?.to_dtype(DType::F32)?,
        })
    }

    /// A uniform [0, 1) number (seeded) or the next injected scalar.
    pub fn uniform(&mut self, what: &str) -> Result<f64> {
        match self {
            Self::Seeded(rng) => Ok(rng.uniform()),
            Self::Injected(q) => {
                let t = q.pop_front().ok_or_else(|| {
                    Error::msg(format!(
                        "injected noise exhausted: no scalar left for {what}"
                    ))
                })?;
                Ok(t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?[0])
            }
        }
    }

    /// `n` integers in [lo, hi) (seeded) or the next injected integer tensor of `n` values.
    pub fn integers(&mut self, n: usize, lo: usize, hi: usize, what: &str) -> Result<Vec<usize>> {
        match self {
            Self::Seeded(rng) => Ok((0..n).map(|_| rng.range(lo, hi)).collect()),
            Self::Injected(q) => {
                let t = q.pop_front().ok_or_else(|| {
                    Error::msg(format!(
                        "injected noise exhausted: no integers left for {what}"
                    ))
                })?;
                let v = t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
                if v.len() != n {
                    return Err(Error::msg(format!(
                        "injected {what}: expected {n} values, found {}",
                        v.len()
                    )));
                }
                v.into_iter()
                    .map(|x| {
                        let i = x as usize;
                        if x < 0.0 || x.fract() != 0.0 || i < lo || i >= hi {
                            Err(Error::msg(format!(
                                "injected {what}: value {x} outside {lo}..{hi}"
                            )))
                        } else {
                            Ok(i)
                        }
                    })
                    .collect()
            }
        }
    }

    /// A `[n]` tensor of f32 (e.g. a keep-mask or log-sigma draws): seeded = `f(rng)` per entry.
    pub fn values(
        &mut self,
        n: usize,
        what: &str,
        mut f: impl FnMut(&mut Rng) -> f64,
    ) -> Result<Vec<f64>> {
        match self {
            Self::Seeded(rng) => Ok((0..n).map(|_| f(rng)).collect()),
            Self::Injected(q) => {
                let t = q.pop_front().ok_or_else(|| {
                    Error::msg(format!("injected noise exhausted: nothing left for {what}"))
                })?;
                let v = t.flatten_all()?.to_dtype(DType::F64)?.to_vec1::<f64>()?;
                if v.len() != n {
                    return Err(Error::msg(format!(
                        "injected {what}: expected {n} values, found {}",
                        v.len()
                    )));
                }
                Ok(v)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn injected_checks_shape_and_count() {
        let d = Device::Cpu;
        let mut n = NoiseSource::injected(vec![Tensor::zeros((2, 3), DType::F32, &d).unwrap()]);
        assert!(n.draw(&[3, 2], Quantize::None, &d, "x").is_err());
        let mut n = NoiseSource::injected(vec![Tensor::zeros((2, 3), DType::F32, &d).unwrap()]);
        assert!(n.draw(&[2, 3], Quantize::None, &d, "x").is_ok());
        assert!(n.draw(&[2, 3], Quantize::None, &d, "x").is_err());
    }

    #[test]
    fn bf16_quantisation() {
        let d = Device::Cpu;
        let mut n = NoiseSource::injected(vec![Tensor::new(&[1.0f32 + 1.0 / 1024.0], &d).unwrap()]);
        let t = n.draw(&[1], Quantize::Bf16, &d, "a").unwrap();
        assert_eq!(t.to_vec1::<f32>().unwrap(), vec![1.0]);
    }
}
