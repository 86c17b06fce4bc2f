//! Diffusion parity: the schedule and DDIM against diffusers' `CogVideoXDDIMScheduler`
//! (fixture group `scheduler`), the dpmpp2m-sde sampler and the training loss against the
//! released VideoVLA code (group `sampler_release`). Model outputs recorded from the real
//! networks are replayed, so the samplers are checked without the DiT.

mod common;

use candle_core::{DType, Tensor};
use common::{fixture, load_tensors, manifest, max_abs, rel_l2};
use std::collections::HashMap;
use videovla::config::DiffusionSection;
use videovla::diffusion::{
    CfgMode, Ddim, Denoiser, DpmPp2mSde, Guidance, ModelInput, NoiseSchedule, NoiseSource,
    Prediction, SampleShape, Sampler, TrainingObjective,
};

fn tensors(group: &str, name: &str) -> HashMap<String, Tensor> {
    load_tensors(&fixture(group).join(name))
}

fn get<'a>(t: &'a HashMap<String, Tensor>, k: &str) -> &'a Tensor {
    t.get(k)
        .unwrap_or_else(|| panic!("fixture tensor `{k}` missing"))
}

fn vec_f64(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn five_b() -> NoiseSchedule {
    NoiseSchedule::from_config(&DiffusionSection::default()).unwrap()
}

fn dynamic() -> Guidance {
    Guidance {
        mode: CfgMode::Dynamic,
        scale: 6.0,
        exp: 5.0,
    }
}

/// Replays recorded v-predictions step by step and checks the sampler fed the recorded inputs.
struct Replay {
    v: Vec<Tensor>,
    av: Vec<Tensor>,
    /// Expected (video, actions) inputs per call, if recorded.
    inputs: Vec<Option<(Tensor, Tensor)>>,
    timesteps: Vec<usize>,
    i: usize,
    max_input_rel: f64,
}

impl Denoiser for Replay {
    fn predict_v(&mut self, inp: &ModelInput) -> videovla::Result<Prediction> {
        let i = self.i;
        assert!(
            i < self.v.len(),
            "more model calls than recorded ({})",
            self.v.len()
        );
        assert_eq!(inp.video_timestep, self.timesteps[i], "call {i}: timestep");
        assert_eq!(
            inp.action_timestep, self.timesteps[i],
            "call {i}: action timestep"
        );
        if let Some((x, a)) = &self.inputs[i] {
            self.max_input_rel = self
                .max_input_rel
                .max(rel_l2(inp.video, x))
                .max(rel_l2(inp.actions, a));
        }
        self.i += 1;
        Ok(Prediction {
            video: self.v[i].clone(),
            actions: self.av[i].clone(),
        })
    }
}

// ------------------------------------------------------------------------------------------
// DDIM vs diffusers
// ------------------------------------------------------------------------------------------

#[test]
fn schedule_tables_match_diffusers() {
    let t = tensors("scheduler", "tables.safetensors");
    let ours = five_b();
    let want = vec_f64(get(&t, "alphas_cumprod_5b"));
    let err = ours
        .alphas_cumprod
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(err <= 1e-12, "5B alphas_cumprod max err {err:e}");
    let d2 = DiffusionSection {
        snr_shift_scale: 3.0,
        ..Default::default()
    };
    let two = NoiseSchedule::from_config(&d2).unwrap();
    let want = vec_f64(get(&t, "alphas_cumprod_2b"));
    let err = two
        .alphas_cumprod
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(err <= 1e-12, "2B alphas_cumprod max err {err:e}");
    for n in [1usize, 4, 7, 10, 50] {
        let want: Vec<usize> = vec_f64(get(&t, &format!("timesteps_{n}")))
            .into_iter()
            .map(|x| x as usize)
            .collect();
        assert_eq!(ours.trailing_timesteps(n).unwrap(), want, "{n} steps");
    }
}

#[test]
fn ddim_every_step_matches_diffusers() {
    for n in [10usize, 50] {
        let t = tensors("scheduler", &format!("ddim_steps_{n}.safetensors"));
        let ddim = Ddim::new(five_b(), n, dynamic(), 0.0).unwrap();
        let want_ts: Vec<usize> = vec_f64(get(&t, "timesteps"))
            .into_iter()
            .map(|x| x as usize)
            .collect();
        assert_eq!(ddim.timesteps(), want_ts.as_slice());
        let mut worst = 0.0f64;
        for i in 0..n {
            let x = get(&t, &format!("steps.{i}.sample"));
            let v = get(&t, &format!("steps.{i}.model_output"));
            let (prev, x0) = ddim.step(i, v, x).unwrap();
            worst = worst
                .max(max_abs(&prev, get(&t, &format!("steps.{i}.prev_sample"))))
                .max(max_abs(
                    &x0,
                    get(&t, &format!("steps.{i}.pred_original_sample")),
                ));
        }
        eprintln!("ddim {n} steps: max |diff| over all step() outputs = {worst:e}");
        assert!(worst <= 1e-6, "ddim {n} steps: {worst:e}");
    }
}

fn ddim_loop(mode: &str) {
    let t = tensors("scheduler", &format!("ddim_loop_{mode}.safetensors"));
    let g = Guidance {
        mode: mode.parse().unwrap(),
        ..dynamic()
    };
    let ddim = Ddim::new(five_b(), 10, g, 0.0).unwrap();
    let ts = ddim.timesteps().to_vec();
    let mut inputs = vec![Some((
        get(&t, "inputs.latents").clone(),
        get(&t, "inputs.actions").clone(),
    ))];
    for i in 0..9 {
        inputs.push(Some((
            get(&t, &format!("steps.{i}.latents")).clone(),
            get(&t, &format!("steps.{i}.actions")).clone(),
        )));
    }
    let mut model = Replay {
        v: (0..10)
            .map(|i| get(&t, &format!("steps.{i}.model_v")).clone())
            .collect(),
        av: (0..10)
            .map(|i| get(&t, &format!("steps.{i}.model_action_v")).clone())
            .collect(),
        inputs,
        timesteps: ts,
        i: 0,
        max_input_rel: 0.0,
    };
    let x = get(&t, "inputs.latents");
    let a = get(&t, "inputs.actions");
    let shape = SampleShape {
        video: x.dims().to_vec(),
        actions: a.dims().to_vec(),
        device: common::device(),
    };
    let mut noise = NoiseSource::injected([x.clone(), a.clone()]);
    let out = ddim.sample(&mut model, &shape, &mut noise, true).unwrap();
    assert_eq!(model.i, 10);
    let want_scales = vec_f64(get(&t, "outputs.cfg_scales"));
    let mut worst = 0.0f64;
    for (i, st) in out.trace.iter().enumerate() {
        if g.guided() {
            assert!(
                (st.cfg_scale - want_scales[i]).abs() < 1e-12,
                "step {i} cfg scale"
            );
        }
        worst = worst
            .max(rel_l2(&st.video, get(&t, &format!("steps.{i}.latents"))))
            .max(rel_l2(&st.actions, get(&t, &format!("steps.{i}.actions"))))
            .max(rel_l2(
                &st.video_x0,
                get(&t, &format!("steps.{i}.video_x0")),
            ))
            .max(rel_l2(
                &st.action_x0,
                get(&t, &format!("steps.{i}.action_x0")),
            ));
    }
    let fv = rel_l2(&out.video, get(&t, "outputs.latents"));
    let fa = rel_l2(&out.actions, get(&t, "outputs.actions"));
    eprintln!(
        "ddim loop ({mode}): per-step max rel-L2 {worst:e}, final video {fv:e}, actions {fa:e}, inputs {:e}",
        model.max_input_rel
    );
    assert!(worst <= 1e-5 && fv <= 1e-5 && fa <= 1e-5 && model.max_input_rel <= 1e-5);
}

#[test]
fn ddim_joint_loop_dynamic_cfg_matches_diffusers_pipeline() {
    ddim_loop("dynamic");
}

#[test]
fn ddim_joint_loop_without_cfg_matches_diffusers_pipeline() {
    ddim_loop("none");
}

// ------------------------------------------------------------------------------------------
// dpmpp2m-sde vs the released sampler
// ------------------------------------------------------------------------------------------

/// 1 ulp of f32 near 1.
const F32_TABLE_TOL: f64 = 1.2e-7;

fn max_diff(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f64::max)
}

