//! The whole pipeline (instruction + observation image -> actions and video latents) against a
//! reference built from the real components (transformers T5, diffusers VAE, the released
//! VideoVLA engine and sampler) on the tiny config, with every random draw replayed
//! (`scripts/fixtures/pipeline.py`).

mod common;

use common::{fixture, load_tensors, manifest, rel_l2};
use videovla::pipeline::{
    load_observation, predict, Bundle, BundleOverrides, InjectedNoise, PredictOptions, Request,
};

fn opts(noise: Option<InjectedNoise>) -> PredictOptions {
    PredictOptions {
        sampler: Default::default(),
        seed: 0,
        robot_id: videovla::pipeline::RELEASED_ROBOT_ID,
        latent_frames: None,
        dtype: candle_core::DType::F32,
        device: common::device(),
        text_cache: None,
        decode: false,
        progress: false,
        noise,
    }
}

fn bundle() -> Bundle {
    let o = BundleOverrides {
        config: Some("tiny".into()),
        set: vec![],
        text_encoder: Some(fixture("t5/t5-a").display().to_string()),
        tokenizer: Some(fixture("t5/spiece.model").display().to_string()),
        vae: Some(fixture("models/vae-tiny").display().to_string()),
    };
    Bundle::open(&fixture("pipeline/dit_sat.pt"), &o).expect("open the released-format checkpoint")
}

#[test]
fn pipeline_matches_reference_with_replayed_noise() {
    let m = manifest("pipeline");
    let e = &m["entries"];
    let t = load_tensors(&fixture("pipeline/reference.safetensors"));
    let n = e["num_draws"].as_u64().unwrap() as usize;
    let draws = (0..n).map(|i| t[&format!("draw_{i:03}")].clone()).collect();
    let noise = InjectedNoise {
        observation: t["observation_noise"].clone(),
        sampler: draws,
    };
    let req = Request {
        image: load_observation(&fixture("pipeline/observation.png")).unwrap(),
        instruction: e["instruction"].as_str().unwrap().to_string(),
    };
    let out = predict(&bundle(), &[req], &opts(Some(noise))).unwrap();
    let tol = e["tolerance_rel_l2"].as_f64().unwrap();
    let ra = rel_l2(&out.raw_actions, &t["actions"]);
    let rv = rel_l2(&out.latents, &t["video_latents"]);
    eprintln!("pipeline parity: actions rel-L2 {ra:.3e}, video latents rel-L2 {rv:.3e}");
    assert!(ra <= tol, "actions rel-L2 {ra:.3e} > {tol}");
    assert!(rv <= tol, "video latents rel-L2 {rv:.3e} > {tol}");
}

#[test]
fn same_seed_same_actions_other_seed_differs() {
    let req = Request {
        image: load_observation(&fixture("pipeline/observation.png")).unwrap(),
        instruction: "open the top drawer".into(),
    };
    let b = bundle();
    let mut o = opts(None);
    o.seed = 3;
    let a = predict(&b, std::slice::from_ref(&req), &o)
        .unwrap()
        .raw_actions;
    let a2 = predict(&b, std::slice::from_ref(&req), &o)
        .unwrap()
        .raw_actions;
    o.seed = 4;
    let c = predict(&b, std::slice::from_ref(&req), &o)
        .unwrap()
        .raw_actions;
    assert_eq!(a.dims(), &[1, 6, 7]);
    let v: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
    assert!(v.iter().all(|x| x.is_finite()));
    assert_eq!(v, a2.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    assert!(
        rel_l2(&a, &c) > 1e-3,
        "different seeds gave the same actions"
    );
}

#[test]
fn each_stage_matches_reference() {
    use videovla::pipeline::{encode_text, image_latents, observations};
    let m = manifest("pipeline");
    let e = &m["entries"];
    let t = load_tensors(&fixture("pipeline/reference.safetensors"));
    let b = bundle();
    let dev = common::device();
    let text = encode_text(
        &b,
        &[e["instruction"].as_str().unwrap()],
        candle_core::DType::F32,
        &dev,
        None,
    )
    .unwrap();
    let r = rel_l2(&text, &t["text_embedding"]);
    assert!(r <= 1e-5, "text embedding rel-L2 {r:.3e}");
    let req = Request {
        image: load_observation(&fixture("pipeline/observation.png")).unwrap(),
        instruction: String::new(),
    };
    let obs = observations(&b, &[req], &dev).unwrap();
    let r = rel_l2(&obs, &t["observation"]);
    assert!(r <= 1e-5, "preprocessed observation rel-L2 {r:.3e}");
    let vae =
        videovla::models::vae::AutoencoderKLCogVideoX::load(&b.vae, candle_core::DType::F32, &dev)
            .unwrap();
    let il = image_latents(
        &vae,
        &t["observation"],
        b.config.vae.scaling_factor,
        3,
        Some(&t["observation_noise"]),
        0,
    )
    .unwrap();
    let r = rel_l2(&il, &t["image_latents"]);
    assert!(r <= 1e-5, "image latents rel-L2 {r:.3e}");
}
