//! `videovla inspect` on the reference checkpoints of `tests/fixtures/models` (written by
//! `scripts/fixtures/models.py` with the real diffusers/transformers classes): the parameter
//! count must equal PyTorch's `sum(p.numel())` recorded in the manifest, and broken files must
//! fail with a one-line reason.

mod common;

use common::{fixture, manifest, stderr, stdout, videovla};

fn inspect_json(path: &std::path::Path) -> serde_json::Value {
    let out = videovla(&["inspect", "--json", path.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "inspect {} failed: {}",
        path.display(),
        stderr(&out)
    );
    serde_json::from_str(&stdout(&out)).expect("inspect --json prints JSON")
}

#[test]
fn param_counts_match_pytorch() {
    let m = manifest("models");
    let entries = m["entries"].as_object().expect("entries");
    assert!(entries.len() >= 4);
    for (name, e) in entries {
        let j = inspect_json(&fixture("models").join(e["path"].as_str().unwrap()));
        assert_eq!(j["num_params"], e["num_params"], "{name}: parameter count");
        assert_eq!(j["format"], e["format"], "{name}: detected format");
        if let Some(n) = e.get("num_tensors") {
            assert_eq!(j["num_tensors"], *n, "{name}: tensor count");
        }
    }
}

#[test]
fn sharded_t5_lists_every_shard() {
    let m = manifest("models");
    let j = inspect_json(&fixture("models/t5-tiny"));
    let shards = j["files"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|f| f.as_str().unwrap().ends_with(".safetensors"))
        .count();
    assert_eq!(
        shards as u64,
        m["entries"]["t5-tiny"]["num_shards"].as_u64().unwrap()
    );
    assert!(j["container"].as_str().unwrap().contains("sharded"));
}

#[test]
fn tensor_listing_has_names_shapes_dtypes() {
    let out = videovla(&[
        "inspect",
        "--tensors",
        fixture("models/vae-tiny").to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(text.contains("encoder.conv_in.conv.weight"), "{text}");
    assert!(text.contains("[8, 3, 3, 3, 3]"), "{text}");
    assert!(text.contains("F32"));
}

fn assert_one_line_failure(path: &std::path::Path, needle: &str) {
    let out = videovla(&["inspect", path.to_str().unwrap()]);
    assert!(!out.status.success(), "inspect of a broken file succeeded");
    let err = stderr(&out);
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected a one-line reason, got: {err}");
    assert!(
        lines[0].contains(path.file_name().unwrap().to_str().unwrap()),
        "{err}"
    );
    assert!(lines[0].contains(needle), "expected `{needle}` in: {err}");
}

#[test]
fn truncated_and_random_files_fail_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let src = fixture("models/vae-tiny/diffusion_pytorch_model.safetensors");
    let bytes = std::fs::read(&src).unwrap();

    // Cut inside the tensor data: the header is intact but promises more bytes.
    let cut = dir.path().join("truncated.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    assert_one_line_failure(&cut, "truncated");

    // Cut inside the header.
    let cut_header = dir.path().join("cut-header.safetensors");
    std::fs::write(&cut_header, &bytes[..100]).unwrap();
    assert_one_line_failure(&cut_header, "does not fit");

    let random = dir.path().join("random.safetensors");
    let mut x: u64 = 0x9E37_79B9_7F4A_7C15;
    let noise: Vec<u8> = (0..10_000)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x >> 24) as u8
        })
        .collect();
    std::fs::write(&random, &noise).unwrap();
    assert_one_line_failure(&random, "not a safetensors file");

    // A zip pickle whose archive is cut short.
    let pt = std::fs::read(fixture("models/t5-tiny.pt")).unwrap();
    let cut_pt = dir.path().join("truncated.pt");
    std::fs::write(&cut_pt, &pt[..pt.len() / 3]).unwrap();
    assert_one_line_failure(&cut_pt, "torch zip pickle");

    assert_one_line_failure(&dir.path().join("missing.safetensors"), "no such file");
}

#[test]
fn sharded_checkpoint_with_missing_shard_fails() {
    let dir = tempfile::tempdir().unwrap();
    let src = fixture("models/t5-tiny");
    for e in std::fs::read_dir(&src).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, dir.path().join(p.file_name().unwrap())).unwrap();
    }
    std::fs::remove_file(dir.path().join("model-00002-of-00004.safetensors")).unwrap();
    let out = videovla(&["inspect", dir.path().to_str().unwrap()]);
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(
        err.contains("model-00002-of-00004.safetensors") && err.contains("missing"),
        "{err}"
    );
}

#[test]
fn config_command_resolves_overrides_and_rejects_unknown_keys() {
    let out = videovla(&["config", "--config", "tiny", "--set", "model.num_layers=3"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let j: serde_json::Value = serde_json::from_str(&stdout(&out)).unwrap();
    assert_eq!(j["model"]["num_layers"], 3);
    assert_eq!(j["model"]["num_action_tokens"], 6);
    let out = videovla(&["config", "--config", "tiny", "--set", "model.bogus=1"]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("bogus"), "{}", stderr(&out));
}
