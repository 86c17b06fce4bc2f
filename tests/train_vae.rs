//! VAE training: one step's gradients through the inference model's layers (fused CPU kernels
//! included) equal central finite differences of the loss; `videovla train-vae` resumes bit for
//! bit after a stop, writes a diffusers `vae/` that loads as `AutoencoderKLCogVideoX`, and its
//! held-out PSNR rises as it trains.

use candle_core::{DType, Device, Tensor};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use videovla::models::vae::{AutoencoderKLCogVideoX, VaeConfig};
use videovla::train::checkpoint::{FaultHook, SavePoint};
use videovla::train::vae::loss::vae_loss;
use videovla::train::vae::params::{scratch_state, VaeParams};
use videovla::train::vae::plot::read_vae_metrics;
use videovla::train::vae::{train_vae, ReconLoss, TrainPart, VaeTrainConfig, VaeTrainOptions};
use videovla::util::rng::Rng;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The real block structure (causal 3D convs, temporal x4, spatial x8) at 8 channels.
fn tiny_vae() -> VaeConfig {
    serde_json::from_str(
        r#"{"block_out_channels":[8,8,8,8],"norm_num_groups":4,"latent_channels":4,"layers_per_block":1}"#,
    )
    .unwrap()
}

/// Directional derivatives of the loss along a seeded direction `v` of each named parameter
/// (half random, half the gradient's; scaled to the parameter's RMS): autograd `<∇L, v>` of the f32 CPU model (fused kernels
/// gated, the training conv op) against the central difference `(L(θ+εv) − L(θ−εv)) / 2ε` of
/// the same weights run in f64 (candle's generic ops).
///
/// Tolerance: ε = 1e-3 moves each weight by ~0.1%, so the truncation error O(ε² · third derivative) is
/// ~1e-6 relative; the f64 evaluations still round in f32 inside GroupNorm (computed in f32
/// whatever the dtype), ~1e-8 on a loss of ~0.3, i.e. ~1e-5 absolute on the quotient; the f32
/// gradient itself carries ~1e-5 relative rounding. The bound `1e-2 · |ad| + 1e-4` sits well
/// above all three, while a missing gradient (a cut graph: no entry, or zeros upstream of the
/// cut) misses it entirely.
#[test]
fn gradients_match_finite_differences() {
    let dev = Device::Cpu;
    let cfg = tiny_vae();
    let params =
        VaeParams::new(&cfg, scratch_state(&cfg, 3).unwrap(), TrainPart::Full, &dev).unwrap();
    // 17 frames at 16x16: two encoder chunks (8 + 9 frames) and three decoder chunks, so the
    // causal conv caches carry gradients too.
    let mut rng = Rng::new(17);
    let mut draw = |dims: &[usize], f: &mut dyn FnMut(&mut Rng) -> f64| -> Tensor {
        let n = dims.iter().product::<usize>();
        let v: Vec<f32> = (0..n).map(|_| f(&mut rng) as f32).collect();
        Tensor::from_vec(v, dims, &dev).unwrap()
    };
    let x = draw(&[1, 3, 17, 16, 16], &mut |r| 2.0 * r.uniform() - 1.0);
    let kl_weight = 1e-2;
    let x64 = x.to_dtype(DType::F64).unwrap();
    let loss = |p: &VaeParams| -> f64 {
        let sd = p.state_dict().unwrap();
        let vb = candle_nn::VarBuilder::from_tensors(sd, DType::F64, &dev);
        let vae = AutoencoderKLCogVideoX::new(&cfg, vb).unwrap();
        let l = vae_loss(&vae, &x64, ReconLoss::L2, kl_weight, 11).unwrap();
        l.total
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap()
    };
    let vae = params.model().unwrap();
    let l = vae_loss(&vae, &x, ReconLoss::L2, kl_weight, 11).unwrap();
    let grads = l.total.backward().unwrap();
    drop(vae);
    let names = [
        "encoder.conv_in.conv.weight",
        "encoder.down_blocks.0.resnets.0.norm1.weight",
        "encoder.down_blocks.0.downsamplers.0.conv.weight",
        "encoder.mid_block.resnets.1.conv2.conv.weight",
        "encoder.conv_out.conv.bias",
        "decoder.conv_in.conv.weight",
        "decoder.mid_block.resnets.0.norm1.conv_y.conv.weight",
        "decoder.up_blocks.0.upsamplers.0.conv.weight",
        "decoder.up_blocks.3.resnets.1.norm2.norm_layer.weight",
        "decoder.conv_out.conv.weight",
    ];
    let eps = 1e-3;
    let vars = params.trainable();
    let mut report = Vec::new();
    for (i, name) in names.iter().enumerate() {
        let (_, var) = vars
            .iter()
            .find(|(n, _)| n == name)
            .unwrap_or_else(|| panic!("no parameter {name}"));
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient (the graph is cut)"));
        let rms = |t: &Tensor| -> f64 {
            let m = t
                .sqr()
                .unwrap()
                .mean_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            f64::from(m).sqrt()
        };
        // Half random, half along the gradient: a purely random direction can be nearly
        // orthogonal to the gradient, leaving a derivative below the finite difference's noise.
        let r = draw(var.dims(), &mut |r| r.normal());
        let v = ((&r / rms(&r)).unwrap() + (g / rms(g)).unwrap()).unwrap();
        // Zero-initialised parameters (norm biases) move on the scale of 1e-2.
        let scale = rms(var.as_tensor()).max(1e-2) / rms(&v);
        let v = (v * scale).unwrap();
        let ad = (g * &v)
            .unwrap()
            .sum_all()
            .unwrap()
            .to_dtype(DType::F64)
            .unwrap()
            .to_scalar::<f64>()
            .unwrap();
        let orig = var.as_tensor().copy().unwrap();
        var.set(&(&orig + (&v * eps).unwrap()).unwrap()).unwrap();
        let lp = loss(&params);
        var.set(&(&orig - (&v * eps).unwrap()).unwrap()).unwrap();
        let lm = loss(&params);
        var.set(&orig).unwrap();
        let fd = (lp - lm) / (2.0 * eps);
        report.push(format!(
            "{i} {name}: autograd {ad:.6e}, finite difference {fd:.6e}"
        ));
        assert!(
            ad.abs() > 1e-5,
            "{name}: a vanishing directional derivative tests nothing\n{}",
            report.join("\n")
        );
        assert!(
            (ad - fd).abs() <= 1e-2 * ad.abs() + 1e-4,
            "{name}: gradient does not match the finite difference\n{}",
            report.join("\n")
        );
    }
}

