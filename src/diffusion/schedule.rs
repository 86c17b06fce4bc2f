//! The DDPM noise schedule (diffusers `CogVideoXDDIMScheduler.__init__`): scaled-linear betas
//! in f64, ᾱ = cumprod(1 − β), SNR shift, zero-terminal-SNR rescale; trailing timesteps; and the
//! v ↔ x0 ↔ ε conversions of the v-prediction parametrisation.

use super::kinds::{BetaSchedule, PredictionType};
use crate::config::DiffusionSection;
use crate::{Error, Result};
use candle_core::Tensor;

/// `torch.linspace(start, end, steps, dtype=float64)` exactly: the CPU kernel fills the first
/// half from `start` and the second half from `end` (aten `linspace` kernel).
pub fn torch_linspace_f64(start: f64, end: f64, steps: usize) -> Vec<f64> {
    if steps == 0 {
        return vec![];
    }
    if steps == 1 {
        return vec![start];
    }
    let step = (end - start) / (steps - 1) as f64;
    let halfway = steps / 2;
    (0..steps)
        .map(|i| {
            if i < halfway {
                start + step * i as f64
            } else {
                end - step * (steps - i - 1) as f64
            }
        })
        .collect()
}

/// Scaled-linear betas in f64 (diffusers `scaled_linear`).
pub fn scaled_linear_betas(beta_start: f64, beta_end: f64, n: usize) -> Vec<f64> {
    torch_linspace_f64(beta_start.sqrt(), beta_end.sqrt(), n)
        .into_iter()
        .map(|b| b * b)
        .collect()
}

/// ᾱ = cumprod(1 − β) in f64.
pub fn cumprod_alphas(betas: &[f64]) -> Vec<f64> {
    let mut acc = 1.0f64;
    betas
        .iter()
        .map(|b| {
            acc *= 1.0 - b;
            acc
        })
        .collect()
}

/// SNR shift: ᾱ ← ᾱ / (s + (1 − s) ᾱ), i.e. SNR / s (`snr_shift_scale`, 1 = identity).
pub fn shift_snr(alphas_cumprod: &mut [f64], s: f64) {
    for a in alphas_cumprod.iter_mut() {
        *a /= s + (1.0 - s) * *a;
    }
}

/// Zero terminal SNR (Lin et al. 2023, Alg. 1) on √ᾱ in f64: shift so the last is 0, scale so the
/// first is unchanged (diffusers `rescale_zero_terminal_snr`).
pub fn rescale_zero_terminal_snr(alphas_cumprod: &mut [f64]) {
    let Some((&first, &last)) = alphas_cumprod.first().zip(alphas_cumprod.last()) else {
        return;
    };
    let (s0, st) = (first.sqrt(), last.sqrt());
    for a in alphas_cumprod.iter_mut() {
        let mut r = a.sqrt();
        r -= st;
        r *= s0 / (s0 - st);
        *a = r * r;
    }
}

/// The 1000-step (by default) ᾱ table plus the value used past the last step.
#[derive(Debug, Clone, PartialEq)]
pub struct NoiseSchedule {
    /// ᾱ_t, t = 0..num_train_timesteps, f64.
    pub alphas_cumprod: Vec<f64>,
    /// ᾱ "before" t = 0 (`set_alpha_to_one`: 1.0).
    pub final_alpha_cumprod: f64,
    /// ᾱ before the SNR shift and zero-SNR rescale (what the release's discretisation indexes).
    pub base_alphas_cumprod: Vec<f64>,
}

impl NoiseSchedule {
    /// Builds the table from explicit parameters (diffusers `CogVideoXDDIMScheduler.__init__`).
    pub fn new(
        num_train_timesteps: usize,
        beta_start: f64,
        beta_end: f64,
        beta_schedule: BetaSchedule,
        snr_shift_scale: f64,
        rescale_betas_zero_snr: bool,
    ) -> Result<Self> {
        if num_train_timesteps < 2 {
            return Err(Error::field(
                "diffusion.num_train_timesteps",
                num_train_timesteps,
                ">= 2",
            ));
        }
        if snr_shift_scale.is_nan() || snr_shift_scale <= 0.0 {
            return Err(Error::field(
                "diffusion.snr_shift_scale",
                snr_shift_scale,
                "> 0",
            ));
        }
        let betas = match beta_schedule {
            BetaSchedule::ScaledLinear => {
                scaled_linear_betas(beta_start, beta_end, num_train_timesteps)
            }
            BetaSchedule::Linear => {
                // diffusers builds `linear` betas in float32.
                torch_linspace_f64(beta_start, beta_end, num_train_timesteps)
                    .into_iter()
                    .map(|b| b as f32 as f64)
                    .collect()
            }
        };
        let base = cumprod_alphas(&betas);
        let mut ac = base.clone();
        shift_snr(&mut ac, snr_shift_scale);
        if rescale_betas_zero_snr {
            rescale_zero_terminal_snr(&mut ac);
        }
        Ok(Self {
            alphas_cumprod: ac,
            final_alpha_cumprod: 1.0,
            base_alphas_cumprod: base,
        })
    }

    /// From the config's diffusion section (v-prediction is the only supported parametrisation).
    pub fn from_config(d: &DiffusionSection) -> Result<Self> {
        if d.prediction_type != PredictionType::VPrediction {
            return Err(Error::field(
                "diffusion.prediction_type",
                d.prediction_type,
                format!(
                    "\"{}\" (VideoVLA and CogVideoX-5B are v-prediction models)",
                    PredictionType::VPrediction
                ),
            ));
        }
        Self::new(
            d.num_train_timesteps,
            d.beta_start,
            d.beta_end,
            d.beta_schedule,
            d.snr_shift_scale,
            d.rescale_betas_zero_snr,
        )
    }

