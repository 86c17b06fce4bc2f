//! Hostile input to the user-facing commands (`predict`, `imagine`, `inspect`, `convert`,
//! `motion-similarity`, `stats`, `train`): each must be a clear refusal (non-zero exit, a message
//! saying what was expected and what was found) or correct behaviour, never a silent success
//! with garbage, a panic or an unbounded allocation.

mod common;

use common::{asset, copy_dir, fixture, stderr, stdout, videovla};
use std::path::{Path, PathBuf};
use std::process::Output;

/// A copy of the tiny bundle at `dir/name`.
fn tiny_copy(dir: &Path, name: &str) -> PathBuf {
    let b = dir.join(name);
    copy_dir(&asset("tiny-videovla"), &b);
    b
}

/// Edits the `config.json` of a bundle.
fn edit_config(bundle: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = bundle.join("config.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
}

/// Rewrites one tensor of a bundle's `model.safetensors`.
fn edit_weight(
    bundle: &Path,
    name: &str,
    f: impl FnOnce(&candle_core::Tensor) -> candle_core::Tensor,
) {
    let p = bundle.join("model.safetensors");
    let mut t = common::load_tensors(&p);
    let new = f(&t[name]);
    t.insert(name.to_string(), new);
    candle_core::safetensors::save(&t, &p).unwrap();
}

fn predict(ckpt: &Path, extra: &[&str]) -> Output {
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
    ];
    args.extend_from_slice(extra);
    videovla(&args)
}

fn fails_with(out: &Output, needles: &[&str]) -> String {
    let err = stderr(out);
    assert!(!out.status.success(), "expected a failure; stderr: {err}");
    for n in needles {
        assert!(err.contains(n), "expected `{n}` in: {err}");
    }
    err
}

fn json_actions(out: &Output) -> Vec<Vec<f64>> {
    assert!(out.status.success(), "{}", stderr(out));
    let v: serde_json::Value = serde_json::from_str(stdout(out).trim()).unwrap();
    serde_json::from_value(v["actions"].clone()).unwrap()
}

#[test]
fn non_finite_sampler_options_are_refused_up_front() {
    let ckpt = asset("tiny-videovla");
    for bad in ["nan", "inf", "-inf", "-1"] {
        let out = predict(&ckpt, &[&format!("--cfg-scale={bad}"), "--json"]);
        fails_with(&out, &["--cfg-scale", "finite"]);
        assert!(stdout(&out).is_empty(), "{bad}: printed actions");
    }
    let out = predict(&ckpt, &["--eta=nan", "--sampler", "ddim"]);
    fails_with(&out, &["--eta"]);
}

#[test]
fn overflowing_guidance_is_an_error_naming_the_stage() {
    let out = predict(&asset("tiny-videovla"), &["--cfg-scale", "1e38", "--json"]);
    fails_with(&out, &["non-finite", "denoise"]);
    assert!(stdout(&out).is_empty());
}

#[test]
fn a_nan_weight_is_an_error_naming_the_stage() {
    let dir = tempfile::tempdir().unwrap();
    let b = tiny_copy(dir.path(), "nan");
    edit_weight(&b, "proj_out.bias", |t| (t * f64::NAN).unwrap());
    let out = predict(&b, &["--json"]);
    fails_with(&out, &["denoise, model call 1", "non-finite", "NaN"]);
    assert!(stdout(&out).is_empty());
    let o = dir.path().join("imagined");
    let out = videovla(&[
        "-q",
        "imagine",
        "--checkpoint",
        b.to_str().unwrap(),
        "--image",
        asset("observation.png").to_str().unwrap(),
        "--instruction",
        "x",
        "-o",
        o.to_str().unwrap(),
    ]);
    fails_with(&out, &["denoise", "non-finite"]);
    assert!(!o.exists(), "imagine left an output directory behind");
}

/// Multiplies every tensor of a safetensors file by NaN.
fn poison(file: &Path) {
    let t: std::collections::HashMap<String, candle_core::Tensor> = common::load_tensors(file)
        .into_iter()
        .map(|(k, v)| {
            let v = if v.dtype().is_float() {
                (v * f64::NAN).unwrap()
            } else {
                v
            };
            (k, v)
        })
        .collect();
    candle_core::safetensors::save(&t, file).unwrap();
}

