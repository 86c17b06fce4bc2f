//! Trainable vs frozen DiT parameters behind one `VarBuilder`, so `Transformer::new` builds the
//! model that trains.
//!
//! [`TrainParams`] holds the initial state dict (a checkpoint's tensors, names absent from it
//! initialised from a seed) and the trainable glob patterns. Its [`SimpleBackend`] returns, for
//! a name matching a pattern, the tensor of a `Var` registered in a `VarMap` (created from the
//! state-dict tensor, else from the `get_with_hints` init drawn from the seed); for any other
//! name, a constant tensor. In bf16 mode the backend returns `var.to_dtype(bf16)`: the cast is
//! recorded by candle's autograd, so the f32 master `Var`s receive the gradients.

use super::config::glob_match;
use crate::diffusion::noise::Rng;
use crate::{Error, Result};
use candle_core::{DType, Device, Shape, Tensor, Var};
use candle_nn::var_builder::SimpleBackend;
use candle_nn::{Init, VarBuilder, VarMap};
use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};

/// Fresh-init standard deviation of weights (`load::INIT_STD`, as `validate_and_fill`).
pub use crate::models::transformer::load::INIT_STD;

/// Seeded N(0, 1) values for parameter `name` (independent of creation order).
fn seeded_normal(seed: u64, name: &str, n: usize) -> Vec<f32> {
    let mut r = Rng::new(seed ^ name_hash(name));
    (0..n).map(|_| r.normal() as f32).collect()
}

