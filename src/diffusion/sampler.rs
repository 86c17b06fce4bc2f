//! Builds the configured sampler: the scheduler `diffusion.sampler` names, with its steps and
//! guidance, CLI flags overriding the config.

use super::ddim::Ddim;
use super::denoise::Sampler;
use super::dpmpp::DpmPp2mSde;
use super::guidance::Guidance;
use super::kinds::{CfgMode, SamplerKind};
use super::schedule::NoiseSchedule;
use crate::config::DiffusionSection;
use crate::{Error, Result};

/// Options that override the config's diffusion section (CLI flags).
#[derive(Debug, Clone, Default)]
pub struct SamplerOverrides {
    pub sampler: Option<SamplerKind>,
    pub steps: Option<usize>,
    pub cfg_scale: Option<f64>,
    pub cfg: Option<CfgMode>,
    pub eta: Option<f64>,
}

/// Builds the configured sampler (`diffusion.sampler`, steps, CFG) with CLI overrides.
pub fn build_sampler(d: &DiffusionSection, o: &SamplerOverrides) -> Result<Box<dyn Sampler>> {
    let schedule = NoiseSchedule::from_config(d)?;
    let steps = o.steps.unwrap_or(d.num_inference_steps);
    let guidance = Guidance {
        mode: o.cfg.unwrap_or(d.cfg),
        scale: o.cfg_scale.unwrap_or(d.cfg_scale),
        exp: d.cfg_exp,
    };
    if guidance.mode == CfgMode::None && o.cfg_scale.is_some() {
        tracing::warn!("--cfg-scale is ignored with --cfg none");
    }
    Ok(match o.sampler.unwrap_or(d.sampler) {
        SamplerKind::Ddim => Box::new(Ddim::new(schedule, steps, guidance, o.eta.unwrap_or(0.0))?),
        SamplerKind::DpmPp2mSde => {
            if o.eta.is_some_and(|e| e != 0.0) {
                return Err(Error::msg(
                    "--eta applies to the ddim sampler only (dpmpp2m-sde is stochastic by construction)",
                ));
            }
            Box::new(DpmPp2mSde::new(
                &schedule,
                d.snr_shift_scale,
                steps,
                guidance,
            )?)
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_and_overrides_pick_the_scheduler_and_guidance() {
        let d = DiffusionSection::default();
        let s = build_sampler(&d, &SamplerOverrides::default()).unwrap();
        assert_eq!(
            (s.kind(), s.num_steps(), s.guidance().mode),
            (SamplerKind::DpmPp2mSde, 50, CfgMode::Dynamic)
        );
        let o = SamplerOverrides {
            sampler: Some(SamplerKind::Ddim),
            steps: Some(7),
            cfg: Some(CfgMode::Constant),
            cfg_scale: Some(2.5),
            eta: Some(0.5),
        };
        let s = build_sampler(&d, &o).unwrap();
        assert_eq!(s.kind(), SamplerKind::Ddim);
        assert_eq!(s.num_steps(), 7);
        assert_eq!(s.guidance().scale, 2.5);
        assert_eq!(s.plan().unwrap().steps[3].cfg_scale, 2.5);
        let d = DiffusionSection {
            sampler: SamplerKind::Ddim,
            cfg: CfgMode::None,
            num_inference_steps: 4,
            ..Default::default()
        };
        let s = build_sampler(&d, &SamplerOverrides::default()).unwrap();
        assert_eq!((s.kind(), s.num_steps()), (SamplerKind::Ddim, 4));
        assert!(!s.guidance().guided());
    }

    #[test]
    fn eta_is_refused_for_the_released_sampler() {
        let o = SamplerOverrides {
            eta: Some(0.3),
            ..Default::default()
        };
        let e = build_sampler(&DiffusionSection::default(), &o)
            .err()
            .expect("refused")
            .to_string();
        assert!(e.contains("--eta") && e.contains("ddim"), "{e}");
    }
}