fn release_sampler(n: usize) -> DpmPp2mSde {
    DpmPp2mSde::new(&five_b(), 1.0, n, dynamic()).unwrap()
}

#[test]
fn dpmpp_tables_match_release() {
    let t = tensors("sampler_release", "tables.safetensors");
    let s = release_sampler(50);
    // torch's vectorised f32 sqrt is not always correctly rounded (1 ulp off at a few entries),
    // so the f32 tables agree to ~1 ulp, not bitwise.
    let want = vec_f64(get(&t, "denoiser_alpha_sqrt"));
    let ours: Vec<f64> = s.denoiser_table().iter().map(|&x| x as f64).collect();
    let e = max_diff(&ours, &want);
    eprintln!("denoiser table max |diff| {e:e}");
    assert!(e <= F32_TABLE_TOL, "denoiser table: {e:e}");
    let tr = TrainingObjective::from_config(&DiffusionSection::default()).unwrap();
    let want = vec_f64(get(&t, "loss_alpha_sqrt"));
    let ours: Vec<f64> = (0..want.len())
        .map(|i| tr.alpha_sqrt(i).unwrap() as f64)
        .collect();
    assert!(max_diff(&ours, &want) <= F32_TABLE_TOL, "loss table");
    for n in [10usize, 50] {
        let s = release_sampler(n);
        let want = vec_f64(get(&t, &format!("sampler_alpha_sqrt_{n}")));
        // want is the sampler's A[0..=n]: √ᾱ in sampling order (t descending), then 1.0.
        let mut ours: Vec<f64> = s.steps().iter().map(|st| st.alpha as f64).collect();
        ours.push(1.0);
        let e = max_diff(&ours, &want);
        eprintln!("{n}-step sampler table max |diff| {e:e}");
        assert!(e <= F32_TABLE_TOL, "{n}-step sampler table: {e:e}");
    }
}

