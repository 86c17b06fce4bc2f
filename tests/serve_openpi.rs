//! `videovla serve` driven by real Python clients: the unmodified `openpi-client` from PyPI
//! (scripts/serve/openpi_client_check.py: metadata, float32 [K, 7] chunks, 200 requests from 4
//! concurrent clients, 20 malformed messages incl. bad msgpack, wrong dtypes, missing keys and a
//! 50 MB frame, then still serving) and the SimplerEnv adaptor (examples/simpler/simpler_policy_check.py,
//! websocket and HTTP, against `--robot google_robot`).
//!
//! Needs `VIDEOVLA_TEST_PYTHON`: a python with scripts/serve/requirements.txt installed (.ci/run
//! creates target/ci-venv and exports it). Without it the tests say so and pass, except under
//! `CI`, where they fail.

mod common;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;

const UNNORM: &str = "fractal20220817_data";

fn python() -> Option<PathBuf> {
    match std::env::var_os("VIDEOVLA_TEST_PYTHON") {
        Some(p) if !p.is_empty() => Some(PathBuf::from(p)),
        _ => {
            assert!(
                std::env::var_os("CI").is_none(),
                "VIDEOVLA_TEST_PYTHON (a python with scripts/serve/requirements.txt) is required under CI; .ci/run sets it"
            );
            eprintln!("VIDEOVLA_TEST_PYTHON not set: skipping the openpi-client / SimplerEnv adaptor checks");
            None
        }
    }
}

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

struct Server {
    child: Child,
    port: u16,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// `videovla serve` on the tiny checkpoint, one denoising step (the checks are about the
/// protocol; `tests/serve.rs` compares full replies with `predict`).
fn start(extra: &[&str]) -> Server {
    let ckpt = root().join("assets/tiny-videovla");
    let mut child = Command::new(env!("CARGO_BIN_EXE_videovla"))
        .args(["-q", "serve", "--checkpoint", ckpt.to_str().unwrap()])
        .args(["--host", "127.0.0.1", "--port", "0", "--unnorm-key", UNNORM])
        .args(["--steps", "2", "--cfg", "none"])
        .args(extra)
        .env_remove("RUST_LOG")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start videovla serve");
    let line = common::first_stdout_line(&mut child, Duration::from_secs(60));
    let port = line
        .split_whitespace()
        .nth(4)
        .and_then(|a| a.rsplit(':').next())
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("no port in {line:?}"));
    Server { child, port }
}

fn run_script(py: &Path, script: &str, port: u16) -> serde_json::Value {
    let out = Command::new(py)
        .arg(root().join(script))
        .args(["--port", &port.to_string()])
        .output()
        .expect("run the python check");
    let so = String::from_utf8_lossy(&out.stdout);
    let se = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "{script} failed ({}):\n{so}\n{se}",
        out.status
    );
    let last = so.lines().last().unwrap_or_default();
    eprintln!("{script}: {last}");
    serde_json::from_str(last).unwrap_or_else(|e| panic!("{script}: not JSON ({e}): {so}"))
}

#[test]
fn real_openpi_client_load_and_malformed() {
    let Some(py) = python() else { return };
    let server = start(&[]);
    let v = run_script(&py, "scripts/serve/openpi_client_check.py", server.port);
    assert_eq!(v["requests"], 200);
    assert_eq!(v["clients"], 4);
    assert_eq!(v["malformed"], 20);
    assert_eq!(v["client_errors"].as_array().map(Vec::len), Some(0), "{v}");
    assert_eq!(
        v["malformed_not_1011"].as_array().map(Vec::len),
        Some(0),
        "{v}"
    );
    assert_eq!(v["serving_after"], true);
    assert_eq!(
        v["actions_dtype_shape"],
        serde_json::json!(["float32", [6, 7]])
    );
    drop(server);
}

#[test]
fn simpler_policy_against_live_server() {
    let Some(py) = python() else { return };
    let server = start(&["--robot", "google_robot", "--seed", "1"]);
    let v = run_script(&py, "examples/simpler/simpler_policy_check.py", server.port);
    assert_eq!(v["failures"].as_array().map(Vec::len), Some(0), "{v}");
    drop(server);
}
