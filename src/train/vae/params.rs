//! The VAE's parameters while it trains: a state dict keyed by the diffusers names (the
//! `vb.pp(..)` chain of `AutoencoderKLCogVideoX::new`), whose trainable entries are `Var`s.
//! [`VaeParams::model`] builds the inference model over the current values, so the same code
//! infers and trains; it is rebuilt after every update (the layers derive tensors from their
//! weights at construction).

use super::config::TrainPart;
use crate::models::vae::{AutoencoderKLCogVideoX, VaeConfig};
use crate::train::params::name_hash;
use crate::util::rng::Rng;
use crate::{Error, Result};
use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Every parameter name and shape of `cfg` (from building the model over a `VarMap`).
pub fn expected_shapes(cfg: &VaeConfig) -> Result<BTreeMap<String, Vec<usize>>> {
    let vm = candle_nn::VarMap::new();
    AutoencoderKLCogVideoX::new(cfg, VarBuilder::from_varmap(&vm, DType::F32, &Device::Cpu))?;
    let data = vm.data().lock().expect("varmap lock");
    Ok(data
        .iter()
        .map(|(k, v)| (k.clone(), v.dims().to_vec()))
        .collect())
}

/// PyTorch's default init of a fresh `AutoencoderKLCogVideoX`, seeded per name: conv weights
/// and biases U(-1/√fan_in, 1/√fan_in) (`nn.Conv3d.reset_parameters`, kaiming_uniform with
/// a = √5), GroupNorm weights 1 and biases 0.
pub fn scratch_state(cfg: &VaeConfig, seed: u64) -> Result<HashMap<String, Tensor>> {
    let shapes = expected_shapes(cfg)?;
    let mut out = HashMap::new();
    for (name, shape) in &shapes {
        let n: usize = shape.iter().product();
        let t = if shape.len() == 1 && name.contains("norm") {
            if name.ends_with(".weight") {
                Tensor::ones(n, DType::F32, &Device::Cpu)?
            } else {
                Tensor::zeros(n, DType::F32, &Device::Cpu)?
            }
        } else {
            let weight = name.strip_suffix(".bias").map(|p| format!("{p}.weight"));
            let wshape = match &weight {
                Some(w) => shapes
                    .get(w)
                    .ok_or_else(|| Error::msg(format!("VAE init: `{name}` has no weight `{w}`")))?,
                None => shape,
            };
            let fan_in: usize = wshape[1..].iter().product();
            let bound = 1.0 / (fan_in.max(1) as f64).sqrt();
            let mut r = Rng::new(seed ^ name_hash(name));
            let v: Vec<f32> = (0..n)
                .map(|_| ((2.0 * r.uniform() - 1.0) * bound) as f32)
                .collect();
            Tensor::from_vec(v, shape.as_slice(), &Device::Cpu)?
        };
        out.insert(name.clone(), t);
    }
    Ok(out)
}

/// The f32 tensors of a diffusers `vae/` directory (or a step's `vae/` when resuming), checked
/// against the names and shapes `cfg` needs.
pub fn load_state(dir: &Path, cfg: &VaeConfig) -> Result<HashMap<String, Tensor>> {
    let want = expected_shapes(cfg)?;
    let mut out = HashMap::new();
    for f in crate::checkpoint::weight_files(dir)? {
        for (k, t) in candle_core::safetensors::load(&f, &Device::Cpu)? {
            if want.contains_key(&k) {
                out.insert(k, t.to_dtype(DType::F32)?);
            }
        }
    }
    for (k, s) in &want {
        match out.get(k) {
            None => return Err(Error::checkpoint(dir, format!("missing VAE weight `{k}`"))),
            Some(t) if t.dims() != s.as_slice() => {
                return Err(Error::checkpoint(
                    dir,
                    format!("VAE weight `{k}` is {:?}, the config needs {s:?}", t.dims()),
                ))
            }
            Some(_) => {}
        }
    }
    Ok(out)
}

/// Whether parameter `name` trains under `part`.
pub fn is_trainable(part: TrainPart, name: &str) -> bool {
    match part {
        TrainPart::Full => true,
        TrainPart::Decoder => name.starts_with("decoder.") || name.starts_with("post_quant_conv."),
    }
}

/// Trainable `Var`s and frozen tensors of one VAE, on the training device.
pub struct VaeParams {
    pub cfg: VaeConfig,
    vars: Vec<(String, Var)>,
    frozen: HashMap<String, Tensor>,
}