#[test]
fn dpmpp_step_table_matches_release() {
    let m = manifest("sampler_release");
    for n in [10usize, 50] {
        let tab = &m["entries"][format!("sample_{n}")]["table"];
        let s = release_sampler(n);
        let g = dynamic();
        for (i, st) in s.steps().iter().enumerate() {
            assert_eq!(
                st.timestep as u64,
                tab["timesteps"][i].as_u64().unwrap(),
                "{n}/{i} t"
            );
            let close =
                |a: f64, b: &serde_json::Value| (a - b.as_f64().unwrap()).abs() <= F32_TABLE_TOL;
            assert!(close(st.alpha as f64, &tab["alpha"][i]), "{n}/{i} alpha");
            assert!(
                close(st.next_alpha as f64, &tab["next_alpha"][i]),
                "{n}/{i} next"
            );
            match st.prev_alpha {
                None => assert!(tab["prev_alpha"][i].is_null()),
                Some(p) => assert!(close(p as f64, &tab["prev_alpha"][i]), "{n}/{i} prev"),
            }
            assert_eq!(
                st.snap_index as u64,
                tab["snap_idx"][i].as_u64().unwrap(),
                "{n}/{i} snap"
            );
            assert!(
                close(st.snapped_alpha as f64, &tab["snapped_alpha"][i]),
                "{n}/{i} snapped"
            );
            let sc = g.scale_at(st.timestep, n).unwrap();
            let want = tab["cfg_scale"][i].as_f64().unwrap();
            assert!((sc - want).abs() <= 1e-12, "{n}/{i}: cfg {sc} vs {want}");
            let d = &tab["draws"][i];
            let draws = d[1].as_u64().unwrap() - d[0].as_u64().unwrap();
            let plan = s.plan().unwrap();
            assert_eq!(plan.draws_per_step[i] as u64, draws, "{n}/{i} draws");
        }
    }
}