#[test]
fn a_nan_text_encoder_or_vae_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let b = tiny_copy(dir.path(), "nan-t5");
    for e in std::fs::read_dir(b.join("text_encoder")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "safetensors") {
            poison(&p);
        }
    }
    fails_with(
        &predict(&b, &[]),
        &["text encoder (T5) output", "non-finite"],
    );
    let b = tiny_copy(dir.path(), "nan-vae");
    poison(&b.join("vae/diffusion_pytorch_model.safetensors"));
    fails_with(&predict(&b, &[]), &["VAE encode", "non-finite"]);
}

#[test]
fn integer_weights_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let b = tiny_copy(dir.path(), "int");
    edit_weight(&b, "proj_out.bias", |t| {
        t.to_dtype(candle_core::DType::I64).unwrap()
    });
    fails_with(
        &predict(&b, &[]),
        &["proj_out.bias", "floating point", "I64"],
    );
}

#[test]
fn unnorm_key_without_norm_stats_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let b = tiny_copy(dir.path(), "nostats");
    std::fs::remove_file(b.join("norm_stats.json")).unwrap();
    let out = predict(&b, &["--json"]);
    fails_with(&out, &["--unnorm-key", "norm_stats.json"]);
    assert!(stdout(&out).is_empty());
    // Present but unreadable (here: a directory) is an error too, not "no stats".
    std::fs::create_dir(b.join("norm_stats.json")).unwrap();
    fails_with(&predict(&b, &["--json"]), &["norm_stats.json"]);
}

#[test]
fn future_latents_and_execute_first_are_bounded() {
    let ckpt = asset("tiny-videovla");
    for n in ["0", "4", "100000", "18446744073709551615"] {
        let t0 = std::time::Instant::now();
        let out = predict(&ckpt, &["--future-latents", n]);
        fails_with(&out, &["--future-latents", "1..=3"]);
        assert!(
            t0.elapsed().as_secs() < 60,
            "{n}: refused only after the work"
        );
    }
    assert_eq!(
        json_actions(&predict(&ckpt, &["--future-latents", "2", "--json"])).len(),
        6
    );
    for n in ["0", "7", "99"] {
        fails_with(
            &predict(&ckpt, &["--execute-first", n]),
            &["--execute-first", "1..=6"],
        );
    }
}

#[test]
fn request_files_name_the_line_and_what_was_found() {
    let dir = tempfile::tempdir().unwrap();
    let img = asset("observation.png");
    let i = img.to_str().unwrap();
    let f = dir.path().join("r.jsonl");
    let ok = serde_json::json!({"image": i, "instruction": "go"}).to_string();
    let mut bytes = format!("{ok}\n").into_bytes();
    bytes.extend_from_slice(b"{\"image\": \"x.png\", \"instruction\": \"\xff\xfe\"}\n");
    std::fs::write(&f, &bytes).unwrap();
    let ckpt = asset("tiny-videovla");
    let c = ckpt.to_str().unwrap();
    let run = |f: &Path| {
        let f = f.to_str().unwrap();
        videovla(&[
            "predict",
            "--checkpoint",
            c,
            "--requests",
            f,
            "--unnorm-key",
            "bridge_orig",
        ])
    };
    fails_with(&run(&f), &["r.jsonl", "line 2", "byte offset", "UTF-8"]);
    let line = serde_json::json!({"image": i, "instruction": 12}).to_string();
    std::fs::write(&f, format!("{ok}\n{line}\n")).unwrap();
    let err = fails_with(
        &run(&f),
        &["line 2", "\"instruction\" must be a string, found 12"],
    );
    assert!(!err.contains("missing"), "{err}");
    let long = "x".repeat(2001);
    let out = videovla(&[
        "predict",
        "--checkpoint",
        c,
        "--image",
        i,
        "--instruction",
        &long,
    ]);
    fails_with(&out, &["2001 characters", "2000"]);
}

