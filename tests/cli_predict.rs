//! `videovla predict` / `imagine` end to end on the committed tiny checkpoint bundle
//! (`assets/tiny-videovla`, built by `scripts/fixtures/make_tiny_bundle.sh`), and their handling of bad
//! input.

mod common;

use common::{stderr, stdout, videovla};
use std::path::{Path, PathBuf};

fn asset(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("assets")
        .join(rel)
}

fn predict_json(extra: &[&str]) -> serde_json::Value {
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
    let out = videovla(&args);
    assert!(out.status.success(), "predict failed: {}", stderr(&out));
    serde_json::from_str(stdout(&out).trim()).expect("one JSON object")
}

fn actions(v: &serde_json::Value) -> Vec<Vec<f64>> {
    serde_json::from_value(v["actions"].clone()).unwrap()
}

#[test]
fn predict_is_seeded_and_shaped() {
    let a = predict_json(&["--seed", "1"]);
    let acts = actions(&a);
    assert_eq!(acts.len(), 6);
    assert!(acts
        .iter()
        .all(|r| r.len() == 7 && r.iter().all(|x| x.is_finite())));
    assert_eq!(a["execute_first"], 3);
    assert_eq!(a["unnorm_key"], "fractal20220817_data");
    for k in ["text", "vae_encode", "denoise", "vae_decode", "total"] {
        assert!(a["timing_ms"][k].is_number(), "timing_ms.{k}");
    }
    // Same seed, same chunk; another seed, another chunk.
    assert_eq!(actions(&predict_json(&["--seed", "1"])), acts);
    assert_ne!(actions(&predict_json(&["--seed", "2"])), acts);
    // The gripper dimension is not normalised (mask false): raw and unnormalised agree there.
    let raw: Vec<Vec<f64>> = serde_json::from_value(a["raw_actions"].clone()).unwrap();
    assert!((raw[0][6] - acts[0][6]).abs() < 1e-6);
    assert!((raw[0][0] - acts[0][0]).abs() > 1e-6);
}

#[test]
fn ddim_and_no_cfg_make_one_call_per_step() {
    let a = predict_json(&["--sampler", "ddim", "--steps", "4", "--cfg", "none"]);
    assert_eq!(a["config"]["model_calls"], 4);
    assert_eq!(a["config"]["sampler"], "ddim");
}

#[test]
fn imagine_writes_a_playable_mp4_frames_and_sheet() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = asset("tiny-videovla");
    let img = asset("observation.png");
    let out = videovla(&[
        "-q",
        "imagine",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--image",
        img.to_str().unwrap(),
        "--instruction",
        "open the drawer",
        "--unnorm-key",
        "bridge_orig",
        "-o",
        dir.path().to_str().unwrap(),
        "--fps",
        "5",
    ]);
    assert!(out.status.success(), "imagine failed: {}", stderr(&out));
    let frames = std::fs::read_dir(dir.path().join("frames"))
        .unwrap()
        .count();
    assert_eq!(frames, 9, "3 latent frames decode to 9 video frames");
    let sheet = image::open(dir.path().join("contact_sheet.png")).unwrap();
    assert!(sheet.width() > 64 * 3);
    let info = videovla::video::mp4_info(&dir.path().join("imagined.mp4")).unwrap();
    assert_eq!((info.width, info.height, info.frames), (64, 64, 9));
    assert!((info.fps - 5.0).abs() < 0.01);
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("actions.json")).unwrap())
            .unwrap();
    assert_eq!(j["frames"], 9);
    if let Ok(p) = std::process::Command::new("ffprobe")
        .args([
            "-v",
            "error",
            "-count_frames",
            "-show_entries",
            "stream=nb_read_frames",
            "-of",
            "csv=p=0",
        ])
        .arg(dir.path().join("imagined.mp4"))
        .output()
    {
        assert_eq!(String::from_utf8_lossy(&p.stdout).trim(), "9");
    }
}

fn fails_with(args: &[&str], needle: &str) {
    let out = videovla(args);
    assert!(!out.status.success(), "expected failure for {args:?}");
    let err = stderr(&out);
    assert!(err.contains(needle), "expected `{needle}` in: {err}");
}

#[test]
fn bad_input_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = asset("tiny-videovla");
    let c = ckpt.to_str().unwrap();
    let img = asset("observation.png");
    let i = img.to_str().unwrap();
    let corrupt = dir.path().join("corrupt.png");
    std::fs::write(&corrupt, b"\x89PNG\r\n\x1a\n garbage").unwrap();
    let tiny = dir.path().join("tiny.png");
    image::RgbImage::new(8, 8).save(&tiny).unwrap();
    let missing = dir.path().join("missing.png");
    fails_with(
        &[
            "predict",
            "--checkpoint",
            c,
            "--image",
            missing.to_str().unwrap(),
            "--instruction",
            "x",
        ],
        "missing.png",
    );
    fails_with(
        &[
            "predict",
            "--checkpoint",
            c,
            "--image",
            corrupt.to_str().unwrap(),
            "--instruction",
            "x",
        ],
        "corrupt.png",
    );
    fails_with(
        &[
            "predict",
            "--checkpoint",
            c,
            "--image",
            tiny.to_str().unwrap(),
            "--instruction",
            "x",
        ],
        "at least 16",
    );
    fails_with(
        &[
            "predict",
            "--checkpoint",
            c,
            "--image",
            i,
            "--instruction",
            "  ",
        ],
        "empty",
    );
    fails_with(
        &[
            "predict",
            "--checkpoint",
            c,
            "--image",
            i,
            "--instruction",
            "x",
            "--unnorm-key",
            "fractal",
        ],
        "did you mean `fractal20220817_data`",
    );
    let vae = asset("tiny-videovla/vae");
    fails_with(
        &[
            "predict",
            "--checkpoint",
            vae.to_str().unwrap(),
            "--image",
            i,
            "--instruction",
            "x",
        ],
        "not a videovla checkpoint",
    );

    // Without norm stats: raw actions and a warning.
    let copy = dir.path().join("bundle");
    copy_dir(&ckpt, &copy);
    std::fs::remove_file(copy.join("norm_stats.json")).unwrap();
    let out = videovla(&[
        "predict",
        "--checkpoint",
        copy.to_str().unwrap(),
        "--image",
        i,
        "--instruction",
        "x",
        "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("no norm_stats.json"),
        "{}",
        stderr(&out)
    );
    let v: serde_json::Value = serde_json::from_str(stdout(&out).trim()).unwrap();
    assert_eq!(v["actions"], v["raw_actions"]);
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let p = e.unwrap().path();
        let t = dst.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &t);
        } else {
            std::fs::copy(&p, &t).unwrap();
        }
    }
}