fn dpmpp_rollout(n: usize) {
    let name = format!("sample_{n}");
    let m = manifest("sampler_release");
    let e = &m["entries"][&name];
    let t = tensors("sampler_release", &format!("{name}.safetensors"));
    let s = release_sampler(n);
    let draws = e["num_draws"].as_u64().unwrap() as usize;
    let noise: Vec<Tensor> = (0..draws)
        .map(|k| get(&t, &format!("noise.{k}")).clone())
        .collect();
    let mut inputs = Vec::new();
    for i in 0..n {
        inputs.push(Some((
            get(&t, &format!("steps.{i}.x_in")).clone(),
            get(&t, &format!("steps.{i}.action_in")).clone(),
        )));
    }
    let mut model = Replay {
        v: (0..n)
            .map(|i| get(&t, &format!("steps.{i}.model_v")).clone())
            .collect(),
        av: (0..n)
            .map(|i| get(&t, &format!("steps.{i}.model_action_v")).clone())
            .collect(),
        inputs,
        timesteps: s.steps().iter().map(|st| st.timestep).collect(),
        i: 0,
        max_input_rel: 0.0,
    };
    let shape = SampleShape {
        video: noise[0].dims().to_vec(),
        actions: noise[1].dims().to_vec(),
        device: common::device(),
    };
    let mut src = NoiseSource::injected(noise);
    let out = s.sample(&mut model, &shape, &mut src, true).unwrap();
    assert_eq!(src.remaining(), 0, "every recorded draw consumed");
    assert_eq!(model.i, n);
    let mut worst = 0.0f64;
    for (i, st) in out.trace.iter().enumerate() {
        worst = worst
            .max(rel_l2(&st.video, get(&t, &format!("steps.{i}.x_out"))))
            .max(rel_l2(
                &st.actions,
                get(&t, &format!("steps.{i}.action_out")),
            ))
            .max(rel_l2(
                &st.video_x0,
                get(&t, &format!("steps.{i}.denoised")),
            ))
            .max(rel_l2(
                &st.action_x0,
                get(&t, &format!("steps.{i}.action_denoised")),
            ));
    }
    let fv = rel_l2(&out.video, get(&t, "outputs.video"));
    let fa = rel_l2(&out.actions, get(&t, "outputs.actions"));
    eprintln!(
        "dpmpp2m-sde {n} steps: per-step max rel-L2 {worst:e}, final video {fv:e}, actions {fa:e}, inputs {:e}",
        model.max_input_rel
    );
    assert!(
        fv <= 1e-4 && fa <= 1e-4,
        "final: video {fv:e} actions {fa:e}"
    );
    assert!(worst <= 1e-4 && model.max_input_rel <= 1e-4);
}

#[test]
fn dpmpp_50_step_rollout_matches_release() {
    dpmpp_rollout(50);
}

#[test]
fn dpmpp_10_step_rollout_matches_release() {
    dpmpp_rollout(10);
}

// ------------------------------------------------------------------------------------------
// Training objective vs VideoDiffusionLoss_withact / shared_step
// ------------------------------------------------------------------------------------------

fn rel(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs().max(1e-30)
}

fn scalar(t: &Tensor) -> f64 {
    vec_f64(t)[0]
}

/// Noise + loss from injected draws and the recorded network call; checks the network inputs.
fn check_loss(
    t: &HashMap<String, Tensor>,
    x0: &Tensor,
    text: &Tensor,
    draws_after_text: Vec<Tensor>,
    text_keep: &Tensor,
) -> (f64, f64, f64) {
    let obj = TrainingObjective::from_config(&DiffusionSection::default()).unwrap();
    let mut n = NoiseSource::injected([text_keep.clone()]);
    let txt = obj.drop_text(text, &mut n).unwrap();
    assert!(
        max_abs(&txt, get(t, "calls.0.txt")) == 0.0,
        "dropped text != network text"
    );
    let actions = get(t, "inputs.actions");
    let mut n = NoiseSource::injected(draws_after_text);
    let nb = obj.noise(x0, actions, &mut n).unwrap();
    let want_t: Vec<usize> = vec_f64(get(t, "calls.0.t"))
        .into_iter()
        .map(|x| x as usize)
        .collect();
    assert_eq!(nb.video_timesteps, want_t);
    let ix = rel_l2(&nb.video, get(t, "calls.0.x"));
    let ia = rel_l2(&nb.actions, get(t, "calls.0.actions"));
    assert!(ix <= 1e-6 && ia <= 1e-6, "noised inputs: {ix:e} {ia:e}");
    let pred = Prediction {
        video: get(t, "calls.0.v").clone(),
        actions: get(t, "calls.0.action_v").clone(),
    };
    let out = obj.loss(&nb, &pred, x0, actions).unwrap();
    (
        scalar(&out.total),
        scalar(&out.video.mean(0).unwrap()),
        scalar(&out.action.mean(0).unwrap()),
    )
}

#[test]
fn training_loss_matches_release() {
    let t = tensors("sampler_release", "loss.safetensors");
    let x0 = get(&t, "inputs.x0");
    let draws = vec![
        get(&t, "noise.idx").clone(),
        get(&t, "noise.video").clone(),
        get(&t, "noise.actions").clone(),
    ];
    let (total, v, a) = check_loss(
        &t,
        x0,
        get(&t, "inputs.text"),
        draws,
        get(&t, "noise.text_keep"),
    );
    let (wt, wv, wa) = (
        scalar(get(&t, "outputs.loss")),
        scalar(get(&t, "outputs.video_loss")),
        scalar(get(&t, "outputs.action_loss")),
    );
    eprintln!(
        "loss: total {total} vs {wt} (rel {:e}), video {v} vs {wv}, action {a} vs {wa}",
        rel(total, wt)
    );
    assert!(rel(total, wt) <= 1e-5 && rel(v, wv) <= 1e-5 && rel(a, wa) <= 1e-5);
}