#[test]
fn control_characters_never_reach_the_terminal_raw() {
    let img = asset("observation.png");
    let out = videovla(&[
        "-q",
        "predict",
        "--checkpoint",
        asset("tiny-videovla").to_str().unwrap(),
        "--image",
        img.to_str().unwrap(),
        "--instruction",
        "pick \x1b[31mred\x1b[0m\r up",
        "--unnorm-key",
        "bridge_orig",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(!text.contains('\x1b') && !text.contains('\r'), "{text:?}");
    assert!(text.contains("\\u{1b}[31mred"), "{text}");
}

#[test]
fn truncated_jpeg_observations_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let img = image::open(asset("observation.png")).unwrap().to_rgb8();
    let full = dir.path().join("obs.jpg");
    img.save(&full).unwrap();
    let bytes = std::fs::read(&full).unwrap();
    let cut = dir.path().join("cut.jpg");
    std::fs::write(&cut, &bytes[..bytes.len() * 3 / 4]).unwrap();
    let ckpt = asset("tiny-videovla");
    let c = ckpt.to_str().unwrap();
    let run = |img: &Path| {
        videovla(&[
            "-q",
            "predict",
            "--checkpoint",
            c,
            "--image",
            img.to_str().unwrap(),
            "--instruction",
            "x",
            "--unnorm-key",
            "bridge_orig",
        ])
    };
    let out = run(&full);
    assert!(out.status.success(), "{}", stderr(&out));
    let out = run(&cut);
    fails_with(&out, &["cut.jpg", "truncated JPEG"]);
}

#[test]
fn imagine_checks_its_options_before_the_work() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = asset("tiny-videovla");
    let img = asset("observation.png");
    let o = dir.path().join("out");
    let base = [
        "-q",
        "imagine",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--image",
        img.to_str().unwrap(),
        "--instruction",
        "x",
        "-o",
        o.to_str().unwrap(),
    ];
    let run = |extra: &[&str]| {
        let mut a = base.to_vec();
        a.extend_from_slice(extra);
        videovla(&a)
    };
    for (extra, want) in [
        (vec!["--fps", "0"], "--fps 0"),
        (vec!["--fps", "nan"], "--fps NaN"),
        (vec!["--compare", "/no/such/video.mp4"], "--compare"),
    ] {
        let t0 = std::time::Instant::now();
        fails_with(&run(&extra), &[want]);
        assert!(
            !o.exists(),
            "{extra:?}: left a half-written {}",
            o.display()
        );
        assert!(t0.elapsed().as_secs() < 60);
    }
}

/// A training run directory as `videovla train --run-dir` lays it out: `step-N/` bundles and
/// `latest` naming the newest.
fn run_dir(dir: &Path, steps: &[&str], latest: &str) -> PathBuf {
    let run = dir.join("run");
    for s in steps {
        copy_dir(&asset("tiny-videovla"), &run.join(s));
        std::fs::write(run.join(s).join("trainer_state.json"), "{}").unwrap();
    }
    std::fs::create_dir_all(&run).unwrap();
    std::fs::write(run.join("latest"), format!("{latest}\n")).unwrap();
    run
}