impl VaeParams {
    pub fn new(
        cfg: &VaeConfig,
        state: HashMap<String, Tensor>,
        part: TrainPart,
        dev: &Device,
    ) -> Result<Self> {
        let mut names: Vec<String> = state.keys().cloned().collect();
        names.sort();
        let mut vars = Vec::new();
        let mut frozen = HashMap::new();
        for n in names {
            let t = state[&n].to_device(dev)?;
            if is_trainable(part, &n) {
                vars.push((n, Var::from_tensor(&t)?));
            } else {
                frozen.insert(n, t);
            }
        }
        Ok(Self {
            cfg: cfg.clone(),
            vars,
            frozen,
        })
    }

    /// The trainable variables, sorted by name (the optimiser's order).
    pub fn trainable(&self) -> Vec<(String, Var)> {
        self.vars.clone()
    }

    /// (trainable, frozen) element counts.
    pub fn counts(&self) -> (usize, usize) {
        let t = self.vars.iter().map(|(_, v)| v.elem_count()).sum();
        let f = self.frozen.values().map(|t| t.elem_count()).sum();
        (t, f)
    }

    /// The model over the current values: trainable weights are the `Var`s themselves (so the
    /// loss differentiates to them), frozen ones constants.
    pub fn model(&self) -> Result<AutoencoderKLCogVideoX> {
        let mut ts = self.frozen.clone();
        for (n, v) in &self.vars {
            ts.insert(n.clone(), v.as_tensor().clone());
        }
        let dev = match self.vars.first() {
            Some((_, v)) => v.device().clone(),
            None => Device::Cpu,
        };
        AutoencoderKLCogVideoX::new(&self.cfg, VarBuilder::from_tensors(ts, DType::F32, &dev))
    }

    /// An inference copy (detached weights: the fused CPU kernels apply), for validation.
    pub fn frozen_model(&self) -> Result<AutoencoderKLCogVideoX> {
        let sd = self.state_dict()?;
        let dev = match self.vars.first() {
            Some((_, v)) => v.device().clone(),
            None => Device::Cpu,
        };
        AutoencoderKLCogVideoX::new(&self.cfg, VarBuilder::from_tensors(sd, DType::F32, &dev))
    }

    /// Every parameter as a detached copy, keyed by its diffusers name.
    pub fn state_dict(&self) -> Result<HashMap<String, Tensor>> {
        let mut out = HashMap::new();
        for (n, t) in &self.frozen {
            out.insert(n.clone(), t.clone());
        }
        for (n, v) in &self.vars {
            out.insert(n.clone(), v.as_tensor().detach().copy()?);
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tiny() -> VaeConfig {
        serde_json::from_str(
            r#"{"block_out_channels":[8,8],"norm_num_groups":4,"latent_channels":4,"layers_per_block":1,"down_block_types":["CogVideoXDownBlock3D","CogVideoXDownBlock3D"],"up_block_types":["CogVideoXUpBlock3D","CogVideoXUpBlock3D"]}"#,
        )
        .unwrap()
    }

    #[test]
    fn scratch_init_is_seeded_and_torch_scaled() {
        let cfg = tiny();
        let a = scratch_state(&cfg, 1).unwrap();
        let b = scratch_state(&cfg, 1).unwrap();
        let c = scratch_state(&cfg, 2).unwrap();
        let w = "encoder.conv_in.conv.weight";
        let get = |m: &HashMap<String, Tensor>| m[w].flatten_all().unwrap().to_vec1::<f32>();
        assert_eq!(get(&a).unwrap(), get(&b).unwrap());
        assert_ne!(get(&a).unwrap(), get(&c).unwrap());
        // conv_in: fan_in = 3 * 27 = 81, bound 1/9.
        let m = get(&a).unwrap().iter().fold(0f32, |m, x| m.max(x.abs()));
        assert!(m <= 1.0 / 9.0 && m > 0.1, "{m}");
        let g = a["encoder.down_blocks.0.resnets.0.norm1.weight"]
            .to_vec1::<f32>()
            .unwrap();
        assert!(g.iter().all(|&x| x == 1.0));
    }

    #[test]
    fn decoder_part_freezes_the_encoder() {
        let cfg = tiny();
        let p = VaeParams::new(
            &cfg,
            scratch_state(&cfg, 0).unwrap(),
            TrainPart::Decoder,
            &Device::Cpu,
        )
        .unwrap();
        assert!(p.trainable().iter().all(|(n, _)| n.starts_with("decoder.")));
        let (t, f) = p.counts();
        assert!(t > 0 && f > 0);
        p.model().unwrap();
    }
}
