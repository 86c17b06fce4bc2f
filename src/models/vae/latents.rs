//! VAE latents ↔ the DiT's latent layout. The VAE works in `[B, C, F, h, w]` with unscaled
//! latents; the DiT sees `scaling_factor · z` frame-major, `[B, F, C, h, w]` (the released
//! `encode_first_stage` / `decode_first_stage`, CogVideoX's `latents * vae.scaling_factor` and
//! `permute(0, 2, 1, 3, 4)`).

use candle_core::{DType, Result, Tensor};

/// VAE latents `[B, C, F, h, w]` → DiT latents `[B, F, C, h, w]` in f32, times `scaling_factor`.
pub fn to_dit_latents(z: &Tensor, scaling_factor: f64) -> Result<Tensor> {
    (z.to_dtype(DType::F32)? * scaling_factor)?.permute((0, 2, 1, 3, 4))
}

/// DiT latents `[B, F, C, h, w]` → VAE latents `[B, C, F, h, w]`, divided by `scaling_factor`
/// (what the decoder takes).
pub fn from_dit_latents(x: &Tensor, scaling_factor: f64) -> Result<Tensor> {
    x.permute((0, 2, 1, 3, 4))? / scaling_factor
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn scales_permutes_and_inverts() {
        let z = Tensor::arange(0f32, 2.0 * 3.0 * 4.0 * 5.0, &Device::Cpu)
            .unwrap()
            .reshape((1, 2, 3, 4, 5))
            .unwrap();
        let d = to_dit_latents(&z, 0.5).unwrap();
        assert_eq!(d.dims(), &[1, 3, 2, 4, 5]);
        // Channel 1, frame 2, row 3, column 4 of z.
        let want = z
            .get(0)
            .unwrap()
            .get(1)
            .unwrap()
            .get(2)
            .unwrap()
            .get(3)
            .unwrap();
        let got = d
            .get(0)
            .unwrap()
            .get(2)
            .unwrap()
            .get(1)
            .unwrap()
            .get(3)
            .unwrap();
        let (want, got) = (
            want.to_vec1::<f32>().unwrap(),
            got.to_vec1::<f32>().unwrap(),
        );
        assert_eq!(got[4], want[4] * 0.5);
        let back = from_dit_latents(&d, 0.5).unwrap();
        assert_eq!(back.dims(), z.dims());
        let diff = (back - &z).unwrap().abs().unwrap().max_all().unwrap();
        assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0);
    }
}
