//! Classifier-free guidance: constant, dynamic (scale follows the timestep) or none. The
//! denoising loop applies it; the schedulers carry the setting so their plans print its scales.

use super::kinds::CfgMode;
use crate::{Error, Result};
use candle_core::Tensor;

/// The guidance setting: mode, base scale and the dynamic schedule's exponent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Guidance {
    pub mode: CfgMode,
    pub scale: f64,
    /// Exponent of the dynamic schedule (5 in the release and diffusers).
    pub exp: f64,
}

impl Guidance {
    /// Whether the model is called on [uncond, cond].
    pub fn guided(&self) -> bool {
        self.mode != CfgMode::None
    }

    /// The scale at DDPM timestep `t` of an `num_steps`-step run (1 for `none`).
    ///
    /// Mirrors `DynamicCFG.scale_schedule(step_index = num_steps − t)` and the pipeline's
    /// `(num_inference_steps − t)/num_inference_steps`: the base is negative for t > N, which
    /// only has a real power for an integral exponent (Python would return a complex number).
    pub fn scale_at(&self, t: usize, num_steps: usize) -> Result<f64> {
        match self.mode {
            CfgMode::None => Ok(1.0),
            CfgMode::Constant => Ok(self.scale),
            CfgMode::Dynamic => {
                let base = (num_steps as f64 - t as f64) / num_steps as f64;
                if base < 0.0 && self.exp.fract() != 0.0 {
                    return Err(Error::field(
                        "diffusion.cfg_exp",
                        self.exp,
                        format!(
                            "an integer: dynamic CFG raises (N − t)/N = {base} (negative) to this power"
                        ),
                    ));
                }
                let p = base.powf(self.exp);
                Ok(1.0 + self.scale * (1.0 - (std::f64::consts::PI * p).cos()) / 2.0)
            }
        }
    }
}

/// `uncond + s·(cond − uncond)` on the two halves of a `[2B, ..]` tensor (uncond first), in the
/// tensor's dtype (`NoDynamicThresholding`, the pipeline's `noise_pred_uncond + g·(...)`).
pub fn combine(both: &Tensor, scale: f64) -> Result<Tensor> {
    let b2 = both.dim(0)?;
    if b2 % 2 != 0 {
        return Err(Error::msg(format!(
            "CFG expects a [2B, ..] batch (uncond, cond), found leading dim {b2}"
        )));
    }
    let u = both.narrow(0, 0, b2 / 2)?;
    let c = both.narrow(0, b2 / 2, b2 / 2)?;
    Ok((&u + (c - &u)?.affine(scale, 0.0)?)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn release_table_values() {
        // videovla-release.md §3 table: t=999 -> 2.291487, t=219 -> 6.685006, t=19 -> 1.123398.
        let g = Guidance {
            mode: CfgMode::Dynamic,
            scale: 6.0,
            exp: 5.0,
        };
        for (t, want) in [
            (999, 2.291487),
            (219, 6.685006),
            (19, 1.123398),
            (59, 1.000001),
        ] {
            let s = g.scale_at(t, 50).unwrap();
            assert!((s - want).abs() < 1e-6, "t={t}: {s} vs {want}");
        }
        let g = Guidance { exp: 4.5, ..g };
        assert!(g.scale_at(999, 50).is_err());
        assert!(g.scale_at(19, 50).is_ok());
    }
}