fn train_step(name: &str) {
    let m = manifest("sampler_release");
    let e = &m["entries"][name];
    let t = tensors("sampler_release", &format!("{name}.safetensors"));
    let obj = TrainingObjective::from_config(&DiffusionSection::default()).unwrap();
    let scale = e["scale_factor"].as_f64().unwrap();
    let clip = get(&t, "inputs.clip"); // [B, T, C, H, W]
                                       // The release augments the (B, C, 1, H, W) first frame, "encodes" (identity) and scales.
    let first = clip
        .narrow(1, 0, 1)
        .unwrap()
        .permute((0, 2, 1, 3, 4))
        .unwrap();
    let mut n = NoiseSource::injected([
        get(&t, "noise.log_sigma").clone(),
        get(&t, "noise.image").clone(),
    ]);
    let img = obj.augment_observation(&first, &mut n).unwrap();
    let latent = img
        .permute((0, 2, 1, 3, 4))
        .unwrap()
        .affine(scale, 0.0)
        .unwrap();
    let u = Tensor::new(&[e["dropout_draw"].as_f64().unwrap()], &common::device()).unwrap();
    let mut n = NoiseSource::injected([u]);
    let cond = obj
        .image_condition(&latent, clip.dim(1).unwrap(), &mut n)
        .unwrap();
    let ic = rel_l2(&cond, get(&t, "calls.0.concat"));
    assert!(ic <= 1e-6, "{name}: image condition rel-L2 {ic:e}");
    let x0 = clip.affine(scale, 0.0).unwrap();
    let draws = vec![
        get(&t, "noise.idx").clone(),
        get(&t, "noise.video").clone(),
        get(&t, "noise.actions").clone(),
    ];
    let (total, _, _) = check_loss(
        &t,
        &x0,
        get(&t, "inputs.text"),
        draws,
        get(&t, "noise.text_keep"),
    );
    let want = scalar(get(&t, "outputs.loss"));
    eprintln!(
        "{name}: loss {total} vs {want} (rel {:e}), image cond {ic:e}",
        rel(total, want)
    );
    assert!(rel(total, want) <= 1e-5);
}

#[test]
fn training_step_with_observation_augmentation_matches_release() {
    train_step("train_step_keep");
}

#[test]
fn training_step_with_image_dropout_matches_release() {
    train_step("train_step_drop");
}

// ------------------------------------------------------------------------------------------
// CLI
// ------------------------------------------------------------------------------------------

