//! The released sampler: `VPSDEDPMPP2MSampler_withact` (SDE DPM-Solver++(2M) in the √ᾱ
//! parametrisation) with `ZeroSNRDDPMDiscretization`, `DiscreteDenoiser_withact` sigma snapping,
//! `VideoScaling` and `DynamicCFG`, for video latents and actions jointly. Quirks reproduced:
//!
//! - timesteps `linspace(T−1, 0, N, endpoint=False).astype(int)[::-1]` (999, 979, …, 19), and the
//!   zero-SNR rescale applied to that N-subset of √ᾱ in f32 (not to the full table);
//! - the denoiser snaps the sampler's √ᾱ to the nearest entry of its own (full-table) rescale;
//!   c_skip/c_out use the snapped value, the time embedding the integer t;
//! - CFG on x0 for both streams with the scale indexed by the DDPM timestep (`num_steps − t`);
//! - first step: a = 0 ⇒ λ = −∞, h = ∞ (IEEE algebra kept: x₁ = n·D + √(1−n²)·ε);
//! - every step but the last draws the discarded first-order noise too (order: video-std,
//!   action-std, video-2nd, action-2nd; step 0 draws 2, the last none);
//! - the last step returns the CFG x0 itself; the initial action noise is bf16-quantised.

use super::guidance::Guidance;
use super::kinds::SamplerKind;
use super::noise::Quantize;
use super::schedule::NoiseSchedule;
use super::scheduler::{draw, num, Plan, PlanStep, Scheduler, StepInput, StepOutput};
use crate::{Error, Result};
use candle_core::Tensor;

/// `generate_roughly_equally_spaced_steps(n, T)`: numpy `linspace(T−1, 0, n, endpoint=False)`
/// truncated to int, ascending.
pub fn release_timesteps(n: usize, num_train_timesteps: usize) -> Vec<usize> {
    let start = (num_train_timesteps - 1) as f64;
    let step = (0.0 - start) / n as f64;
    let mut v: Vec<usize> = (0..n).map(|i| (i as f64 * step + start) as usize).collect();
    v.reverse();
    v
}

/// `ZeroSNRDDPMDiscretization.get_sigmas` on ᾱ (f64, already SNR-shifted) at `idx` (ascending
/// t): f32 √ᾱ, shifted so the last is 0 and scaled so the first is unchanged, in f32 as torch
/// does. Returned in the same (ascending-t) order.
pub fn release_rescaled_sqrt(alphas_cumprod: &[f64], idx: &[usize]) -> Vec<f32> {
    let mut s: Vec<f32> = idx
        .iter()
        .map(|&t| (alphas_cumprod[t] as f32).sqrt())
        .collect();
    let (s0, st) = (s[0], s[s.len() - 1]);
    let factor = s0 / (s0 - st);
    for x in s.iter_mut() {
        *x -= st;
        *x *= factor;
    }
    s
}

/// Per-step scalars in f32, with the released formulas and operation order.
#[derive(Debug, Clone, Copy)]
pub struct DpmStep {
    pub timestep: usize,
    /// Sampler √ᾱ: current, next, previous (None at step 0).
    pub alpha: f32,
    pub next_alpha: f32,
    pub prev_alpha: Option<f32>,
    /// Denoiser table index and value the current √ᾱ snaps to.
    pub snap_index: usize,
    pub snapped_alpha: f32,
    /// x0 = c_out·v + c_skip·x.
    pub c_skip: f32,
    pub c_out: f32,
    pub h: f32,
    pub r: Option<f32>,
    pub mult1: f32,
    pub mult2: f32,
    pub mult3: Option<f32>,
    pub mult4: Option<f32>,
    pub mult_noise: f32,
    /// Last step: return the CFG x0.
    pub returns_x0: bool,
}

fn lambda(a_sqrt: f32) -> f32 {
    let ac = a_sqrt * a_sqrt;
    (ac / (1.0 - ac)).sqrt().ln()
}

#[derive(Debug, Clone)]
pub struct DpmPp2mSde {
    guidance: Guidance,
    steps: Vec<DpmStep>,
    /// The denoiser's 1000-entry √ᾱ table (index = t).
    denoiser_table: Vec<f32>,
}