#[test]
fn a_run_directory_is_a_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    let want = json_actions(&predict(&asset("tiny-videovla"), &["--json"]));
    let run = run_dir(dir.path(), &["step-1", "step-2"], "step-2");
    // step-1 differs, so picking the wrong step shows.
    edit_weight(&run.join("step-1"), "proj_out.bias", |t| (t + 1.0).unwrap());
    assert_eq!(json_actions(&predict(&run, &["--json"])), want);
    assert_eq!(
        json_actions(&predict(&run.join("latest"), &["--json"])),
        want
    );
    let out = videovla(&["inspect", "--json", run.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(&stdout(&out)).unwrap();
    assert!(v["path"].as_str().unwrap().ends_with("step-2"), "{v}");

    // `latest` names a step that is gone: the newest complete one is used.
    std::fs::remove_dir_all(run.join("step-2")).unwrap();
    std::fs::write(run.join("latest"), "step-2\n").unwrap();
    assert_ne!(json_actions(&predict(&run, &["--json"])), want);

    // No complete step: the error says what is there.
    std::fs::remove_dir_all(run.join("step-1")).unwrap();
    std::fs::create_dir_all(run.join("step-3")).unwrap();
    std::fs::write(run.join("step-3/optimizer.safetensors"), "").unwrap();
    fails_with(
        &predict(&run, &[]),
        &[
            "training run directory",
            "`latest` names `step-2`",
            "step-3 (optimizer.safetensors)",
        ],
    );
}

#[test]
fn config_sizes_are_checked_before_allocating() {
    let dir = tempfile::tempdir().unwrap();
    let b = tiny_copy(dir.path(), "huge");
    edit_config(&b, |v| v["model"]["sample_height"] = 1_000_000_000.into());
    let t0 = std::time::Instant::now();
    fails_with(
        &predict(&b, &[]),
        &["model.sample_height", "1000000000", "1..=1024"],
    );
    let out = videovla(&[
        "train",
        "--config",
        "demo",
        "--set",
        "config.model.sample_height=1000000",
        "--run-dir",
        dir.path().join("run").to_str().unwrap(),
    ]);
    fails_with(&out, &["model.sample_height", "1000000"]);
    assert!(t0.elapsed().as_secs() < 60);
}

#[test]
fn motion_similarity_sizes_are_bounded() {
    let dir = tempfile::tempdir().unwrap();
    let v = dir.path().join("frames");
    std::fs::create_dir_all(&v).unwrap();
    for i in 0..4 {
        image::RgbImage::from_pixel(40, 40, image::Rgb([i * 20, 0, 0]))
            .save(v.join(format!("{i:03}.png")))
            .unwrap();
    }
    let p = v.to_str().unwrap();
    for (flag, value, want) in [
        ("--size", "100000", "--size"),
        ("--frames", "10000000", "--frames"),
        ("--size", "18446744073709551615", "--size"),
    ] {
        let t0 = std::time::Instant::now();
        let out = videovla(&[
            "motion-similarity",
            "--imagined",
            p,
            "--executed",
            p,
            flag,
            value,
        ]);
        fails_with(&out, &[want, value]);
        assert!(t0.elapsed().as_secs() < 30, "{flag} {value}");
    }
}

/// A safetensors file whose header declares `shape` of F32 over `data` bytes.
fn safetensors_with_shape(path: &Path, shape: &[u64], data: usize) {
    let header = serde_json::json!({
        "w": {"dtype": "F32", "shape": shape, "data_offsets": [0, data]}
    })
    .to_string();
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend(std::iter::repeat_n(0u8, data));
    std::fs::write(path, bytes).unwrap();
}

#[test]
fn inspect_never_wraps_a_huge_shape() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("huge.safetensors");
    // 2^31 x 2^31 x 4 bytes = 2^64: wraps to 0 bytes in unchecked arithmetic.
    safetensors_with_shape(&p, &[1 << 31, 1 << 31], 0);
    let out = videovla(&["inspect", "--json", p.to_str().unwrap()]);
    fails_with(&out, &["huge.safetensors", "`w`", "overflows"]);
}

/// Byte range of the data of every stored zip entry, by name, from the central directory
/// (torch writes its local headers with data descriptors, sizes zero).
fn zip_entries(bytes: &[u8]) -> Vec<(String, std::ops::Range<usize>)> {
    let u16_at = |o: usize| u16::from_le_bytes([bytes[o], bytes[o + 1]]) as usize;
    let u32_at = |o: usize| u32::from_le_bytes(bytes[o..o + 4].try_into().unwrap()) as usize;
    let eocd = (0..bytes.len() - 3)
        .rev()
        .find(|&o| bytes[o..].starts_with(b"PK\x05\x06"))
        .expect("end of central directory");
    let (n, mut o) = (u16_at(eocd + 10), u32_at(eocd + 16));
    let mut out = Vec::new();
    for _ in 0..n {
        assert!(bytes[o..].starts_with(b"PK\x01\x02"));
        let size = u32_at(o + 20);
        let (nl, el, cl) = (u16_at(o + 28), u16_at(o + 30), u16_at(o + 32));
        let name = String::from_utf8_lossy(&bytes[o + 46..o + 46 + nl]).into_owned();
        let local = u32_at(o + 42);
        let start = local + 30 + u16_at(local + 26) + u16_at(local + 28);
        out.push((name, start..start + size));
        o += 46 + nl + el + cl;
    }
    out
}

