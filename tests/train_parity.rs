//! Gradient parity of one training step, as llm.c checks its training step: the tiny
//! DiT built through a candle `VarMap` from the released engine's weights, the loss of
//! `TrainingObjective` with the recorded noise (text keep-mask, timesteps, video and action noise
//! injected through `NoiseSource::injected`), `backward()`, and every parameter's gradient
//! compared with `loss.backward()` of the released `SATVideoDiffusionEngine_withact` /
//! `VideoDiffusionLoss_withact` (fixture group `train_step`, `scripts/fixtures/train_step.py`).
//! Also: one AdamW step against `torch.optim.AdamW`, LoRA adapter gradients against a
//! PEFT-style LoRA on the released linears, and `videovla merge-lora` end to end.

mod common;

use candle_core::{DType, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use common::{fixture, load_tensors, manifest, rel_l2};
use std::collections::HashMap;
use videovla::config::DiffusionSection;
use videovla::diffusion::{NoiseSource, Prediction, TrainingObjective};
use videovla::models::transformer::keymap::sat_to_videovla;
use videovla::models::transformer::load::config_from_sat;
use videovla::models::transformer::{
    expected_shapes, DitInputs, LoraConfig, Transformer, TransformerConfig,
};

/// The parity bar for loss and gradients.
const TOL: f64 = 1e-4;

fn get<'a>(t: &'a HashMap<String, Tensor>, k: &str) -> &'a Tensor {
    t.get(k)
        .unwrap_or_else(|| panic!("fixture tensor `{k}` missing"))
}

/// Tensors under `prefix` (stripped), SAT names mapped to ours, in f32.
fn mapped(t: &HashMap<String, Tensor>, prefix: &str) -> HashMap<String, Tensor> {
    let sat: Vec<(String, Tensor)> = t
        .iter()
        .filter_map(|(k, v)| {
            k.strip_prefix(prefix)
                .map(|k| (k.to_string(), v.to_dtype(DType::F32).unwrap()))
        })
        .collect();
    let m = sat_to_videovla(sat).unwrap();
    assert!(m.unknown.is_empty(), "unmapped SAT keys: {:?}", m.unknown);
    m.tensors
}

fn config(weights: &HashMap<String, Tensor>) -> TransformerConfig {
    let net = &manifest("train_step")["net"];
    let params = serde_json::json!({
        "num_frames": net["num_frames"],
        "latent_height": net["latent_hw"][0],
        "latent_width": net["latent_hw"][1],
        "modules": {"pos_embed_config": {"params": {"text_length": net["text_length"]}}},
    });
    config_from_sat(Some(&params), weights).unwrap()
}

/// A VarMap holding exactly `tensors` (as vars) and the model built on it.
fn build(cfg: &TransformerConfig, tensors: &HashMap<String, Tensor>) -> (Transformer, VarMap) {
    let vm = VarMap::new();
    {
        let mut data = vm.data().lock().unwrap();
        for (k, t) in tensors {
            data.insert(k.clone(), Var::from_tensor(t).unwrap());
        }
    }
    let model = Transformer::new(
        cfg,
        VarBuilder::from_varmap(&vm, DType::F32, &common::device()),
    )
    .unwrap();
    // Transformer::new read every var and created none.
    let mut names: Vec<String> = vm.data().lock().unwrap().keys().cloned().collect();
    let want: Vec<String> = expected_shapes(cfg).into_keys().collect();
    names.sort();
    assert_eq!(names, want, "VarMap names != expected_shapes");
    (model, vm)
}

struct Step {
    loss: f64,
    video_loss: f64,
    action_loss: f64,
    grads: candle_core::backprop::GradStore,
}

/// Text dropout, noise, one forward, the loss and backward, from the recorded draws.
fn train_step(model: &Transformer, s: &HashMap<String, Tensor>) -> Step {
    let obj = TrainingObjective::from_config(&DiffusionSection::default()).unwrap();
    let mut n = NoiseSource::injected([get(s, "noise.text_keep").clone()]);
    let text = obj.drop_text(get(s, "inputs.text"), &mut n).unwrap();
    let x0 = get(s, "inputs.x0");
    let actions = get(s, "inputs.actions");
    let mut n = NoiseSource::injected([
        get(s, "noise.idx").clone(),
        get(s, "noise.video").clone(),
        get(s, "noise.actions").clone(),
    ]);
    let nb = obj.noise(x0, actions, &mut n).unwrap();
    assert_eq!(n.remaining(), 0);
    let t: Vec<f32> = nb.video_timesteps.iter().map(|&t| t as f32).collect();
    let t = Tensor::new(t.as_slice(), &common::device()).unwrap();
    let mut inp = DitInputs::new(&nb.video, &text, &t);
    inp.image_latents = Some(get(s, "inputs.concat"));
    inp.actions = Some(&nb.actions);
    inp.robot_ids = Some(get(s, "inputs.robot_ids"));
    let out = model.forward(&inp).unwrap();
    let pred = Prediction {
        video: out.video,
        actions: out.action.unwrap(),
    };
    let l = obj.loss(&nb, &pred, x0, actions).unwrap();
    let scalar = |t: &Tensor| -> f64 {
        t.to_dtype(DType::F64)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()[0]
    };
    Step {
        loss: scalar(&l.total),
        video_loss: scalar(&l.video.mean(0).unwrap()),
        action_loss: scalar(&l.action.mean(0).unwrap()),
        grads: l.total.backward().unwrap(),
    }
}

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-30)
}

