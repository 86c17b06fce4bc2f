//! Parity of the transformer against the real references: diffusers
//! `CogVideoXTransformer3DModel` (group `transformer`) and the released VideoVLA SAT DiT run on
//! CPU (group `transformer_release`). Fixtures: scripts/fixtures/transformer{,_release}.py.

mod common;

use candle_core::{DType, Tensor};
use common::{fixture, load_tensors, manifest, rel_l2};
use videovla::models::transformer::{load, DitInputs, LoadOptions, RopeTables};

const TOL: f64 = 1e-5;

fn cases(group: &str) -> Vec<(String, serde_json::Value)> {
    let m = manifest(group);
    let mut v: Vec<_> = m["cases"]
        .as_object()
        .expect("manifest has cases")
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    v.sort_by(|a, b| a.0.cmp(&b.0));
    v
}

#[test]
fn diffusers_parity_all_cases() {
    let dev = common::device();
    let cs = cases("transformer");
    assert!(cs.len() >= 5, "expected t2v/i2v x 2 seeds + sincos");
    for (name, c) in cs {
        let dir = fixture("transformer").join(c["model"].as_str().unwrap());
        let io = load_tensors(&fixture("transformer").join(c["io"].as_str().unwrap()));
        let (dt, tol) = (common::dtype(), common::tol(TOL));
        let dit = load(&dir, &LoadOptions::default(), dt, &dev).unwrap();
        let (hidden, text) = (
            io["hidden_states"].to_dtype(dt).unwrap(),
            io["encoder_hidden_states"].to_dtype(dt).unwrap(),
        );
        let mut inp = DitInputs::new(&hidden, &text, &io["timestep"]);
        let out = dit.forward(&inp).unwrap();
        let e = rel_l2(&out.video, &io["sample"]);
        println!("{name}: sample rel-L2 {e:.3e}");
        assert!(e <= tol, "{name}: rel-L2 {e:.3e} > {tol}");
        if c["rope"].as_bool().unwrap() {
            // Our diffusers-grid tables equal the pipeline's.
            let (b, f, _, h, w) = io["hidden_states"].dims5().unwrap();
            let _ = b;
            let t = dit.rope_tables(f, h, w).unwrap();
            let ec = rel_l2(&t.cos, &io["pipeline_rope_cos"]);
            let es = rel_l2(&t.sin, &io["pipeline_rope_sin"]);
            assert!(
                ec < 1e-6 && es < 1e-6,
                "{name}: rope tables {ec:.3e} {es:.3e}"
            );
            // Integer-grid tables passed in (as the released code builds them).
            let p = dit.config().patch_size;
            let r = RopeTables::from_tensors(&io["rope_cos"], &io["rope_sin"], (f, h / p, w / p))
                .unwrap();
            inp.rope = Some(&r);
            let out = dit.forward(&inp).unwrap();
            let e = rel_l2(&out.video, &io["sample_integer_rope"]);
            println!("{name}: sample_integer_rope rel-L2 {e:.3e}");
            assert!(e <= tol, "{name} (integer rope): rel-L2 {e:.3e} > {tol}");
            // And the model's own integer mode builds the same tables.
            let mut cfg = dit.config().clone();
            cfg.rope_grid = videovla::models::transformer::RopeGrid::Integer;
            let own = RopeTables::new(
                cfg.attention_head_dim,
                (f, h / p, w / p),
                cfg.rope_grid,
                (1, 1),
                &dev,
            )
            .unwrap();
            assert!(rel_l2(&own.cos, &io["rope_cos"]) < 1e-6);
            assert!(rel_l2(&own.sin, &io["rope_sin"]) < 1e-6);
        }
        assert!(out.action.is_none());
    }
}

#[test]
fn sharded_diffusers_checkpoint_loads_and_matches() {
    let dev = common::device();
    let m = manifest("transformer");
    let sharded = fixture("transformer").join(m["sharded"].as_str().unwrap());
    let single_name = m["sharded"]
        .as_str()
        .unwrap()
        .trim_end_matches("_sharded")
        .to_string();
    let io = load_tensors(
        &fixture("transformer")
            .join(&single_name)
            .join("io.safetensors"),
    );
    let dit = load(&sharded, &LoadOptions::default(), DType::F32, &dev).unwrap();
    let out = dit
        .forward(&DitInputs::new(
            &io["hidden_states"],
            &io["encoder_hidden_states"],
            &io["timestep"],
        ))
        .unwrap();
    assert!(rel_l2(&out.video, &io["sample"]) <= TOL);
}