/// The demo VAE recipe at seconds' size: 9-frame 16x16 clips, the tiny architecture, 4 steps.
fn sets(run_steps: usize) -> Vec<String> {
    vec![
        format!(
            "data.root={:?}",
            root().join("assets/demo-data").display().to_string()
        ),
        format!("vae={}", serde_json::to_string(&tiny_vae()).unwrap()),
        "data.frames=9".into(),
        "data.height=16".into(),
        "data.width=16".into(),
        "validation.max_clips=3".into(),
        "validation.every=2".into(),
        format!("max_steps={run_steps}"),
        "checkpoint.every=2".into(),
        "checkpoint.keep_last=0".into(),
        "log_every=1".into(),
        "batch_size=2".into(),
        "grad_accum=2".into(),
        "schedule.warmup_steps=1".into(),
        "optimizer.lr=0.003".into(),
    ]
}

fn train_here(
    run: &Path,
    resume: bool,
    fail_at: Option<usize>,
) -> videovla::Result<videovla::train::vae::VaeTrainSummary> {
    let recipe = VaeTrainConfig::load("demo-vae", &sets(4)).unwrap();
    let fault = fail_at.map(|step| {
        let f: FaultHook = Arc::new(move |s, p| {
            if (s, p) == (step, SavePoint::Published) {
                Err(videovla::Error::msg("injected stop"))
            } else {
                Ok(())
            }
        });
        f
    });
    let o = VaeTrainOptions {
        run_dir: run.to_path_buf(),
        resume,
        device: Device::Cpu,
        progress: false,
        fault,
    };
    train_vae(recipe, &[], &o)
}