#[test]
fn a_corrupted_torch_zip_entry_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let src = fixture("pipeline/dit_sat.pt");
    let convert = |pt: &Path, out: &str| {
        videovla(&[
            "-q",
            "convert",
            "--checkpoint",
            pt.to_str().unwrap(),
            "--config",
            "tiny",
            "-o",
            dir.path().join(out).to_str().unwrap(),
        ])
    };
    let ok = convert(&src, "ok");
    assert!(ok.status.success(), "{}", stderr(&ok));
    let mut bytes = std::fs::read(&src).unwrap();
    let (name, range) = zip_entries(&bytes)
        .into_iter()
        .filter(|(n, _)| n.contains("/data/"))
        .max_by_key(|(_, r)| r.len())
        .expect("a tensor storage entry");
    assert!(range.len() > 256, "{name}: {range:?}");
    let mid = range.start + range.len() / 2;
    for b in &mut bytes[mid..mid + 64] {
        *b ^= 0x5A;
    }
    let bad = dir.path().join("flipped.pt");
    std::fs::write(&bad, &bytes).unwrap();
    fails_with(
        &convert(&bad, "bad"),
        &["flipped.pt", &name, "CRC-32 mismatch"],
    );
    assert!(!dir.path().join("bad/model.safetensors").exists());
}

#[test]
fn stats_skips_corrupt_records_and_refuses_a_directory_output() {
    let m = common::manifest("rlds");
    let d = &m["datasets"]["fractal20220817_data"];
    let c = &d["corrupt"];
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    copy_dir(&fixture("rlds").join(d["dir"].as_str().unwrap()), &data);
    let shard = data.join(c["shard"].as_str().unwrap());
    let mut bytes = std::fs::read(&shard).unwrap();
    bytes[c["flip_byte_at"].as_u64().unwrap() as usize] ^= 1;
    std::fs::write(&shard, &bytes).unwrap();
    let out_file = tmp.path().join("norm_stats.json");
    let run = |extra: &[&str], output: &Path| {
        let mut a = vec![
            "-q",
            "stats",
            "--data",
            data.to_str().unwrap(),
            "--dataset",
            "fractal20220817_data",
            "--output",
            output.to_str().unwrap(),
        ];
        a.extend_from_slice(extra);
        videovla(&a)
    };
    // The data CRC of episode 0 is wrong: fatal by default, skipped with --skip-corrupt.
    fails_with(&run(&[], &out_file), &["CRC"]);
    let out = run(&["--skip-corrupt"], &out_file);
    assert!(out.status.success(), "{}", stderr(&out));
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out_file).unwrap()).unwrap();
    assert!(
        s["fractal20220817_data"]["num_trajectories"]
            .as_u64()
            .unwrap()
            >= 1
    );

    let outdir = tmp.path().join("outdir");
    std::fs::create_dir_all(&outdir).unwrap();
    fails_with(
        &run(&["--skip-corrupt"], &outdir),
        &["is a directory", "norm_stats.json"],
    );
    assert_eq!(
        std::fs::read_dir(&outdir).unwrap().count(),
        0,
        "left files behind"
    );
    let temps: Vec<_> = std::fs::read_dir(tmp.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(".outdir"))
        .collect();
    assert!(
        temps.is_empty(),
        "left temp files beside the output: {temps:?}"
    );
}

/// `bench train` takes a training recipe as well as a model config: the recipe's DiT is timed
/// (the demo recipe's 4 × 128 DiT has 1,280,807 parameters, 78 tokens), and a name that is
/// neither says both ways it was tried.
#[test]
fn bench_train_accepts_a_recipe() {
    let out = videovla(&[
        "-q",
        "bench",
        "train",
        "--config",
        "demo",
        "--batch",
        "1",
        "--repeats",
        "1",
        "--warmup",
        "0",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(stdout(&out).trim()).unwrap();
    assert_eq!(
        (v["params"].as_u64(), v["tokens"].as_u64()),
        (Some(1_280_807), Some(78))
    );
    let out = videovla(&["bench", "train", "--config", "no-such-recipe"]);
    fails_with(&out, &["neither a model config", "nor a training recipe"]);
}
