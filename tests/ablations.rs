//! Every objective / attention ablation of the paper (`config.model.objective`,
//! `config.model.attention`) runs closed loop: `predict`, `imagine` (where the model has video)
//! and `serve`. The ablation bundles are the committed tiny bundle with the config switched (the
//! switches change which tokens exist and see each other, not the parameters), as a trained
//! ablation checkpoint would be.

mod common;

use common::{asset, copy_dir, stderr, stdout, videovla};
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

const PROMPT: &str = "pick up the coke can";

/// The tiny bundle with `model.<key> = value`.
fn ablation(dir: &Path, key: &str, value: &str) -> PathBuf {
    let b = dir.join(format!("{key}-{value}"));
    copy_dir(&asset("tiny-videovla"), &b);
    let p = b.join("config.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    v["model"][key] = value.into();
    std::fs::write(&p, v.to_string()).unwrap();
    b
}

fn predict(ckpt: &Path) -> Vec<Vec<f32>> {
    let img = asset("observation.png");
    let out = videovla(&[
        "-q",
        "predict",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--image",
        img.to_str().unwrap(),
        "--instruction",
        PROMPT,
        "--unnorm-key",
        "fractal20220817_data",
        "--seed",
        "1",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "predict {} failed: {}",
        ckpt.display(),
        stderr(&out)
    );
    let v: serde_json::Value = serde_json::from_str(stdout(&out).trim()).unwrap();
    let a: Vec<Vec<f32>> = serde_json::from_value(v["actions"].clone()).unwrap();
    assert_eq!((a.len(), a[0].len()), (6, 7), "{}", ckpt.display());
    assert!(a.iter().flatten().all(|x| x.is_finite()));
    a
}

fn imagine(ckpt: &Path, out: &Path) -> std::process::Output {
    videovla(&[
        "-q",
        "imagine",
        "--checkpoint",
        ckpt.to_str().unwrap(),
        "--image",
        asset("observation.png").to_str().unwrap(),
        "--instruction",
        PROMPT,
        "--unnorm-key",
        "bridge_orig",
        "-o",
        out.to_str().unwrap(),
    ])
}

/// A running `videovla serve`, killed on drop.
struct Server(Child, String);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn serve(ckpt: &Path) -> Server {
    let mut child = Command::new(env!("CARGO_BIN_EXE_videovla"))
        .args(["-q", "serve", "--checkpoint", ckpt.to_str().unwrap()])
        .args([
            "--port",
            "0",
            "--unnorm-key",
            "fractal20220817_data",
            "--seed",
            "1",
        ])
        .env_remove("RUST_LOG")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let line = common::first_stdout_line(&mut child, Duration::from_secs(60));
    let addr = line
        .split_whitespace()
        .nth(4)
        .unwrap_or_default()
        .to_string();
    assert!(addr.starts_with("127.0.0.1:"), "{line:?}");
    Server(child, addr)
}

/// `POST /act` with the observation PNG: (status, JSON body).
fn act(addr: &str) -> (u16, serde_json::Value) {
    use base64::Engine as _;
    let png = base64::engine::general_purpose::STANDARD
        .encode(std::fs::read(asset("observation.png")).unwrap());
    let body = serde_json::json!({"image": png, "instruction": PROMPT, "seed": 1}).to_string();
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(60))).unwrap();
    write!(
        s,
        "POST /act HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
        body.len()
    )
    .unwrap();
    let mut resp = String::new();
    s.read_to_string(&mut resp).unwrap();
    let status = resp
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = resp.split_once("\r\n\r\n").map_or("", |(_, b)| b);
    (status, serde_json::from_str(body).unwrap_or_default())
}

/// predict, serve (same chunk as predict) and imagine (when `video`) on one ablation bundle.
fn runs_closed_loop(ckpt: &Path, video: bool) -> Vec<Vec<f32>> {
    let a = predict(ckpt);
    let server = serve(ckpt);
    let (status, reply) = act(&server.1);
    assert_eq!(status, 200, "{}: {reply}", ckpt.display());
    let served: Vec<Vec<f32>> = serde_json::from_value(reply["actions"].clone()).unwrap();
    let diff = served
        .iter()
        .flatten()
        .zip(a.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    assert!(
        diff < 1e-6,
        "{}: serve and predict differ by {diff}",
        ckpt.display()
    );
    drop(server);
    let dir = tempfile::tempdir().unwrap();
    let o = dir.path().join("imagined");
    let out = imagine(ckpt, &o);
    if video {
        assert!(out.status.success(), "{}: {}", ckpt.display(), stderr(&out));
        assert_eq!(std::fs::read_dir(o.join("frames")).unwrap().count(), 9);
    } else {
        assert!(!out.status.success());
        let err = stderr(&out);
        assert!(
            err.contains("action_only") && err.contains("no imagined video"),
            "{err}"
        );
        assert!(!o.exists(), "imagine left an output directory behind");
    }
    a
}

#[test]
fn action_only_runs_through_predict_and_serve() {
    let dir = tempfile::tempdir().unwrap();
    let b = ablation(dir.path(), "objective", "action_only");
    let a = runs_closed_loop(&b, false);
    // The future video tokens are gone, so the chunk is not the joint model's.
    assert_ne!(a, predict(&asset("tiny-videovla")));
}

#[test]
fn no_video_loss_runs_closed_loop() {
    let dir = tempfile::tempdir().unwrap();
    let b = ablation(dir.path(), "objective", "no_video_loss");
    let a = runs_closed_loop(&b, true);
    // A loss-side switch: at inference the model is the joint one.
    assert_eq!(a, predict(&asset("tiny-videovla")));
}

#[test]
fn causal_attention_runs_closed_loop() {
    let dir = tempfile::tempdir().unwrap();
    let b = ablation(dir.path(), "attention", "causal");
    let a = runs_closed_loop(&b, true);
    // Text/video queries no longer see the action keys.
    assert_ne!(a, predict(&asset("tiny-videovla")));
}

#[test]
fn action_only_with_causal_attention_runs() {
    let dir = tempfile::tempdir().unwrap();
    let b = ablation(dir.path(), "objective", "action_only");
    let p = b.join("config.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    v["model"]["attention"] = "causal".into();
    std::fs::write(&p, v.to_string()).unwrap();
    runs_closed_loop(&b, false);
}
