//! `--samples N`: N chunks in one batched denoise, the medoid kept, and their agreement, on the
//! committed tiny bundle; checked against the unselected batch recomputed here.

mod common;

use candle_core::{DType, Device, Tensor};
use common::{asset, stderr, stdout, videovla};
use videovla::models::vae::{AutoencoderKLCogVideoX, VaeParts};
use videovla::pipeline::{self, Bundle, BundleOverrides, PredictOptions, Request};

fn opts(samples: usize) -> PredictOptions {
    PredictOptions {
        sampler: Default::default(),
        seed: 3,
        robot_id: pipeline::RELEASED_ROBOT_ID,
        latent_frames: None,
        dtype: DType::F32,
        device: Device::Cpu,
        text_cache: None,
        decode: false,
        progress: false,
        noise: None,
        samples,
    }
}

fn rows(t: &Tensor) -> Vec<Vec<f32>> {
    t.flatten_from(1).unwrap().to_vec2().unwrap()
}

/// Mean RMS distance to the mean of `xs`.
fn spread(xs: &[Vec<f32>]) -> f64 {
    let n = xs.len() as f64;
    let m: Vec<f64> = (0..xs[0].len())
        .map(|j| xs.iter().map(|x| x[j] as f64).sum::<f64>() / n)
        .collect();
    xs.iter()
        .map(|x| {
            let s: f64 = x
                .iter()
                .zip(&m)
                .map(|(&a, &b)| (a as f64 - b).powi(2))
                .sum();
            (s / m.len() as f64).sqrt()
        })
        .sum::<f64>()
        / n
}

#[test]
fn kept_chunk_is_the_medoid_of_the_batch_it_came_from() {
    let bundle = Bundle::open(&asset("tiny-videovla"), &BundleOverrides::default()).unwrap();
    let dev = Device::Cpu;
    let cfg = &bundle.config;
    let req = Request {
        image: pipeline::load_observation(&asset("observation.png")).unwrap(),
        instruction: "pick up the coke can".into(),
    };
    let text = pipeline::encode_text(&bundle, &[&req.instruction], DType::F32, &dev, None).unwrap();
    let vae = AutoencoderKLCogVideoX::load_parts(&bundle.vae, DType::F32, &dev, VaeParts::Encoder)
        .unwrap();
    let obs = pipeline::observations(&bundle, std::slice::from_ref(&req), &dev).unwrap();
    let frames = cfg.sample_latent_frames(None).unwrap();
    let image =
        pipeline::image_latents(&vae, &obs, cfg.vae.scaling_factor, frames, None, 3).unwrap();
    let dit = pipeline::load_dit(&bundle, DType::F32, &dev).unwrap();

    let n = 4;
    let (kept, _, ag) =
        pipeline::denoise_samples(&bundle, &dit, text.clone(), image.clone(), &opts(n)).unwrap();
    let ag = ag.expect("agreement for 4 samples");
    // The same batch, unselected: the requests repeated n times, one seeded stream.
    let rep = |t: &Tensor| Tensor::cat(&vec![t; n], 0).unwrap();
    let (all, _) = pipeline::denoise(&bundle, &dit, rep(&text), rep(&image), &opts(1)).unwrap();
    let acts = rows(&all.actions);
    let lats = rows(&all.video);
    assert_eq!(acts.len(), n);
    assert_ne!(acts[0], acts[1], "each sample draws its own noise");
    let cost = |i: usize| -> f64 {
        acts.iter()
            .map(|t| {
                acts[i]
                    .iter()
                    .zip(t)
                    .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
                    .sum::<f64>()
            })
            .sum()
    };
    let medoid = (0..n).min_by(|&a, &b| cost(a).total_cmp(&cost(b))).unwrap();
    assert_eq!(ag.chosen, vec![medoid]);
    assert_eq!(rows(&kept.actions), vec![acts[medoid].clone()]);
    assert_eq!(rows(&kept.video), vec![lats[medoid].clone()]);
    let sa = spread(&acts);
    assert!(
        (ag.action_spread[0] - sa).abs() <= 1e-9 * sa.max(1.0),
        "{ag:?} vs {sa}"
    );
    assert!((ag.confidence[0] - 1.0 / (1.0 + sa)).abs() < 1e-12);
    assert!(ag.latent_spread[0] > 0.0);
}

fn predict(extra: &[&str]) -> std::process::Output {
    let ckpt = asset("tiny-videovla");
    let img = asset("observation.png");
    let mut args = vec![
        "-q",
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--image",
        img.to_str().unwrap(),
        "--instruction",
        "pick up the coke can",
        "--unnorm-key",
        "fractal20220817_data",
        "--json",
    ];
    args.extend_from_slice(extra);
    videovla(&args)
}

#[test]
fn predict_reports_confidence_only_when_sampling_several_chunks() {
    let one: serde_json::Value = serde_json::from_str(stdout(&predict(&[])).trim()).unwrap();
    assert!(one.get("confidence").is_none());
    let o = predict(&["--samples", "3"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
    assert_eq!(v["samples"], 3);
    let (c, s) = (
        v["confidence"].as_f64().unwrap(),
        v["action_spread"].as_f64().unwrap(),
    );
    assert!(s > 0.0 && (c - 1.0 / (1.0 + s)).abs() < 1e-12, "{v}");
    assert!(v["latent_spread"].as_f64().unwrap() > 0.0);
    for bad in ["0", "65"] {
        let o = predict(&["--samples", bad]);
        assert!(!o.status.success());
        assert!(
            stderr(&o).contains(&format!("--samples {bad}: expected 1..=64")),
            "{}",
            stderr(&o)
        );
    }
}