/// FNV-1a of the name: a stable per-parameter stream.
pub(crate) fn name_hash(name: &str) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in name.bytes() {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// The project's fresh init (`validate_and_fill`'s rule), seeded: biases 0, 1-D norm scales 1,
/// everything else N(0, INIT_STD).
pub fn fresh_tensor(name: &str, shape: &[usize], seed: u64, dev: &Device) -> Result<Tensor> {
    let n: usize = shape.iter().product();
    Ok(if name.ends_with(".bias") {
        Tensor::zeros(shape, DType::F32, dev)?
    } else if shape.len() == 1 && name.contains("norm") {
        Tensor::ones(shape, DType::F32, dev)?
    } else {
        let v: Vec<f32> = seeded_normal(seed, name, n)
            .into_iter()
            .map(|x| x * INIT_STD as f32)
            .collect();
        Tensor::from_vec(v, shape, dev)?
    })
}

/// candle's `Init`, drawn from the seed instead of candle's global RNG (so runs reproduce).
fn init_tensor(init: &Init, name: &str, shape: &Shape, seed: u64, dev: &Device) -> Result<Tensor> {
    let dims = shape.dims();
    let n = shape.elem_count();
    let normal = |mean: f64, std: f64| -> Result<Tensor> {
        let v: Vec<f32> = seeded_normal(seed, name, n)
            .into_iter()
            .map(|x| (mean + std * f64::from(x)) as f32)
            .collect();
        Ok(Tensor::from_vec(v, dims, dev)?)
    };
    let uniform = |lo: f64, up: f64| -> Result<Tensor> {
        let mut r = Rng::new(seed ^ name_hash(name));
        let v: Vec<f32> = (0..n)
            .map(|_| (lo + (up - lo) * r.uniform()) as f32)
            .collect();
        Ok(Tensor::from_vec(v, dims, dev)?)
    };
    match init {
        Init::Const(c) => Ok((Tensor::ones(dims, DType::F32, dev)? * *c)?),
        Init::Randn { mean, stdev } => normal(*mean, *stdev),
        Init::Uniform { lo, up } => uniform(*lo, *up),
        Init::Kaiming {
            dist,
            fan,
            non_linearity,
        } => {
            let std = non_linearity.gain() / (fan.for_shape(shape) as f64).sqrt();
            match dist {
                candle_nn::init::NormalOrUniform::Normal => normal(0.0, std),
                candle_nn::init::NormalOrUniform::Uniform => {
                    let b = 3f64.sqrt() * std;
                    uniform(-b, b)
                }
            }
        }
    }
}

struct Inner {
    /// Initial values by name (checkpoint + fills), f32.
    init: HashMap<String, Tensor>,
    /// Frozen tensors handed out (kept so checkpoints write exactly what the model used).
    frozen: BTreeMap<String, Tensor>,
}

/// The parameter store of one training run.
#[derive(Clone)]
pub struct TrainParams {
    pub varmap: VarMap,
    patterns: Arc<Vec<String>>,
    inner: Arc<Mutex<Inner>>,
    seed: u64,
    /// Dtype the model computes in (the backend casts Vars to it; masters stay f32).
    compute: DType,
}

impl TrainParams {
    /// `init`: the starting state dict (f32); `patterns`: trainable globs.
    pub fn new(
        init: HashMap<String, Tensor>,
        patterns: Vec<String>,
        seed: u64,
        compute: DType,
    ) -> Self {
        Self {
            varmap: VarMap::new(),
            patterns: Arc::new(patterns),
            inner: Arc::new(Mutex::new(Inner {
                init,
                frozen: BTreeMap::new(),
            })),
            seed,
            compute,
        }
    }

    pub fn is_trainable(&self, name: &str) -> bool {
        self.patterns.iter().any(|p| glob_match(p, name))
    }

    /// A `VarBuilder` for `Transformer::new` on `dev`.
    pub fn var_builder(&self, dev: &Device) -> VarBuilder<'static> {
        VarBuilder::from_backend(Box::new(self.clone()), self.compute, dev.clone())
    }

    /// Trainable variables sorted by name (the optimiser's stable order).
    pub fn trainable(&self) -> Vec<(String, Var)> {
        let data = self.varmap.data().lock().expect("varmap lock");
        let mut v: Vec<(String, Var)> = data.iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// Every parameter the model uses (trainable values now + frozen), f32, by name.
    pub fn state_dict(&self) -> Result<HashMap<String, Tensor>> {
        let mut out: HashMap<String, Tensor> = HashMap::new();
        for (k, v) in self.trainable() {
            out.insert(k, v.as_tensor().detach());
        }
        let inner = self.inner.lock().expect("params lock");
        for (k, t) in &inner.frozen {
            out.insert(k.clone(), t.to_dtype(DType::F32)?);
        }
        Ok(out)
    }

    /// (trainable, frozen) parameter counts.
    pub fn counts(&self) -> (usize, usize) {
        let t = self
            .trainable()
            .iter()
            .map(|(_, v)| v.as_tensor().elem_count())
            .sum();
        let inner = self.inner.lock().expect("params lock");
        let f = inner.frozen.values().map(Tensor::elem_count).sum();
        (t, f)
    }

    fn initial(&self, name: &str, shape: &Shape, hint: Init, dev: &Device) -> Result<Tensor> {
        let inner = self.inner.lock().expect("params lock");
        match inner.init.get(name) {
            Some(t) => {
                if t.dims() != shape.dims() {
                    return Err(Error::msg(format!(
                        "parameter `{name}`: the checkpoint holds {:?}, the model needs {:?}",
                        t.dims(),
                        shape.dims()
                    )));
                }
                Ok(t.to_dtype(DType::F32)?.to_device(dev)?)
            }
            None => init_tensor(&hint, name, shape, self.seed, dev),
        }
    }
}

impl SimpleBackend for TrainParams {
    fn get(
        &self,
        s: Shape,
        name: &str,
        h: Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let wrap = |e: Error| candle_core::Error::Msg(e.to_string());
        if self.is_trainable(name) {
            let existing = self
                .varmap
                .data()
                .lock()
                .expect("varmap lock")
                .get(name)
                .cloned();
            let var = match existing {
                Some(v) => v,
                None => {
                    let t = self.initial(name, &s, h, dev).map_err(wrap)?;
                    let v = Var::from_tensor(&t)?;
                    self.varmap
                        .data()
                        .lock()
                        .expect("varmap lock")
                        .insert(name.to_string(), v.clone());
                    v
                }
            };
            if var.dims() != s.dims() {
                candle_core::bail!(
                    "parameter `{name}`: registered as {:?}, requested {:?}",
                    var.dims(),
                    s.dims()
                );
            }
            let t = var.as_tensor();
            return if t.dtype() == dtype {
                Ok(t.clone())
            } else {
                t.to_dtype(dtype)
            };
        }
        let existing = self
            .inner
            .lock()
            .expect("params lock")
            .frozen
            .get(name)
            .cloned();
        let t = match existing {
            Some(t) => t,
            None => {
                let t = self.initial(name, &s, h, dev).map_err(wrap)?;
                self.inner
                    .lock()
                    .expect("params lock")
                    .frozen
                    .insert(name.to_string(), t.clone());
                t
            }
        };
        t.to_dtype(dtype)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        if let Some(v) = self.varmap.data().lock().expect("varmap lock").get(name) {
            return v.as_tensor().to_dtype(dtype);
        }
        let inner = self.inner.lock().expect("params lock");
        match inner.frozen.get(name).or_else(|| inner.init.get(name)) {
            Some(t) => t.to_device(dev)?.to_dtype(dtype),
            None => candle_core::bail!("parameter `{name}` is not in the training state dict"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.varmap
            .data()
            .lock()
            .expect("varmap lock")
            .contains_key(name)
            || self
                .inner
                .lock()
                .expect("params lock")
                .init
                .contains_key(name)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::models::transformer::{Transformer, TransformerConfig};

    fn cfg() -> TransformerConfig {
        crate::config::Config::load("tiny", &[]).unwrap().model
    }

    #[test]
    fn trainable_patterns_split_vars_and_constants() {
        let c = cfg();
        let p = TrainParams::new(
            HashMap::new(),
            vec!["action*".into(), "*.norm1.*".into()],
            1,
            DType::F32,
        );
        let _m = Transformer::new(&c, p.var_builder(&Device::Cpu)).unwrap();
        let names: Vec<String> = p.trainable().into_iter().map(|(n, _)| n).collect();
        assert!(names
            .iter()
            .all(|n| n.starts_with("action") || n.contains(".norm1.")));
        assert!(names.contains(&"action_proj.weight".to_string()));
        let sd = p.state_dict().unwrap();
        let want = crate::models::transformer::expected_shapes(&c);
        for (k, s) in &want {
            assert_eq!(sd[k].dims(), s.as_slice(), "{k}");
        }
        let (t, f) = p.counts();
        assert!(t > 0 && f > 0);
    }

    #[test]
    fn initial_tensors_are_used_and_init_is_seeded() {
        let c = cfg();
        let shapes = crate::models::transformer::expected_shapes(&c);
        let mut init = HashMap::new();
        for (k, s) in &shapes {
            init.insert(k.clone(), fresh_tensor(k, s, 3, &Device::Cpu).unwrap());
        }
        let w = init["action_proj.weight"].clone();
        let p = TrainParams::new(init, vec!["*".into()], 0, DType::F32);
        let _m = Transformer::new(&c, p.var_builder(&Device::Cpu)).unwrap();
        let sd = p.state_dict().unwrap();
        let d = crate::test_util::max_abs_diff(&sd["action_proj.weight"], &w);
        assert_eq!(d, 0.0);
        let a = fresh_tensor("x.weight", &[4, 4], 9, &Device::Cpu).unwrap();
        let b = fresh_tensor("x.weight", &[4, 4], 9, &Device::Cpu).unwrap();
        let diff = (a - b).unwrap().abs().unwrap().sum_all().unwrap();
        assert_eq!(diff.to_scalar::<f32>().unwrap(), 0.0);
        assert_eq!(
            fresh_tensor("n.norm.weight", &[3], 0, &Device::Cpu)
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            vec![1.0; 3]
        );
    }
}
