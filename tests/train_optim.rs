//! AdamW and gradient clipping against `torch.optim.AdamW` (foreach=False) and
//! `torch.nn.utils.clip_grad_norm_` (fixture group `optim`, `scripts/fixtures/optim.py`).

use candle_core::{Device, Tensor, Var};
use std::collections::HashMap;
use videovla::train::optim::{clip_grad_norm, AdamW, AdamWParams};

fn load(name: &str) -> HashMap<String, Tensor> {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures/optim")
        .join(name);
    candle_core::safetensors::load(p, &Device::Cpu).unwrap()
}

fn manifest() -> serde_json::Value {
    let p =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/optim/manifest.json");
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn max_rel(a: &Tensor, b: &Tensor) -> f32 {
    let d = (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap();
    let s = b.abs().unwrap().flatten_all().unwrap().max(0).unwrap();
    d.to_scalar::<f32>().unwrap() / s.to_scalar::<f32>().unwrap().max(1e-12)
}

#[test]
fn adamw_matches_torch_over_five_steps() {
    let t = load("adamw.safetensors");
    let m = &manifest()["adamw"];
    let betas: Vec<f64> = m["betas"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect();
    let lrs: Vec<f64> = t["lrs"].to_vec1::<f64>().unwrap();
    let names = ["p0", "p1"];
    let vars: Vec<(String, Var)> = names
        .iter()
        .map(|n| {
            (
                n.to_string(),
                Var::from_tensor(&t[&format!("init_{n}")]).unwrap(),
            )
        })
        .collect();
    let mut opt = AdamW::new(
        vars.clone(),
        AdamWParams {
            beta1: betas[0],
            beta2: betas[1],
            eps: m["eps"].as_f64().unwrap(),
            weight_decay: m["weight_decay"].as_f64().unwrap(),
        },
    )
    .unwrap();
    let steps = m["steps"].as_u64().unwrap() as usize;
    let mut worst = 0f32;
    for (k, &lr) in lrs.iter().enumerate().take(steps) {
        let grads: Vec<Tensor> = names
            .iter()
            .map(|n| t[&format!("g{k}_{n}")].clone())
            .collect();
        opt.step(&grads, lr).unwrap();
        for (n, (_, v)) in names.iter().zip(&vars) {
            let r = max_rel(v.as_tensor(), &t[&format!("after{k}_{n}")]);
            worst = worst.max(r);
            assert!(r < 1e-6, "step {k} {n}: max rel diff {r}");
        }
    }
    let st = opt.state_tensors().unwrap();
    for n in names {
        assert!(max_rel(&st[&format!("m.{n}")], &t[&format!("exp_avg_{n}")]) < 1e-6);
        assert!(max_rel(&st[&format!("v.{n}")], &t[&format!("exp_avg_sq_{n}")]) < 1e-6);
    }
    eprintln!("AdamW vs torch: worst max-rel diff over {steps} steps {worst:.2e}");
}

#[test]
fn clip_grad_norm_matches_torch() {
    let t = load("clip.safetensors");
    let m = &manifest()["clip"];
    for tag in ["small", "large"] {
        let max_norm = m[tag].as_f64().unwrap();
        let mut g = vec![
            t[&format!("{tag}_before_p0")].clone(),
            t[&format!("{tag}_before_p1")].clone(),
        ];
        let n = clip_grad_norm(&mut g, max_norm).unwrap();
        let want = t[&format!("{tag}_total_norm")].to_vec1::<f64>().unwrap()[0];
        assert!(
            (n - want).abs() / want < 1e-6,
            "{tag}: norm {n} vs torch {want}"
        );
        for (i, p) in ["p0", "p1"].iter().enumerate() {
            let r = max_rel(&g[i], &t[&format!("{tag}_after_{p}")]);
            assert!(r < 1e-6, "{tag} {p}: {r}");
        }
    }
}