#[test]
fn schedule_cli_prints_the_reference_tables() {
    let o = common::videovla(&[
        "schedule",
        "--sampler",
        "dpmpp2m-sde",
        "--steps",
        "50",
        "--json",
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let j: serde_json::Value = serde_json::from_str(&common::stdout(&o)).unwrap();
    let m = manifest("sampler_release");
    let tab = &m["entries"]["sample_50"]["table"];
    assert_eq!(j["timesteps"], tab["timesteps"]);
    for i in 0..50 {
        let a = tab["alpha"][i].as_f64().unwrap();
        assert!((j["alphas_cumprod"][i].as_f64().unwrap() - a * a).abs() < 1e-12);
        let c = tab["cfg_scale"][i].as_f64().unwrap();
        assert!((j["cfg_scales"][i].as_f64().unwrap() - c).abs() < 1e-12);
        assert_eq!(j["coefficients"][i]["snap_index"], tab["snap_idx"][i]);
    }
    assert_eq!(j["coefficients"].as_array().unwrap().len(), 50);

    let o = common::videovla(&[
        "schedule",
        "--sampler",
        "ddim",
        "--steps",
        "10",
        "--json",
        "--cfg",
        "none",
    ]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let j: serde_json::Value = serde_json::from_str(&common::stdout(&o)).unwrap();
    let t = tensors("scheduler", "tables.safetensors");
    let ts = vec_f64(get(&t, "timesteps_10"));
    let ac = vec_f64(get(&t, "alphas_cumprod_5b"));
    for (i, &tt) in ts.iter().enumerate() {
        assert_eq!(j["timesteps"][i].as_f64().unwrap(), tt);
        assert!((j["alphas_cumprod"][i].as_f64().unwrap() - ac[tt as usize]).abs() < 1e-12);
        assert_eq!(j["cfg_scales"][i].as_f64().unwrap(), 1.0);
    }

    let o = common::videovla(&["schedule", "--sampler", "euler", "--steps", "10"]);
    assert!(!o.status.success());
    assert!(
        common::stderr(&o).contains("ddim"),
        "{}",
        common::stderr(&o)
    );
}

// ------------------------------------------------------------------------------------------
// End to end: the Rust DiT driven by the DDIM sampler vs the diffusers loop
// ------------------------------------------------------------------------------------------

/// The tiny diffusers transformer + the fixture's tanh action head, conditioned like the loop
/// in `scripts/fixtures/scheduler.py` (negative text = zeros, image latent concat).
struct TinyDit {
    dit: videovla::models::transformer::Transformer,
    text: Tensor,
    image: Tensor,
    w: Tensor,
    b: Tensor,
}

impl Denoiser for TinyDit {
    fn predict_v(&mut self, inp: &ModelInput) -> videovla::Result<Prediction> {
        use videovla::diffusion::Branches;
        let (n, text, branches): (usize, Tensor, Vec<usize>) = match inp.branches {
            Branches::UncondCond => (
                2,
                Tensor::cat(&[&self.text.zeros_like()?, &self.text], 0)?,
                vec![0, 1],
            ),
            Branches::Cond => (1, self.text.clone(), vec![1]),
        };
        let x = Tensor::cat(&vec![inp.video; n], 0)?;
        let img = Tensor::cat(&vec![&self.image; n], 0)?;
        let t = Tensor::new(vec![inp.video_timestep as f32; n], &common::device())?;
        let out = self
            .dit
            .forward(&videovla::models::transformer::DitInputs {
                hidden_states: &x,
                image_latents: Some(&img),
                encoder_hidden_states: &text,
                timestep: &t,
                action_timestep: None,
                actions: None,
                robot_ids: None,
                rope: None,
            })?;
        let tt = inp.action_timestep as f64 / 1000.0;
        let a = inp.actions.squeeze(0)?;
        let av = branches
            .iter()
            .map(|&br| {
                let w = self.w.get(br)?;
                let b = self.b.get(br)?;
                Ok(a.matmul(&w)?.broadcast_add(&b)?.affine(1.0, tt)?.tanh()?)
            })
            .collect::<videovla::Result<Vec<_>>>()?;
        Ok(Prediction {
            video: out.video.to_dtype(DType::F32)?,
            actions: Tensor::stack(&av, 0)?,
        })
    }
}

#[test]
fn ddim_end_to_end_with_rust_dit_matches_diffusers_loop() {
    use videovla::models::transformer::{load, LoadOptions};
    let t = tensors("scheduler", "ddim_loop_dynamic.safetensors");
    let dit = load(
        &fixture("models/transformer-tiny"),
        &LoadOptions::default(),
        DType::F32,
        &common::device(),
    )
    .expect("load transformer-tiny");
    let mut model = TinyDit {
        dit,
        text: get(&t, "inputs.text").clone(),
        image: get(&t, "inputs.image_latents").clone(),
        w: get(&t, "inputs.action_head_w").clone(),
        b: get(&t, "inputs.action_head_b").squeeze(1).unwrap(),
    };
    let ddim = Ddim::new(five_b(), 10, dynamic(), 0.0).unwrap();
    let x = get(&t, "inputs.latents");
    let a = get(&t, "inputs.actions");
    let shape = SampleShape {
        video: x.dims().to_vec(),
        actions: a.dims().to_vec(),
        device: common::device(),
    };
    let mut noise = NoiseSource::injected([x.clone(), a.clone()]);
    let out = ddim.sample(&mut model, &shape, &mut noise, true).unwrap();
    let mut worst = 0.0f64;
    for (i, st) in out.trace.iter().enumerate() {
        worst = worst.max(rel_l2(&st.video, get(&t, &format!("steps.{i}.latents"))));
    }
    let fv = rel_l2(&out.video, get(&t, "outputs.latents"));
    let fa = rel_l2(&out.actions, get(&t, "outputs.actions"));
    eprintln!("e2e ddim (Rust DiT): per-step video max rel-L2 {worst:e}, final video {fv:e}, actions {fa:e}");
    assert!(fv <= 1e-5 && fa <= 1e-5 && worst <= 1e-5);
}

/// The released tiny DiT (SAT checkpoint) through the Rust port, conditioned the way
/// `engine.sample()` does it: [uncond = zero text, cond], same image concat, noisy actions and
/// robot id in both halves.
struct ReleaseDit {
    dit: videovla::models::transformer::Transformer,
    text: Tensor,
    concat: Tensor,
    robot_id: i64,
}

impl Denoiser for ReleaseDit {
    fn predict_v(&mut self, inp: &ModelInput) -> videovla::Result<Prediction> {
        use videovla::diffusion::Branches;
        let (n, text) = match inp.branches {
            Branches::UncondCond => (2, Tensor::cat(&[&self.text.zeros_like()?, &self.text], 0)?),
            Branches::Cond => (1, self.text.clone()),
        };
        let x = Tensor::cat(&vec![inp.video; n], 0)?;
        let img = Tensor::cat(&vec![&self.concat; n], 0)?;
        let a = Tensor::cat(&vec![inp.actions; n], 0)?;
        let t = Tensor::new(vec![inp.video_timestep as f32; n], &common::device())?;
        let ids = Tensor::new(vec![self.robot_id; n], &common::device())?;
        let out = self
            .dit
            .forward(&videovla::models::transformer::DitInputs {
                hidden_states: &x,
                image_latents: Some(&img),
                encoder_hidden_states: &text,
                timestep: &t,
                action_timestep: None,
                actions: Some(&a),
                robot_ids: Some(&ids),
                rope: None,
            })?;
        Ok(Prediction {
            video: out.video.to_dtype(DType::F32)?,
            actions: out
                .action
                .ok_or_else(|| videovla::Error::msg("DiT without action head"))?
                .to_dtype(DType::F32)?,
        })
    }
}

fn dpmpp_end_to_end(n: usize) -> (f64, f64) {
    use videovla::models::transformer::{load, LoadOptions};
    let name = format!("sample_{n}");
    let m = manifest("sampler_release");
    let e = &m["entries"][&name];
    let t = tensors("sampler_release", &format!("{name}.safetensors"));
    let opts = LoadOptions {
        sat_config: Some(fixture("sampler_release").join("sat_config.json")),
        ..Default::default()
    };
    let dit = load(
        &fixture("sampler_release").join("dit-bf16.pt"),
        &opts,
        DType::F32,
        &common::device(),
    )
    .expect("load the released tiny DiT");
    let mut model = ReleaseDit {
        dit,
        text: get(&t, "inputs.text").clone(),
        concat: get(&t, "inputs.concat").clone(),
        robot_id: e["robot_id"].as_i64().unwrap(),
    };
    let draws = e["num_draws"].as_u64().unwrap() as usize;
    let noise: Vec<Tensor> = (0..draws)
        .map(|k| get(&t, &format!("noise.{k}")).clone())
        .collect();
    let shape = SampleShape {
        video: noise[0].dims().to_vec(),
        actions: noise[1].dims().to_vec(),
        device: common::device(),
    };
    let out = release_sampler(n)
        .sample(&mut model, &shape, &mut NoiseSource::injected(noise), false)
        .unwrap();
    let fv = rel_l2(&out.video, get(&t, "outputs.video"));
    let fa = rel_l2(&out.actions, get(&t, "outputs.actions"));
    eprintln!(
        "e2e dpmpp2m-sde {n} steps (Rust DiT vs released engine): video {fv:e}, actions {fa:e}"
    );
    (fv, fa)
}

#[test]
fn dpmpp_end_to_end_with_rust_dit_matches_released_engine() {
    for n in [10usize, 50] {
        let (fv, fa) = dpmpp_end_to_end(n);
        assert!(
            fv <= 1e-4 && fa <= 1e-4,
            "{n} steps: video {fv:e} actions {fa:e}"
        );
    }
}

// ------------------------------------------------------------------------------------------
// The configured sampler (typed config -> build_sampler -> the one loop) vs the references
// ------------------------------------------------------------------------------------------

/// Replays the fixture's model outputs through `build_sampler(config)`; returns the worst
/// rel-L2 of the final video/actions and of the recorded model inputs.
fn configured_rollout(
    d: &DiffusionSection,
    t: &HashMap<String, Tensor>,
    noise: Vec<Tensor>,
    inputs: Vec<Option<(Tensor, Tensor)>>,
    keys: [&str; 4],
) -> (f64, usize) {
    use videovla::diffusion::{build_sampler, SamplerOverrides};
    let s = build_sampler(d, &SamplerOverrides::default()).unwrap();
    let n = s.num_steps();
    let [v, av, out_v, out_a] = keys;
    let mut model = Replay {
        v: (0..n)
            .map(|i| get(t, &format!("steps.{i}.{v}")).clone())
            .collect(),
        av: (0..n)
            .map(|i| get(t, &format!("steps.{i}.{av}")).clone())
            .collect(),
        inputs,
        timesteps: s.plan().unwrap().steps.iter().map(|p| p.timestep).collect(),
        i: 0,
        max_input_rel: 0.0,
    };
    let shape = SampleShape {
        video: noise[0].dims().to_vec(),
        actions: noise[1].dims().to_vec(),
        device: common::device(),
    };
    let mut src = NoiseSource::injected(noise);
    let out = s.sample(&mut model, &shape, &mut src, false).unwrap();
    assert_eq!(src.remaining(), 0, "every recorded draw consumed");
    let worst = rel_l2(&out.video, get(t, out_v))
        .max(rel_l2(&out.actions, get(t, out_a)))
        .max(model.max_input_rel);
    (worst, model.i)
}

#[test]
fn configured_ddim_reproduces_the_diffusers_loop_in_both_cfg_modes() {
    let m = manifest("scheduler");
    for (mode, cfg) in [
        ("dynamic", videovla::diffusion::CfgMode::Dynamic),
        ("none", videovla::diffusion::CfgMode::None),
    ] {
        let e = &m["entries"][format!("ddim_loop_{mode}")];
        assert_eq!(e["cfg"], mode);
        let t = tensors("scheduler", &format!("ddim_loop_{mode}.safetensors"));
        let n = e["steps"].as_u64().unwrap() as usize;
        let d = DiffusionSection {
            sampler: videovla::diffusion::SamplerKind::Ddim,
            num_inference_steps: n,
            cfg,
            cfg_scale: e["cfg_scale"].as_f64().unwrap(),
            ..Default::default()
        };
        let mut inputs = vec![Some((
            get(&t, "inputs.latents").clone(),
            get(&t, "inputs.actions").clone(),
        ))];
        for i in 0..n - 1 {
            inputs.push(Some((
                get(&t, &format!("steps.{i}.latents")).clone(),
                get(&t, &format!("steps.{i}.actions")).clone(),
            )));
        }
        let noise = vec![
            get(&t, "inputs.latents").clone(),
            get(&t, "inputs.actions").clone(),
        ];
        let keys = [
            "model_v",
            "model_action_v",
            "outputs.latents",
            "outputs.actions",
        ];
        let (worst, calls) = configured_rollout(&d, &t, noise, inputs, keys);
        let tol = e["tolerance_rel_l2"].as_f64().unwrap();
        eprintln!("configured ddim ({mode}): worst rel-L2 {worst:e}");
        assert_eq!(calls, n);
        assert!(worst <= tol, "{mode}: {worst:e} > {tol:e}");
    }
}

#[test]
fn configured_default_sampler_reproduces_the_released_rollout() {
    let m = manifest("sampler_release");
    for n in [10usize, 50] {
        let name = format!("sample_{n}");
        let e = &m["entries"][&name];
        let t = tensors("sampler_release", &format!("{name}.safetensors"));
        // The default diffusion section is the release's sampler; only the step count varies.
        let d = DiffusionSection {
            num_inference_steps: n,
            ..Default::default()
        };
        assert_eq!(d.cfg_scale, e["cfg_scale"].as_f64().unwrap());
        assert_eq!(d.cfg_exp, e["cfg_exp"].as_f64().unwrap());
        let draws = e["num_draws"].as_u64().unwrap() as usize;
        let noise: Vec<Tensor> = (0..draws)
            .map(|k| get(&t, &format!("noise.{k}")).clone())
            .collect();
        let inputs = (0..n)
            .map(|i| {
                Some((
                    get(&t, &format!("steps.{i}.x_in")).clone(),
                    get(&t, &format!("steps.{i}.action_in")).clone(),
                ))
            })
            .collect();
        let keys = [
            "model_v",
            "model_action_v",
            "outputs.video",
            "outputs.actions",
        ];
        let (worst, calls) = configured_rollout(&d, &t, noise, inputs, keys);
        let tol = e["tolerance_rel_l2"].as_f64().unwrap();
        eprintln!("configured dpmpp2m-sde {n} steps: worst rel-L2 {worst:e}");
        assert_eq!(calls, n);
        assert!(worst <= tol, "{n} steps: {worst:e} > {tol:e}");
    }
}