impl DpmPp2mSde {
    /// `schedule.base_alphas_cumprod` is the un-rescaled ᾱ; the SNR shift (`shift_scale`) is
    /// applied here as the release does (before the f32 rescale).
    pub fn new(
        schedule: &NoiseSchedule,
        shift_scale: f64,
        n: usize,
        guidance: Guidance,
    ) -> Result<Self> {
        let tt = schedule.num_train_timesteps();
        if n < 2 || n >= tt {
            return Err(Error::field(
                "--steps",
                n,
                format!("2..{tt} for dpmpp2m-sde (the released discretisation needs n < T and a final x0 step)"),
            ));
        }
        let mut ac = schedule.base_alphas_cumprod.clone();
        super::schedule::shift_snr(&mut ac, shift_scale);
        let all: Vec<usize> = (0..tt).collect();
        let denoiser_table = release_rescaled_sqrt(&ac, &all);
        let ts = release_timesteps(n, tt);
        let asc = release_rescaled_sqrt(&ac, &ts);
        // Descending t, plus the appended 1.0 (`VideoDDIMSampler.prepare_sampling_loop`).
        let mut a: Vec<f32> = asc.iter().rev().copied().collect();
        a.push(1.0);
        let ts_desc: Vec<usize> = ts.iter().rev().copied().collect();
        let mut steps = Vec::with_capacity(n);
        for i in 0..n {
            let (cur, nxt) = (a[i], a[i + 1]);
            let prev = if i == 0 { None } else { Some(a[i - 1]) };
            let (snap_index, snapped_alpha) = snap(&denoiser_table, cur);
            let c_out = -((1.0 - snapped_alpha * snapped_alpha).sqrt());
            let lam = lambda(cur);
            let lam_next = lambda(nxt);
            let h = lam_next - lam;
            let r = prev.map(|p| (lam - lambda(p)) / h);
            let mult1 = ((1.0 - nxt * nxt) / (1.0 - cur * cur)).sqrt() * (-h).exp();
            let mult2 = (-2.0 * h).exp_m1() * nxt;
            let mult_noise = (1.0 - nxt * nxt).sqrt() * (1.0 - (-2.0 * h).exp()).sqrt();
            steps.push(DpmStep {
                timestep: ts_desc[i],
                alpha: cur,
                next_alpha: nxt,
                prev_alpha: prev,
                snap_index,
                snapped_alpha,
                c_skip: snapped_alpha,
                c_out,
                h,
                r,
                mult1,
                mult2,
                mult3: r.map(|r| 1.0 + 1.0 / (2.0 * r)),
                mult4: r.map(|r| 1.0 / (2.0 * r)),
                mult_noise,
                returns_x0: i == n - 1,
            });
        }
        Ok(Self {
            guidance,
            steps,
            denoiser_table,
        })
    }

    pub fn steps(&self) -> &[DpmStep] {
        &self.steps
    }

    pub fn denoiser_table(&self) -> &[f32] {
        &self.denoiser_table
    }

    fn step_at(&self, i: usize) -> Result<&DpmStep> {
        self.steps
            .get(i)
            .ok_or_else(|| Error::msg(format!("step {i} out of range 0..{}", self.steps.len())))
    }

    /// The per-step table: t, √ᾱ (current, next, previous), the snap, c_skip/c_out and the
    /// solver multipliers (omitted on the final x0 step).
    pub fn plan(&self) -> Result<Plan> {
        let n = self.steps.len();
        let mut out = Vec::with_capacity(n);
        let mut draws = Vec::with_capacity(n);
        for (i, s) in self.steps.iter().enumerate() {
            let mut m = serde_json::Map::new();
            m.insert("alpha_sqrt".into(), num(s.alpha as f64));
            m.insert("next_alpha_sqrt".into(), num(s.next_alpha as f64));
            m.insert("prev_alpha_sqrt".into(), opt(s.prev_alpha));
            m.insert("snap_index".into(), s.snap_index.into());
            m.insert("snapped_alpha_sqrt".into(), num(s.snapped_alpha as f64));
            m.insert(
                "snapped_alpha_cumprod".into(),
                num((s.snapped_alpha as f64).powi(2)),
            );
            m.insert("c_skip".into(), num(s.c_skip as f64));
            m.insert("c_out".into(), num(s.c_out as f64));
            m.insert("returns_x0".into(), s.returns_x0.into());
            if !s.returns_x0 {
                m.insert("h".into(), num(s.h as f64));
                m.insert("r".into(), opt(s.r));
                m.insert("mult1".into(), num(s.mult1 as f64));
                m.insert("mult2".into(), num(s.mult2 as f64));
                m.insert("mult3".into(), opt(s.mult3));
                m.insert("mult4".into(), opt(s.mult4));
                m.insert("mult_noise".into(), num(s.mult_noise as f64));
            }
            draws.push(2 * Scheduler::draws(self, i).len());
            out.push(PlanStep {
                timestep: s.timestep,
                alpha_cumprod: (s.alpha as f64).powi(2),
                cfg_scale: self.guidance.scale_at(s.timestep, n)?,
                coefficients: m,
            });
        }
        Ok(Plan {
            sampler: SamplerKind::DpmPp2mSde,
            steps: out,
            draws_per_step: draws,
        })
    }
}

/// Nearest table entry (first on ties, like torch's argmin on CPU), distances in f32.
fn snap(table: &[f32], a: f32) -> (usize, f32) {
    let mut best = (0usize, f32::INFINITY);
    for (j, &v) in table.iter().enumerate() {
        let d = (a - v).abs();
        if d < best.1 {
            best = (j, d);
        }
    }
    (best.0, table[best.0])
}

fn opt(v: Option<f32>) -> serde_json::Value {
    v.map(|x| num(x as f64)).unwrap_or(serde_json::Value::Null)
}

