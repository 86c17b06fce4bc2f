//! The closed sets of names the `diffusion` config section and the sampling flags accept. Each
//! name is spelled once, in its serde attribute: config files, `--set`, CLI flags (`FromStr`)
//! and printed output (`Display`) all go through serde, and an unknown name is refused with a
//! message listing the valid ones.

use crate::{Error, Result};
use serde::{Deserialize, Serialize};
use std::fmt;

/// The samplers `diffusion.sampler` / `--sampler` name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SamplerKind {
    /// diffusers `CogVideoXDDIMScheduler` driven like `CogVideoXPipeline`.
    Ddim,
    /// The released `VPSDEDPMPP2MSampler_withact`.
    #[serde(rename = "dpmpp2m-sde")]
    DpmPp2mSde,
}

/// The classifier-free guidance schedules `diffusion.cfg` / `--cfg` name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CfgMode {
    /// `1 + s·(1 − cos(π·((N − t)/N)^exp))/2` — the release's `DynamicCFG` and diffusers'
    /// `use_dynamic_cfg`, both fed the DDPM timestep t where a step index was meant (quirk kept).
    Dynamic,
    Constant,
    /// One conditional model call per step (half the cost).
    None,
}

/// How betas are spaced between `beta_start` and `beta_end` (`diffusion.beta_schedule`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum BetaSchedule {
    /// `linspace(√start, √end, n, float64)²` (CogVideoX, the release's `make_beta_schedule("linear")`).
    ScaledLinear,
    /// `linspace(start, end, n, float32)` (diffusers `linear`).
    Linear,
}

/// What the network predicts (`diffusion.prediction_type`, diffusers' names). Only
/// `v_prediction` is supported: VideoVLA and CogVideoX-5B are v-prediction models; the others
/// are named so that a diffusers config reads and is refused with that reason.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PredictionType {
    VPrediction,
    Epsilon,
    Sample,
}

/// Parses `s` through the type's serde names; serde's message lists the valid ones.
fn parse_name<'de, T: Deserialize<'de>>(s: &'de str, what: &str) -> Result<T> {
    T::deserialize(serde::de::value::StrDeserializer::<serde::de::value::Error>::new(s))
        .map_err(|e| Error::msg(format!("{what} `{s}`: {e}")))
}

/// Writes the serde name of a unit variant.
fn write_name<T: Serialize>(v: &T, f: &mut fmt::Formatter<'_>) -> fmt::Result {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(s)) => f.write_str(&s),
        _ => Err(fmt::Error),
    }
}

macro_rules! serde_names {
    ($($t:ty => $what:literal),+ $(,)?) => {$(
        impl std::str::FromStr for $t {
            type Err = Error;
            fn from_str(s: &str) -> Result<Self> {
                parse_name(s, $what)
            }
        }

        impl fmt::Display for $t {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                write_name(self, f)
            }
        }
    )+};
}

serde_names!(
    SamplerKind => "sampler",
    CfgMode => "CFG mode",
    BetaSchedule => "beta schedule",
    PredictionType => "prediction type",
);

#[cfg(test)]
mod tests {
    use super::*;

    /// The spellings config files, checkpoints and scripts already use.
    #[test]
    fn names_are_the_established_spellings() {
        let names = [
            (SamplerKind::Ddim.to_string(), "ddim"),
            (SamplerKind::DpmPp2mSde.to_string(), "dpmpp2m-sde"),
            (CfgMode::Dynamic.to_string(), "dynamic"),
            (CfgMode::Constant.to_string(), "constant"),
            (CfgMode::None.to_string(), "none"),
            (BetaSchedule::ScaledLinear.to_string(), "scaled_linear"),
            (BetaSchedule::Linear.to_string(), "linear"),
            (PredictionType::VPrediction.to_string(), "v_prediction"),
            (PredictionType::Epsilon.to_string(), "epsilon"),
        ];
        for (got, want) in names {
            assert_eq!(got, want);
        }
        assert_eq!(
            "dpmpp2m-sde".parse::<SamplerKind>().unwrap(),
            SamplerKind::DpmPp2mSde
        );
        assert_eq!("none".parse::<CfgMode>().unwrap(), CfgMode::None);
        assert_eq!(
            "scaled_linear".parse::<BetaSchedule>().unwrap(),
            BetaSchedule::ScaledLinear
        );
        assert_eq!(
            serde_json::to_string(&SamplerKind::DpmPp2mSde).unwrap(),
            "\"dpmpp2m-sde\""
        );
    }

    #[test]
    fn unknown_names_list_the_valid_ones() {
        let e = "euler".parse::<SamplerKind>().unwrap_err().to_string();
        assert!(
            e.contains("euler") && e.contains("`ddim`") && e.contains("`dpmpp2m-sde`"),
            "{e}"
        );
        let e = "sometimes".parse::<CfgMode>().unwrap_err().to_string();
        for n in ["sometimes", "`dynamic`", "`constant`", "`none`"] {
            assert!(e.contains(n), "{e}");
        }
        let e = "Ddim".parse::<SamplerKind>().unwrap_err().to_string();
        assert!(e.contains("`ddim`"), "names are case-sensitive: {e}");
        let e = serde_json::from_str::<BetaSchedule>("\"cosine\"")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`scaled_linear`") && e.contains("`linear`"),
            "{e}"
        );
    }
}
