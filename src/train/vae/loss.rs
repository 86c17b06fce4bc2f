//! The VAE training objective (the diffusers autoencoder training loss without its perceptual
//! and adversarial terms): `recon(decode(z), x) + kl_weight · KL(q(z|x) ‖ N(0, I))` with
//! `z = posterior.sample()`, and the reconstruction PSNR validation reports.

use super::config::ReconLoss;
use crate::models::vae::{AutoencoderKLCogVideoX, DiagonalGaussian};
use crate::Result;
use candle_core::{DType, Tensor};

/// One clip batch's loss: the scalar to differentiate and its parts.
pub struct VaeLoss {
    pub total: Tensor,
    pub recon: Tensor,
    pub kl: Tensor,
}

/// `DiagonalGaussianDistribution.kl()` then `.mean()`: `0.5 · Σ(μ² + σ² − 1 − log σ²)` over
/// dims 1..=3 and the mean over the rest. Upstream wrote the sum for images `[B, C, H, W]`; on
/// the video posterior `[B, C, T, h, w]` it sums C, T and h and averages over B and w, kept
/// here as upstream computes it.
pub fn kl_mean(post: &DiagonalGaussian) -> candle_core::Result<Tensor> {
    let mean = post.mean.to_dtype(DType::F32)?;
    let logvar = post.logvar.to_dtype(DType::F32)?;
    let var = logvar.exp()?;
    let terms = ((mean.sqr()? + var)? - 1.0)?.sub(&logvar)?;
    (terms.sum_keepdim(3)?.sum_keepdim(2)?.sum_keepdim(1)? * 0.5)?.mean_all()
}

/// Mean L1 or L2 distance (`F.l1_loss` / `F.mse_loss`, reduction `mean`).
pub fn recon_loss(kind: ReconLoss, pred: &Tensor, target: &Tensor) -> candle_core::Result<Tensor> {
    let d = (pred.to_dtype(DType::F32)? - target.to_dtype(DType::F32)?)?;
    match kind {
        ReconLoss::L1 => d.abs()?.mean_all(),
        ReconLoss::L2 => d.sqr()?.mean_all(),
    }
}

/// The loss of clips `x` `[B, 3, T, H, W]` in [-1, 1]; the posterior sample's noise comes
/// from `seed`.
pub fn vae_loss(
    vae: &AutoencoderKLCogVideoX,
    x: &Tensor,
    kind: ReconLoss,
    kl_weight: f64,
    seed: u64,
) -> Result<VaeLoss> {
    let post = vae.encode(x)?;
    let z = post.sample(seed)?;
    let rec = vae.decode(&z)?;
    let recon = recon_loss(kind, &rec, x)?;
    let kl = kl_mean(&post)?;
    let total = (&recon + (&kl * kl_weight)?)?;
    Ok(VaeLoss { total, recon, kl })
}

/// Sum of squared errors on the [0, 1] scale of a reconstruction (clamped to [-1, 1], as
/// frames are when written) against `x`, and the element count.
pub fn squared_error01(rec: &Tensor, x: &Tensor) -> Result<(f64, usize)> {
    let r = rec.to_dtype(DType::F32)?.clamp(-1f32, 1f32)?;
    let d = ((r - x.to_dtype(DType::F32)?)? * 0.5)?;
    let s = d
        .sqr()?
        .sum_all()?
        .to_dtype(DType::F64)?
        .to_scalar::<f64>()?;
    Ok((s, x.elem_count()))
}

/// PSNR in dB of a mean squared error on the [0, 1] scale (peak 1).
pub fn psnr(mse01: f64) -> f64 {
    10.0 * (1.0 / mse01.max(1e-20)).log10()
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn kl_matches_the_closed_form_and_psnr_the_definition() {
        let dev = Device::Cpu;
        // μ = 1, log σ² = 0 everywhere on [1, 2, 1, 1, 3]: per (b, w) 0.5 · Σ_{c,t,h} 1 = 1.
        let m = Tensor::cat(
            &[
                Tensor::ones((1, 2, 1, 1, 3), DType::F32, &dev).unwrap(),
                Tensor::zeros((1, 2, 1, 1, 3), DType::F32, &dev).unwrap(),
            ],
            1,
        )
        .unwrap();
        let post = DiagonalGaussian::from_moments(&m).unwrap();
        let kl = kl_mean(&post).unwrap().to_scalar::<f32>().unwrap();
        assert!((kl - 1.0).abs() < 1e-6, "{kl}");
        let x = Tensor::zeros((1, 3, 1, 2, 2), DType::F32, &dev).unwrap();
        // An error of 0.2 in [-1, 1] is 0.1 on [0, 1]: MSE 0.01, 20 dB.
        let r = (x.ones_like().unwrap() * 0.2).unwrap();
        let (s, n) = squared_error01(&r, &x).unwrap();
        assert!((psnr(s / n as f64) - 20.0).abs() < 1e-4);
        let l1 = recon_loss(ReconLoss::L1, &r, &x).unwrap();
        let l2 = recon_loss(ReconLoss::L2, &r, &x).unwrap();
        assert!((l1.to_scalar::<f32>().unwrap() - 0.2).abs() < 1e-6);
        assert!((l2.to_scalar::<f32>().unwrap() - 0.04).abs() < 1e-6);
    }
}