fn metrics(run: &Path) -> String {
    let (t, v) = read_vae_metrics(&run.join("metrics.jsonl")).unwrap();
    // Wall-clock fields differ between runs; everything else must not.
    let t: Vec<_> = t
        .iter()
        .map(|r| (r.step, r.loss, r.recon_loss, r.kl, r.lr, r.grad_norm))
        .collect();
    let v: Vec<_> = v.iter().map(|r| (r.step, r.psnr, r.val_loss)).collect();
    format!("{t:?}\n{v:?}")
}

#[test]
fn resume_reproduces_the_uninterrupted_run_and_writes_a_loadable_vae() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tmp.path().join("a");
    let s = train_here(&a, false, None).unwrap();
    assert_eq!(s.steps, 4);
    let b = tmp.path().join("b");
    let e = train_here(&b, false, Some(2)).unwrap_err().to_string();
    assert!(e.contains("injected stop"), "{e}");
    let sb = train_here(&b, true, None).unwrap();
    assert_eq!(sb.steps, 4);
    assert_eq!(metrics(&a), metrics(&b), "resumed metrics differ");
    let w = |run: &Path| {
        std::fs::read(run.join("step-4/vae/diffusion_pytorch_model.safetensors")).unwrap()
    };
    assert!(w(&a) == w(&b), "resumed weights differ");
    let opt = |run: &Path| std::fs::read(run.join("step-4/optimizer.safetensors")).unwrap();
    assert!(opt(&a) == opt(&b), "resumed optimizer state differs");
    // The checkpoint is a diffusers VAE directory every command loads.
    let vae = AutoencoderKLCogVideoX::load(&s.vae_dir, DType::F32, &Device::Cpu).unwrap();
    assert_eq!(vae.cfg.block_out_channels, vec![8, 8, 8, 8]);
    let names = videovla::checkpoint::read_safetensors_header(
        &s.vae_dir.join("diffusion_pytorch_model.safetensors"),
    )
    .unwrap();
    assert!(names
        .iter()
        .any(|m| m.name == "decoder.conv_out.conv.weight"));
    assert!(a.join("loss.png").is_file() && a.join("psnr.png").is_file());
    // Training lifts the held-out reconstruction above the initial weights'.
    let (first, last) = (s.first_val.unwrap(), s.last_val.unwrap());
    assert_eq!((first.step, last.step, last.clips), (0, 4, 3));
    assert!(
        last.psnr > first.psnr + 0.3,
        "PSNR {} dB -> {} dB",
        first.psnr,
        last.psnr
    );
}

#[test]
fn decoder_only_fine_tuning_keeps_the_encoder() {
    let tmp = tempfile::tempdir().unwrap();
    let a = tmp.path().join("a");
    let s = train_here(&a, false, None).unwrap();
    let init = s.vae_dir.display().to_string();
    let mut set = sets(2);
    set.retain(|s| !s.starts_with("vae="));
    set.push("vae=null".into());
    set.push(format!("init={init:?}"));
    set.push("train=\"decoder\"".into());
    let r = VaeTrainConfig::load("demo-vae", &set).unwrap();
    let o = VaeTrainOptions {
        run_dir: tmp.path().join("dec"),
        resume: false,
        device: Device::Cpu,
        progress: false,
        fault: None,
    };
    let d = train_vae(r, &[], &o).unwrap();
    assert!(d.frozen_params > 0 && d.trainable_params > 0);
    let load = |dir: &Path| videovla::train::vae::params::load_state(dir, &tiny_vae()).unwrap();
    let (before, after) = (load(&s.vae_dir), load(&d.vae_dir));
    let same = |k: &str| crate_max_diff(&before[k], &after[k]) == 0.0;
    assert!(same("encoder.conv_in.conv.weight"), "the encoder moved");
    assert!(
        !same("decoder.conv_out.conv.weight"),
        "the decoder did not train"
    );
}

fn crate_max_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}