    pub fn num_train_timesteps(&self) -> usize {
        self.alphas_cumprod.len()
    }

    /// ᾱ at `t`, or `final_alpha_cumprod` for t < 0 (diffusers' `prev_timestep >= 0` branch).
    pub fn alpha_cumprod_at(&self, t: i64) -> Result<f64> {
        if t < 0 {
            return Ok(self.final_alpha_cumprod);
        }
        self.alphas_cumprod.get(t as usize).copied().ok_or_else(|| {
            Error::msg(format!(
                "timestep {t} out of range 0..{}",
                self.alphas_cumprod.len()
            ))
        })
    }

    /// diffusers `timestep_spacing="trailing"`: `round(arange(T, 0, -T/N)) − 1`, descending.
    pub fn trailing_timesteps(&self, n: usize) -> Result<Vec<usize>> {
        let t = self.num_train_timesteps();
        if n == 0 || n > t {
            return Err(Error::field("--steps", n, format!("1..={t}")));
        }
        let ratio = t as f64 / n as f64;
        // numpy arange(start, stop, step): start + i*step for i < ceil((stop-start)/step).
        let len = ((0.0 - t as f64) / -ratio).ceil() as usize;
        Ok((0..len)
            .map(|i| (t as f64 + i as f64 * -ratio).round_ties_even() as i64 - 1)
            .map(|x| x.max(0) as usize)
            .collect())
    }
}

/// x0 = √ᾱ·x_t − √(1−ᾱ)·v (coefficients rounded to the tensor dtype, as torch does with 0-dim
/// f64 tensors against f32 tensors).
pub fn x0_from_v(x_t: &Tensor, v: &Tensor, alpha_cumprod: f64) -> Result<Tensor> {
    Ok((x_t.affine(alpha_cumprod.sqrt(), 0.0)? - v.affine((1.0 - alpha_cumprod).sqrt(), 0.0)?)?)
}

/// ε = √(1−ᾱ)·x_t + √ᾱ·v.
pub fn eps_from_v(x_t: &Tensor, v: &Tensor, alpha_cumprod: f64) -> Result<Tensor> {
    Ok((x_t.affine((1.0 - alpha_cumprod).sqrt(), 0.0)? + v.affine(alpha_cumprod.sqrt(), 0.0)?)?)
}

/// v = √ᾱ·ε − √(1−ᾱ)·x0.
pub fn v_from_x0_eps(x0: &Tensor, eps: &Tensor, alpha_cumprod: f64) -> Result<Tensor> {
    Ok((eps.affine(alpha_cumprod.sqrt(), 0.0)? - x0.affine((1.0 - alpha_cumprod).sqrt(), 0.0)?)?)
}

/// x_t = √ᾱ·x0 + √(1−ᾱ)·ε (forward noising).
pub fn add_noise(x0: &Tensor, eps: &Tensor, alpha_cumprod: f64) -> Result<Tensor> {
    Ok((x0.affine(alpha_cumprod.sqrt(), 0.0)? + eps.affine((1.0 - alpha_cumprod).sqrt(), 0.0)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn five_b() -> NoiseSchedule {
        NoiseSchedule::from_config(&DiffusionSection::default()).unwrap()
    }

    #[test]
    fn zero_terminal_snr_and_first_value() {
        let s = five_b();
        assert_eq!(s.alphas_cumprod.len(), 1000);
        assert_eq!(s.alphas_cumprod[999], 0.0);
        // cogvideox.md §7.1: ac[0] = 0.99915 for the 5B config.
        assert!((s.alphas_cumprod[0] - 0.99915).abs() < 1e-5);
        assert!(s.alphas_cumprod.windows(2).all(|w| w[0] > w[1]));
    }

    #[test]
    fn trailing_spacing() {
        let s = five_b();
        assert_eq!(
            s.trailing_timesteps(10).unwrap(),
            vec![999, 899, 799, 699, 599, 499, 399, 299, 199, 99]
        );
        assert_eq!(s.trailing_timesteps(4).unwrap(), vec![999, 749, 499, 249]);
        assert_eq!(s.trailing_timesteps(1).unwrap(), vec![999]);
        let t50 = s.trailing_timesteps(50).unwrap();
        assert_eq!((t50[0], t50[49], t50.len()), (999, 19, 50));
        assert!(s.trailing_timesteps(0).is_err());
        assert!(s.trailing_timesteps(1001).is_err());
    }

    #[test]
    fn conversions_round_trip() {
        let d = Device::Cpu;
        let x0 = Tensor::new(&[0.3f32, -1.2, 2.0], &d).unwrap();
        let e = Tensor::new(&[1.0f32, 0.5, -0.7], &d).unwrap();
        let a = 0.37;
        let xt = add_noise(&x0, &e, a).unwrap();
        let v = v_from_x0_eps(&x0, &e, a).unwrap();
        let x0b = x0_from_v(&xt, &v, a).unwrap();
        let eb = eps_from_v(&xt, &v, a).unwrap();
        let d0: f32 = (x0b - &x0)
            .unwrap()
            .abs()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap();
        let d1: f32 = (eb - &e)
            .unwrap()
            .abs()
            .unwrap()
            .max(0)
            .unwrap()
            .to_scalar()
            .unwrap();
        assert!(d0 < 1e-6 && d1 < 1e-6, "{d0} {d1}");
    }

    #[test]
    fn rejects_other_parametrisations() {
        let d = DiffusionSection {
            prediction_type: PredictionType::Epsilon,
            ..Default::default()
        };
        assert!(NoiseSchedule::from_config(&d).is_err());
    }
}
