//! diffusers `DiagonalGaussianDistribution` (`models/autoencoders/vae.py`), the posterior of
//! the VAE encoder, and the seeded noise its `sample` draws.

use candle_core::{Device, Tensor};

/// `DiagonalGaussianDistribution` clamps logvar to this range.
const LOGVAR_MIN: f64 = -30.0;
const LOGVAR_MAX: f64 = 20.0;

/// The posterior of `encode`: `DiagonalGaussianDistribution(moments)` in PyTorch layout
/// `[B, latent, T', H/8, W/8]`.
#[derive(Debug, Clone)]
pub struct DiagonalGaussian {
    pub mean: Tensor,
    /// Clamped to [-30, 20] as upstream.
    pub logvar: Tensor,
}

impl DiagonalGaussian {
    /// Splits `[B, 2·latent, ...]` moments along channels into mean and (clamped) logvar.
    pub fn from_moments(moments: &Tensor) -> candle_core::Result<Self> {
        let c = moments.dim(1)? / 2;
        Ok(Self {
            mean: moments.narrow(1, 0, c)?.contiguous()?,
            logvar: moments.narrow(1, c, c)?.clamp(LOGVAR_MIN, LOGVAR_MAX)?,
        })
    }

    /// `mode()`: the mean.
    pub fn mode(&self) -> &Tensor {
        &self.mean
    }

    /// `exp(0.5 · logvar)`.
    pub fn std(&self) -> candle_core::Result<Tensor> {
        (&self.logvar * 0.5)?.exp()
    }

    /// `mean + std · noise` with caller-provided standard normal noise (e.g. recorded from torch).
    pub fn sample_with_noise(&self, noise: &Tensor) -> candle_core::Result<Tensor> {
        let noise = noise
            .to_dtype(self.mean.dtype())?
            .to_device(self.mean.device())?;
        &self.mean + self.std()?.mul(&noise)?
    }

    /// `sample()` with noise from a seeded, device-independent generator (not torch's stream).
    pub fn sample(&self, seed: u64) -> candle_core::Result<Tensor> {
        let noise = gaussian_noise(self.mean.dims(), seed)?;
        self.sample_with_noise(&noise)
    }
}

/// Standard normal f32 noise on the CPU from SplitMix64 + Box–Muller: the same values for a seed
/// on every device and platform.
pub fn gaussian_noise(shape: &[usize], seed: u64) -> candle_core::Result<Tensor> {
    let n: usize = shape.iter().product();
    let mut state = seed;
    let mut next = || {
        state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        // 53 random bits in (0, 1].
        ((z >> 11) as f64 + 1.0) / (1u64 << 53) as f64
    };
    let mut v = Vec::with_capacity(n + 1);
    while v.len() < n {
        let (u1, u2) = (next(), next());
        let r = (-2.0 * u1.ln()).sqrt();
        let th = 2.0 * std::f64::consts::PI * u2;
        v.push((r * th.cos()) as f32);
        v.push((r * th.sin()) as f32);
    }
    v.truncate(n);
    Tensor::from_vec(v, shape, &Device::Cpu)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_seeded_and_normal() -> candle_core::Result<()> {
        let a = gaussian_noise(&[4096], 7)?;
        let b = gaussian_noise(&[4096], 7)?;
        let c = gaussian_noise(&[4096], 8)?;
        assert_eq!(a.to_vec1::<f32>()?, b.to_vec1::<f32>()?);
        assert_ne!(a.to_vec1::<f32>()?, c.to_vec1::<f32>()?);
        let mean = a.mean_all()?.to_scalar::<f32>()?;
        let var = a.sqr()?.mean_all()?.to_scalar::<f32>()?;
        assert!(
            mean.abs() < 0.06 && (var - 1.0).abs() < 0.08,
            "{mean} {var}"
        );
        Ok(())
    }
}
