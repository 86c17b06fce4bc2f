//! Noise for the samplers and the training objective: a seeded generator (reproducible across
//! platforms and crate versions, no dependency) or an injected list of tensors consumed in the
//! sampler's documented draw order (tests replay the reference's recorded draws this way).

use crate::{Error, Result};
use candle_core::{DType, Device, Tensor};
use std::collections::VecDeque;

/// xoshiro256** seeded through splitmix64.
#[derive(Debug, Clone)]
pub struct Rng {
    s: [u64; 4],
    spare: Option<f64>,
}

impl Rng {
    pub fn new(seed: u64) -> Self {
        let mut z = seed;
        let mut next = || {
            z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut x = z;
            x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            x ^ (x >> 31)
        };
        Self {
            s: [next(), next(), next(), next()],
            spare: None,
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        let r = self.s[1].wrapping_mul(5).rotate_left(7).wrapping_mul(9);
        let t = self.s[1] << 17;
        self.s[2] ^= self.s[0];
        self.s[3] ^= self.s[1];
        self.s[1] ^= self.s[2];
        self.s[0] ^= self.s[3];
        self.s[2] ^= t;
        self.s[3] = self.s[3].rotate_left(45);
        r
    }

    /// Uniform in [0, 1) with 53 random bits.
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform integer in [lo, hi) (hi > lo), by rejection (no modulo bias).
    pub fn range(&mut self, lo: usize, hi: usize) -> usize {
        let n = (hi - lo) as u64;
        let zone = u64::MAX - u64::MAX % n;
        loop {
            let r = self.next_u64();
            if r < zone {
                return lo + (r % n) as usize;
            }
        }
    }

    /// Standard normal (Box–Muller, both values used).
    pub fn normal(&mut self) -> f64 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        let u1 = 1.0 - self.uniform(); // (0, 1]
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let th = 2.0 * std::f64::consts::PI * u2;
        self.spare = Some(r * th.sin());
        r * th.cos()
    }
}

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
    fn seeded_is_reproducible_and_standard() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        let xs: Vec<f64> = (0..20000).map(|_| a.normal()).collect();
        let ys: Vec<f64> = (0..20000).map(|_| b.normal()).collect();
        assert_eq!(xs, ys);
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64;
        assert!(
            mean.abs() < 0.03 && (var - 1.0).abs() < 0.05,
            "{mean} {var}"
        );
        assert_ne!(Rng::new(8).normal(), Rng::new(7).normal());
    }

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