fn scalar(t: &Tensor) -> f64 {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f64>()
        .unwrap()[0]
}

/// Compares our gradient of every var in `names` with the reference; returns the worst.
fn check_grads(
    vm: &VarMap,
    grads: &candle_core::backprop::GradStore,
    want: &HashMap<String, Tensor>,
    names: &[String],
) -> (String, f64) {
    let data = vm.data().lock().unwrap();
    let mut worst = (String::new(), 0.0f64);
    let mut bad = Vec::new();
    for name in names {
        let w = want
            .get(name)
            .unwrap_or_else(|| panic!("reference has no gradient for `{name}`"));
        let g = grads
            .get(data[name].as_tensor())
            .unwrap_or_else(|| panic!("no gradient for `{name}`"));
        let r = rel_l2(g, w);
        if r > worst.1 {
            worst = (name.clone(), r);
        }
        if r > TOL {
            bad.push(format!("{name}: {r:e}"));
        }
    }
    assert!(bad.is_empty(), "gradients off: {}", bad.join(", "));
    worst
}

#[test]
fn training_step_loss_and_every_gradient_match_release() {
    let w = load_tensors(&fixture("train_step/weights.safetensors"));
    let s = load_tensors(&fixture("train_step/step.safetensors"));
    let weights = mapped(&w, "");
    let cfg = config(&weights);
    let (model, vm) = build(&cfg, &weights);
    let st = train_step(&model, &s);
    let want = |k| scalar(get(&s, k));
    let (rl, rv, ra) = (
        rel(st.loss, want("outputs.loss")),
        rel(st.video_loss, want("outputs.video_loss")),
        rel(st.action_loss, want("outputs.action_loss")),
    );
    let ref_grads = mapped(&s, "grad.");
    let names: Vec<String> = expected_shapes(&cfg).into_keys().collect();
    // Every parameter we train has a reference gradient, and vice versa.
    let mut ref_names: Vec<String> = ref_grads.keys().cloned().collect();
    ref_names.sort();
    assert_eq!(ref_names, names);
    let (worst, wr) = check_grads(&vm, &st.grads, &ref_grads, &names);
    eprintln!(
        "train step: loss {} vs {} (rel {rl:e}; video {rv:e}, action {ra:e}); {} gradients, worst rel-L2 {wr:e} ({worst})",
        st.loss,
        want("outputs.loss"),
        names.len()
    );
    assert!(
        rl <= TOL && rv <= TOL && ra <= TOL,
        "loss rel {rl:e} {rv:e} {ra:e}"
    );
}

/// torch.optim.AdamW's first step from the reference gradients (the optimiser alone: our own
/// gradients differ at ~1e-6, which a first Adam step, ≈ lr·g/|g|, amplifies where |g| ≈ eps).
#[test]
fn adamw_step_matches_torch() {
    let w = load_tensors(&fixture("train_step/weights.safetensors"));
    let s = load_tensors(&fixture("train_step/step.safetensors"));
    let a = &manifest("train_step")["adamw"];
    let weights = mapped(&w, "");
    let ref_grads = mapped(&s, "grad.");
    let mut names: Vec<&String> = weights.keys().collect();
    names.sort();
    let vars: Vec<(String, Var)> = names
        .iter()
        .map(|n| ((*n).clone(), Var::from_tensor(&weights[*n]).unwrap()))
        .collect();
    let grads: Vec<Tensor> = names.iter().map(|n| ref_grads[*n].clone()).collect();
    let mut opt = videovla::train::optim::AdamW::new(
        vars,
        videovla::train::optim::AdamWParams {
            beta1: a["betas"][0].as_f64().unwrap(),
            beta2: a["betas"][1].as_f64().unwrap(),
            eps: a["eps"].as_f64().unwrap(),
            weight_decay: a["weight_decay"].as_f64().unwrap(),
        },
    )
    .unwrap();
    opt.step(&grads, a["lr"].as_f64().unwrap()).unwrap();
    let after = mapped(&s, "adamw.");
    // Compare the updates (p' − p), not the parameters, so the check is not diluted by |p|.
    let mut worst = (String::new(), 0.0f64);
    for (name, var) in opt.vars() {
        let ours = (var.as_tensor() - &weights[name]).unwrap();
        let theirs = (&after[name] - &weights[name]).unwrap();
        let r = rel_l2(&ours, &theirs);
        if r > worst.1 {
            worst = (name.clone(), r);
        }
    }
    eprintln!(
        "AdamW step: worst update rel-L2 {:e} ({}) over {} parameters",
        worst.1,
        worst.0,
        opt.vars().len()
    );
    assert!(worst.1 <= TOL, "{worst:?}");
}