#[test]
fn component_cli_diffusers_semantics() {
    let dir = tempfile::tempdir().unwrap();
    let c = &manifest("transformer")["cases"]["t2v_rope_s0"];
    let model = fixture("transformer").join(c["model"].as_str().unwrap());
    let io = load_tensors(&fixture("transformer").join(c["io"].as_str().unwrap()));
    let inp = dir.path().join("in.safetensors");
    let outp = dir.path().join("out.safetensors");
    let pick: std::collections::HashMap<String, Tensor> = [
        "hidden_states",
        "encoder_hidden_states",
        "timestep",
        "rope_cos",
        "rope_sin",
    ]
    .iter()
    .map(|k| (k.to_string(), io[*k].clone()))
    .collect();
    candle_core::safetensors::save(&pick, &inp).unwrap();
    let o = common::videovla(&[
        "component",
        "transformer",
        "--model",
        model.to_str().unwrap(),
        "--input",
        inp.to_str().unwrap(),
        "--output",
        outp.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let got = load_tensors(&outp);
    let e = rel_l2(&got["sample"], &io["sample_integer_rope"]);
    assert!(e <= TOL, "cli rel-L2 {e:.3e}");
}

fn release_opts() -> LoadOptions {
    LoadOptions {
        sat_config: Some(fixture("transformer_release").join("sat_config.json")),
        ..Default::default()
    }
}

#[test]
fn released_sat_dit_parity_video_and_action() {
    let dev = common::device();
    for (name, c) in cases("transformer_release") {
        let ckpt = fixture("transformer_release").join(c["checkpoint"].as_str().unwrap());
        let io = load_tensors(&fixture("transformer_release").join(c["io"].as_str().unwrap()));
        let insp = videovla::checkpoint::inspect(&ckpt).unwrap();
        assert_eq!(insp.num_params() as u64, c["num_params"].as_u64().unwrap());
        let dit = load(&ckpt, &release_opts(), DType::F32, &dev).unwrap();
        let mut inp = DitInputs::new(
            &io["noisy_latents"],
            &io["encoder_hidden_states"],
            &io["timestep"],
        );
        inp.image_latents = Some(&io["image_latents"]);
        inp.actions = Some(&io["noisy_actions"]);
        inp.robot_ids = Some(&io["robot_ids"]);
        let out = dit.forward(&inp).unwrap();
        let ev = rel_l2(&out.video, &io["video_pred"]);
        let ea = rel_l2(out.action.as_ref().unwrap(), &io["action_pred"]);
        println!("{name}: video rel-L2 {ev:.3e}, action rel-L2 {ea:.3e}");
        assert!(
            ev <= TOL && ea <= TOL,
            "{name}: video {ev:.3e}, action {ea:.3e}"
        );
        // The robot id matters (a different id changes only the action path's inputs).
        let other = Tensor::new(&[0u32, 1], &dev).unwrap();
        inp.robot_ids = Some(&other);
        let o2 = dit.forward(&inp).unwrap();
        assert!(rel_l2(o2.action.as_ref().unwrap(), &io["action_pred"]) > 1e-3);
    }
}

#[test]
fn sat_checkpoint_without_config_names_the_grid_problem() {
    let c = &manifest("transformer_release")["cases"]["s0"];
    let ckpt = fixture("transformer_release").join(c["checkpoint"].as_str().unwrap());
    let e = load(
        &ckpt,
        &LoadOptions::default(),
        DType::F32,
        &common::device(),
    )
    .expect_err("must fail without the grid")
    .to_string();
    assert!(
        e.contains("pos_embedding") && e.contains("--sat-config"),
        "{e}"
    );
}

#[test]
fn component_dit_cli_on_sat_dir() {
    let dir = tempfile::tempdir().unwrap();
    let c = &manifest("transformer_release")["cases"]["s1"];
    let ckpt = fixture("transformer_release").join(c["checkpoint"].as_str().unwrap());
    let io_path = fixture("transformer_release").join(c["io"].as_str().unwrap());
    let outp = dir.path().join("out.safetensors");
    let cfg = fixture("transformer_release").join("sat_config.json");
    let o = common::videovla(&[
        "component",
        "dit",
        "--model",
        ckpt.to_str().unwrap(),
        "--sat-config",
        cfg.to_str().unwrap(),
        "--input",
        io_path.to_str().unwrap(),
        "--output",
        outp.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let io = load_tensors(&io_path);
    let got = load_tensors(&outp);
    assert!(rel_l2(&got["video_pred"], &io["video_pred"]) <= TOL);
    assert!(rel_l2(&got["action_pred"], &io["action_pred"]) <= TOL);
}

#[test]
fn missing_extra_and_misshaped_keys_fail_together() {
    let dev = common::device();
    let c = &manifest("transformer")["cases"]["i2v_learned_s0"];
    let src = fixture("transformer").join(c["model"].as_str().unwrap());
    let mut t = load_tensors(&src.join("diffusion_pytorch_model.safetensors"));
    t.remove("transformer_blocks.1.attn1.to_k.bias").unwrap();
    t.insert(
        "transformer_blocks.0.attn1.extra.weight".into(),
        Tensor::zeros(3, DType::F32, &dev).unwrap(),
    );
    t.insert(
        "proj_out.bias".into(),
        Tensor::zeros(5, DType::F32, &dev).unwrap(),
    );
    let dir = tempfile::tempdir().unwrap();
    std::fs::copy(src.join("config.json"), dir.path().join("config.json")).unwrap();
    candle_core::safetensors::save(&t, dir.path().join("diffusion_pytorch_model.safetensors"))
        .unwrap();
    let e = load(dir.path(), &LoadOptions::default(), DType::F32, &dev)
        .expect_err("must fail")
        .to_string();
    for needle in [
        "transformer_blocks.1.attn1.to_k.bias",
        "transformer_blocks.0.attn1.extra.weight",
        "proj_out.bias (expected [16], found [5])",
    ] {
        assert!(e.contains(needle), "`{needle}` not in: {e}");
    }
}

#[test]
fn sat_pickles_bf16_with_and_without_module_wrapper_load() {
    let dev = common::device();
    let m = manifest("transformer_release");
    let with =
        fixture("transformer_release").join(m["cases"]["s0"]["checkpoint"].as_str().unwrap());
    let flat = fixture("transformer_release")
        .join(m["cases"]["s1"]["checkpoint"].as_str().unwrap())
        .join("1")
        .join("mp_rank_00_model_states.pt");
    for (p, case) in [(with, "s0"), (flat, "s1")] {
        let info = videovla::checkpoint::read_pickle_tensors(&p).unwrap();
        assert!(info.iter().all(|t| t.dtype == "BF16"), "{}", p.display());
        let io = load_tensors(
            &fixture("transformer_release").join(m["cases"][case]["io"].as_str().unwrap()),
        );
        for dt in [DType::F32, DType::BF16] {
            let dit = load(&p, &release_opts(), dt, &dev).unwrap();
            assert_eq!(dit.dtype(), dt);
            let mut inp = DitInputs::new(
                &io["noisy_latents"],
                &io["encoder_hidden_states"],
                &io["timestep"],
            );
            inp.image_latents = Some(&io["image_latents"]);
            inp.actions = Some(&io["noisy_actions"]);
            inp.robot_ids = Some(&io["robot_ids"]);
            let out = dit.forward(&inp).unwrap();
            let ev = rel_l2(&out.video, &io["video_pred"]);
            let ea = rel_l2(out.action.as_ref().unwrap(), &io["action_pred"]);
            println!("{case} {dt:?}: video rel-L2 {ev:.3e}, action {ea:.3e}");
            // bf16 compute against the f32 reference: coarse agreement only.
            let tol = if dt == DType::F32 { TOL } else { 0.05 };
            assert!(ev <= tol && ea <= tol, "{case} {dt:?}: {ev:.3e} {ea:.3e}");
        }
    }
}

#[test]
fn diffusers_backbone_into_videovla_with_fresh_action_params() {
    let dev = common::device();
    let c = &manifest("transformer")["cases"]["i2v_learned_s0"];
    let dir = fixture("transformer").join(c["model"].as_str().unwrap());
    let mut cfg: videovla::models::transformer::TransformerConfig =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    cfg.num_action_tokens = 6;
    let mut opts = LoadOptions {
        config: Some(cfg),
        ..Default::default()
    };
    let e = load(&dir, &opts, DType::F32, &dev)
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("action_proj.weight") && e.contains("missing"),
        "{e}"
    );
    opts.allow_missing = vec!["action".into()];
    let dit = load(&dir, &opts, DType::F32, &dev).unwrap();
    let io = load_tensors(&fixture("transformer").join(c["io"].as_str().unwrap()));
    let x = io["hidden_states"].narrow(2, 0, 4).unwrap();
    let img = io["hidden_states"].narrow(2, 4, 4).unwrap();
    let a = Tensor::zeros((2, 6, 7), DType::F32, &dev).unwrap();
    let mut inp = DitInputs::new(&x, &io["encoder_hidden_states"], &io["timestep"]);
    inp.image_latents = Some(&img);
    inp.actions = Some(&a);
    let out = dit.forward(&inp).unwrap();
    assert_eq!(out.action.unwrap().dims(), &[2, 6, 7]);
}

/// Real 5B shapes of the released layout (`configs/videovla-5b.json`), as a sparse file.
fn synthetic_5b(dir: &std::path::Path) -> std::path::PathBuf {
    use videovla::models::transformer::synthetic::{sat_shapes, write_sparse_safetensors};
    let cfg = videovla::config::Config::load("videovla-5b", &[])
        .unwrap()
        .model;
    let p = dir.join("videovla-5b-sat-synthetic.safetensors");
    write_sparse_safetensors(&p, &sat_shapes(&cfg), "BF16").unwrap();
    p
}

#[test]
fn inspect_reports_5_59b_for_the_released_layout() {
    let dir = tempfile::tempdir().unwrap();
    let p = synthetic_5b(dir.path());
    let i = videovla::checkpoint::inspect(&p).unwrap();
    assert_eq!(i.format, videovla::checkpoint::Format::SatVideoVla);
    // PyTorch's sum(p.numel()) over the released DiT (the RoPE tables are buffers).
    assert_eq!(i.num_params(), 5_585_123_911);
    assert_eq!(i.num_buffer_elements(), 2 * 3328 * 64);
    let o = common::videovla(&["inspect", p.to_str().unwrap()]);
    let out = common::stdout(&o);
    assert!(o.status.success() && out.contains("5.585 B"), "{out}");
}

fn peak_rss_kib() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .unwrap_or_default()
        .lines()
        .find_map(|l| l.strip_prefix("VmHWM:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .unwrap_or(0)
}

/// ~11.2 GB of RAM: run by hand with
/// `cargo test --release --test transformer_parity -- --ignored synthetic_5b --nocapture`.
#[test]
#[ignore]
fn synthetic_5b_loads_in_bf16_with_peak_rss() {
    let dir = tempfile::tempdir().unwrap();
    let p = synthetic_5b(dir.path());
    let before = peak_rss_kib();
    let t0 = std::time::Instant::now();
    let dit = load(&p, &LoadOptions::default(), DType::BF16, &common::device()).unwrap();
    let secs = t0.elapsed().as_secs_f64();
    let peak = peak_rss_kib();
    let cfg = dit.config();
    assert_eq!(
        (cfg.num_layers, cfg.inner_dim(), cfg.num_action_tokens),
        (42, 3072, 6)
    );
    let weights_gib = 5_585_123_911f64 * 2.0 / (1u64 << 30) as f64;
    println!(
        "synthetic 5B (SAT layout, bf16): loaded in {secs:.1} s; peak RSS {:.2} GiB (before {:.2} GiB; bf16 weights {weights_gib:.2} GiB)",
        peak as f64 / (1u64 << 20) as f64,
        before as f64 / (1u64 << 20) as f64
    );
    assert!((peak as f64 / (1u64 << 20) as f64) < weights_gib * 1.25);
}

#[test]
fn learned_pos_embedding_resampling_matches_torch_trilinear() {
    use videovla::models::transformer::load::resample_pos_embedding;
    let r = &manifest("transformer")["resample"];
    let t = load_tensors(&fixture("transformer").join(r["file"].as_str().unwrap()));
    let g = |k: &str| -> (usize, usize, usize) {
        let v: Vec<usize> = r[k]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_u64().unwrap() as usize)
            .collect();
        (v[0], v[1], v[2])
    };
    let l = r["text_len"].as_u64().unwrap() as usize;
    for (name, grid) in [("down", "down_grid"), ("up", "up_grid")] {
        let got = resample_pos_embedding(&t["src"], l, g("src_grid"), g(grid)).unwrap();
        let e = rel_l2(&got, &t[name]);
        assert!(e < 1e-6, "{name}: rel-L2 {e:.3e}");
    }
    // Same grid: identity.
    let same = resample_pos_embedding(&t["src"], l, g("src_grid"), g("src_grid")).unwrap();
    assert!(rel_l2(&same, &t["src"]) < 1e-7);
}

#[test]
fn diffusers_learned_pos_embedding_is_resampled_to_a_new_grid() {
    let dev = common::device();
    let c = &manifest("transformer")["cases"]["i2v_learned_s0"];
    let dir = fixture("transformer").join(c["model"].as_str().unwrap());
    let mut cfg: videovla::models::transformer::TransformerConfig =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    cfg.sample_width = 12; // 4x4 -> 4x6 patches
    cfg.num_action_tokens = 6;
    let opts = LoadOptions {
        config: Some(cfg),
        allow_missing: vec!["action".into()],
        ..Default::default()
    };
    let dit = load(&dir, &opts, DType::F32, &dev).unwrap();
    let r = |s: &[usize]| Tensor::randn(0f32, 1.0, s, &dev).unwrap();
    let (x, img, txt) = (r(&[1, 3, 4, 8, 12]), r(&[1, 3, 4, 8, 12]), r(&[1, 16, 24]));
    let (t, a) = (Tensor::new(&[5f32], &dev).unwrap(), r(&[1, 6, 7]));
    let mut inp = DitInputs::new(&x, &txt, &t);
    inp.image_latents = Some(&img);
    inp.actions = Some(&a);
    assert_eq!(dit.forward(&inp).unwrap().video.dims(), &[1, 3, 4, 8, 12]);
}

/// Informal timing of one DiT forward: `VIDEOVLA_BENCH_DIT=DIR` (a diffusers transformer dir
/// with `in.safetensors` beside `model/`), run with `--ignored bench_dit --nocapture`.
#[test]
#[ignore]
fn bench_dit_forward() {
    let Ok(dir) = std::env::var("VIDEOVLA_BENCH_DIT") else {
        return;
    };
    let dir = std::path::PathBuf::from(dir);
    let dev = common::device();
    let dit = load(
        &dir.join("model"),
        &LoadOptions::default(),
        DType::F32,
        &dev,
    )
    .unwrap();
    let io = load_tensors(&dir.join("in.safetensors"));
    let inp = DitInputs::new(
        &io["hidden_states"],
        &io["encoder_hidden_states"],
        &io["timestep"],
    );
    dit.forward(&inp).unwrap();
    let mut ts: Vec<f64> = (0..3)
        .map(|_| {
            let t0 = std::time::Instant::now();
            dit.forward(&inp).unwrap();
            t0.elapsed().as_secs_f64()
        })
        .collect();
    ts.sort_by(|a, b| a.partial_cmp(b).unwrap());
    println!("videovla {:.3}", ts[1]);
}

/// A 2B-style model (3D sin-cos positional embedding, no RoPE) at latent grids other than its
/// config's: diffusers `CogVideoXPatchEmbed` recomputes the table for the input grid, and so do we.
/// All grids run through one loaded model, in turn and then again (tables cached per grid).
#[test]
fn diffusers_sincos_model_at_other_latent_grids() {
    let dev = common::device();
    let m = manifest("transformer_sincos");
    let dit = load(
        &fixture("transformer_sincos").join(m["model"].as_str().unwrap()),
        &LoadOptions::default(),
        DType::F32,
        &dev,
    )
    .unwrap();
    let cfg = dit.config();
    assert!(!cfg.use_rotary_positional_embeddings && !cfg.use_learned_positional_embeddings);
    let cs = cases("transformer_sincos");
    assert!(
        cs.len() >= 4,
        "expected wide, tall_short, more_frames and native"
    );
    for round in 0..2 {
        for (name, c) in &cs {
            let io = load_tensors(&fixture("transformer_sincos").join(c["io"].as_str().unwrap()));
            let (_, f, _, h, w) = io["hidden_states"].dims5().unwrap();
            let grid: Vec<usize> = c["latent_grid"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() as usize)
                .collect();
            assert_eq!(grid, [f, h, w], "{name}");
            let out = dit
                .forward(&DitInputs::new(
                    &io["hidden_states"],
                    &io["encoder_hidden_states"],
                    &io["timestep"],
                ))
                .unwrap_or_else(|e| panic!("{name}: {e}"));
            let e = rel_l2(&out.video, &io["sample"]);
            println!("{name} (round {round}): sample rel-L2 {e:.3e}");
            assert!(e <= TOL, "{name}: rel-L2 {e:.3e} > {TOL}");
        }
    }
}

/// diffusers refuses another resolution for a learned positional embedding (5B I2V); so do we,
/// saying what the embedding covers and what the input is.
#[test]
fn learned_pos_embedding_at_another_resolution_names_expected_and_found() {
    let dev = common::device();
    let c = &manifest("transformer")["cases"]["i2v_learned_s0"];
    let dit = load(
        &fixture("transformer").join(c["model"].as_str().unwrap()),
        &LoadOptions::default(),
        DType::F32,
        &dev,
    )
    .unwrap();
    let r = |s: &[usize]| Tensor::randn(0f32, 1.0, s, &dev).unwrap();
    let (txt, t) = (r(&[1, 16, 24]), Tensor::new(&[5f32], &dev).unwrap());
    let x = r(&[1, 3, 8, 8, 12]);
    let e = dit
        .forward(&DitInputs::new(&x, &txt, &t))
        .expect_err("learned embeddings cannot change resolution")
        .to_string();
    assert!(
        e.contains("pos_embedding") && e.contains("8x8") && e.contains("8x12"),
        "{e}"
    );
    let x = r(&[1, 4, 8, 8, 8]);
    let e = dit
        .forward(&DitInputs::new(&x, &txt, &t))
        .expect_err("more frames than the learned embedding covers")
        .to_string();
    assert!(
        e.contains("up to 3 frames") && e.contains("4 frames"),
        "{e}"
    );
}

/// One asynchronous-noising training step (`TimestepSync::Async`) through `TrainingObjective::step`
/// and the pipeline's `DitDenoiser` (which passes the action timestep) on a random tiny model:
/// finite loss and gradients, including the shared adaLN linear and the action head's.
#[test]
fn async_training_step_has_finite_loss_and_grads() {
    use candle_nn::{Init, VarBuilder, VarMap};
    use videovla::diffusion::{NoiseSource, TimestepSync, TrainingObjective};
    use videovla::models::transformer::{
        expected_shapes, RopeGrid, Transformer, TransformerConfig,
    };
    let dev = common::device();
    let cfg = TransformerConfig {
        num_attention_heads: 2,
        attention_head_dim: 16,
        in_channels: 8,
        out_channels: 4,
        time_embed_dim: 16,
        text_embed_dim: 12,
        num_layers: 2,
        sample_width: 8,
        sample_height: 8,
        sample_frames: 9,
        max_text_seq_length: 5,
        use_rotary_positional_embeddings: true,
        use_learned_positional_embeddings: true,
        num_action_tokens: 6,
        rope_grid: RopeGrid::Integer,
        ..Default::default()
    };
    let vm = VarMap::new();
    for (name, shape) in expected_shapes(&cfg) {
        let init = Init::Randn {
            mean: 0.0,
            stdev: 0.3,
        };
        vm.get(shape.as_slice(), &name, init, DType::F32, &dev)
            .unwrap();
    }
    let m = Transformer::new(&cfg, VarBuilder::from_varmap(&vm, DType::F32, &dev)).unwrap();
    let r = |s: &[usize]| Tensor::randn(0f32, 1.0, s, &dev).unwrap();
    let (x, img, txt, a) = (
        r(&[1, 3, 4, 8, 8]),
        r(&[1, 3, 4, 8, 8]),
        r(&[1, 5, 12]),
        r(&[1, 6, 7]),
    );
    let ids = Tensor::new(&[7u32], &dev).unwrap();
    let mut den = videovla::pipeline::DitDenoiser::new(&m, &txt, &img, &ids, None, None).unwrap();
    let mut obj =
        TrainingObjective::from_config(&videovla::config::DiffusionSection::default()).unwrap();
    obj.sync = TimestepSync::Async;
    let mut noise = NoiseSource::seeded(7);
    let (l, nb) = obj.step(&mut den, &x, &a, &mut noise).unwrap();
    assert_ne!(
        nb.video_timesteps, nb.action_timesteps,
        "seed 7 draws equal t"
    );
    let total = l.total.to_scalar::<f32>().unwrap();
    assert!(total.is_finite() && total > 0.0, "loss {total}");
    let g = l.total.backward().unwrap();
    let data = vm.data().lock().unwrap();
    for name in [
        "transformer_blocks.0.norm1.linear.weight",
        "transformer_blocks.1.norm2.linear.weight",
        "action_norm_out.linear.weight",
        "time_embedding.linear_1.weight",
    ] {
        let gr = g
            .get(data[name].as_tensor())
            .unwrap_or_else(|| panic!("no grad for {name}"));
        let s = gr
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(s.is_finite() && s > 0.0, "{name}: grad |sum| {s}");
    }
}