/// Step 0 draws the first-order pair; later steps draw it too (computed and discarded by the
/// release) and then the second-order pair; the last step draws none.
const FIRST_ORDER: [&str; 2] = ["video noise (1st order)", "action noise (1st order)"];
const SECOND_ORDER: [&str; 2] = ["video noise (2nd order)", "action noise (2nd order)"];
const FIRST_STEP_DRAWS: &[[&str; 2]] = &[FIRST_ORDER];
const MULTISTEP_DRAWS: &[[&str; 2]] = &[FIRST_ORDER, SECOND_ORDER];

impl Scheduler for DpmPp2mSde {
    fn kind(&self) -> SamplerKind {
        SamplerKind::DpmPp2mSde
    }

    fn num_steps(&self) -> usize {
        self.steps.len()
    }

    fn timestep(&self, i: usize) -> usize {
        self.steps[i].timestep
    }

    fn guidance(&self) -> Guidance {
        self.guidance
    }

    /// engine.sample: video randn in f32 (not scaled), actions randn_like(bf16 zeros) -> f32.
    fn initial_noise(&self) -> [Quantize; 2] {
        [Quantize::None, Quantize::Bf16]
    }

    fn draws(&self, i: usize) -> &'static [[&'static str; 2]] {
        match self.steps.get(i) {
            Some(s) if s.returns_x0 => &[],
            Some(_) if i == 0 => FIRST_STEP_DRAWS,
            Some(_) => MULTISTEP_DRAWS,
            None => &[],
        }
    }

    fn plan(&self) -> Result<Plan> {
        DpmPp2mSde::plan(self)
    }

    /// x0 per branch (`DiscreteDenoiser_withact` with `VideoScaling`: v·c_out + x·c_skip); the
    /// release guides x0.
    fn guidance_operand(&self, i: usize, v: &Tensor, x: &Tensor) -> Result<Tensor> {
        let s = self.step_at(i)?;
        let k = v.dim(0)? / x.dim(0)?.max(1);
        let xx = if k > 1 {
            Tensor::cat(&vec![x; k], 0)?
        } else {
            x.clone()
        };
        Ok((v.affine(s.c_out as f64, 0.0)? + xx.affine(s.c_skip as f64, 0.0)?)?)
    }

    /// `sampler_step` of the 2M SDE solver on the guided x0 `D`; the last step returns `D`.
    fn step(&self, i: usize, input: StepInput) -> Result<StepOutput> {
        let s = self.step_at(i)?;
        let d = input.output;
        if s.returns_x0 {
            return Ok(StepOutput {
                prev_sample: d.clone(),
                pred_original_sample: d.clone(),
            });
        }
        let (dd, z) = match (input.prev_x0, s.mult3, s.mult4) {
            (Some(old), Some(m3), Some(m4)) => (
                (d.affine(m3 as f64, 0.0)? - old.affine(m4 as f64, 0.0)?)?,
                draw(input.noise, 1, i)?,
            ),
            _ => (d.clone(), draw(input.noise, 0, i)?),
        };
        let x = input.sample;
        let prev = ((x.affine(s.mult1 as f64, 0.0)? - dd.affine(s.mult2 as f64, 0.0)?)?
            + z.affine(s.mult_noise as f64, 0.0)?)?;
        Ok(StepOutput {
            prev_sample: prev,
            pred_original_sample: d.clone(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::DiffusionSection;
    use crate::diffusion::kinds::CfgMode;

    fn sampler(n: usize) -> DpmPp2mSde {
        let s = NoiseSchedule::from_config(&DiffusionSection::default()).unwrap();
        let g = Guidance {
            mode: CfgMode::Dynamic,
            scale: 6.0,
            exp: 5.0,
        };
        DpmPp2mSde::new(&s, 1.0, n, g).unwrap()
    }

    #[test]
    fn release_table_spot_values() {
        // videovla-release.md §3: t=219 snaps to 218 (0.84091425); A[1] = 0.00926799.
        let s = sampler(50);
        let st = s.steps();
        assert_eq!(st[0].timestep, 999);
        assert_eq!(st[49].timestep, 19);
        assert_eq!(st[39].timestep, 219);
        assert_eq!(st[39].snap_index, 218);
        assert!((st[39].snapped_alpha - 0.840_914_25).abs() < 1e-4);
        assert!((st[1].alpha - 0.009_267_99).abs() < 1e-7);
        assert_eq!(st[0].alpha, 0.0);
        assert_eq!(st[0].mult1, 0.0);
        assert!(st[0].h.is_infinite());
        assert_eq!(st[1].mult4, Some(0.0));
        assert!(st[49].returns_x0);
    }

    #[test]
    fn first_step_is_finite() {
        let s = sampler(10);
        let f = s.steps()[0];
        assert!((f.mult2 + f.next_alpha).abs() < 1e-7);
        assert!((f.mult_noise - (1.0 - f.next_alpha * f.next_alpha).sqrt()).abs() < 1e-7);
    }
}