fn lora_config(m: &serde_json::Value) -> LoraConfig {
    let l = &m["lora"];
    LoraConfig {
        rank: l["rank"].as_u64().unwrap() as usize,
        alpha: l["alpha"].as_f64().unwrap(),
        targets: l["targets"]
            .as_array()
            .unwrap()
            .iter()
            .map(|t| t.as_str().unwrap().to_string())
            .collect(),
        dropout: 0.0,
    }
}

#[test]
fn lora_step_loss_and_adapter_gradients_match_torch() {
    let w = load_tensors(&fixture("train_step/weights.safetensors"));
    let s = load_tensors(&fixture("train_step/step.safetensors"));
    let l = load_tensors(&fixture("train_step/lora.safetensors"));
    let mut weights = mapped(&w, "");
    let mut cfg = config(&weights);
    cfg.lora = Some(lora_config(&manifest("train_step")));
    let mut names = Vec::new();
    for (k, t) in &l {
        if let Some(n) = k.strip_prefix("lora.") {
            weights.insert(n.to_string(), t.clone());
            names.push(n.to_string());
        }
    }
    names.sort();
    let (model, vm) = build(&cfg, &weights);
    let st = train_step(&model, &s);
    let want_loss = scalar(get(&l, "outputs.loss"));
    let rl = rel(st.loss, want_loss);
    let ref_grads: HashMap<String, Tensor> = l
        .iter()
        .filter_map(|(k, v)| k.strip_prefix("grad.").map(|k| (k.to_string(), v.clone())))
        .collect();
    assert_eq!(ref_grads.len(), names.len());
    let (worst, wr) = check_grads(&vm, &st.grads, &ref_grads, &names);
    eprintln!(
        "LoRA step: loss {} vs {want_loss} (rel {rl:e}); {} adapter gradients, worst rel-L2 {wr:e} ({worst})",
        st.loss,
        names.len()
    );
    assert!(rl <= TOL, "LoRA loss rel {rl:e}");
    // The adapters change the loss (B != 0): the plain model's loss is different.
    let base = scalar(get(&s, "outputs.loss"));
    assert!(rel(st.loss, base) > 1e-4);
}

#[test]
fn merge_lora_cli_output_equals_lora_model() {
    let w = load_tensors(&fixture("train_step/weights.safetensors"));
    let s = load_tensors(&fixture("train_step/step.safetensors"));
    let l = load_tensors(&fixture("train_step/lora.safetensors"));
    let mut weights = mapped(&w, "");
    let base_cfg = config(&weights);
    let mut cfg = base_cfg.clone();
    cfg.lora = Some(lora_config(&manifest("train_step")));
    for (k, t) in &l {
        if let Some(n) = k.strip_prefix("lora.") {
            weights.insert(n.to_string(), t.clone());
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("step-1");
    videovla::models::transformer::load::save(&src, &cfg, &weights).unwrap();
    let out = dir.path().join("merged");
    let o = common::videovla(&[
        "-q",
        "merge-lora",
        "--checkpoint",
        src.to_str().unwrap(),
        "-o",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let merged = videovla::models::transformer::load(
        &out,
        &Default::default(),
        DType::F32,
        &common::device(),
    )
    .unwrap();
    assert!(merged.config().lora.is_none());
    let lora = videovla::models::transformer::load(
        &src,
        &Default::default(),
        DType::F32,
        &common::device(),
    )
    .unwrap();
    let st_m = train_step(&merged, &s);
    let st_l = train_step(&lora, &s);
    let r = rel(st_m.loss, st_l.loss);
    eprintln!(
        "merge-lora: loss merged {} vs LoRA {} (rel {r:e})",
        st_m.loss, st_l.loss
    );
    assert!(r <= 1e-6);
    assert!(rel(st_m.loss, scalar(get(&s, "outputs.loss"))) > 1e-4);
}
