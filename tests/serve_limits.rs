//! `videovla serve` against clients that try to exhaust or fool it: over-long instructions,
//! silent or slow connections, a huge declared body, a diverged checkpoint, an unnormalisation
//! that cannot happen. Loopback only, every wait bounded.

mod common;

use common::{asset, copy_dir, stderr};
use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const PROMPT: &str = "pick up the coke can";
const WAIT: Duration = Duration::from_secs(60);

/// A running `videovla serve`, killed on drop.
struct Server {
    child: Child,
    addr: String,
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

fn start(ckpt: &Path, extra: &[&str]) -> Server {
    let mut child = Command::new(env!("CARGO_BIN_EXE_videovla"))
        .args([
            "-q",
            "serve",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--port",
            "0",
        ])
        .args(["--unnorm-key", "fractal20220817_data"])
        .args(extra)
        .env_remove("RUST_LOG")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let line = common::first_stdout_line(&mut child, WAIT);
    let addr = line
        .split_whitespace()
        .nth(4)
        .unwrap_or_default()
        .to_string();
    assert!(
        addr.starts_with("127.0.0.1:"),
        "unexpected first line: {line:?}"
    );
    Server { child, addr }
}

/// Writes `head` (and `body`) and reads the reply until the server closes: (status, body).
fn raw(addr: &str, request: &[u8]) -> (u16, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(WAIT)).unwrap();
    s.write_all(request).unwrap();
    let mut resp = Vec::new();
    let _ = s.read_to_end(&mut resp);
    let resp = String::from_utf8_lossy(&resp).into_owned();
    let status = resp
        .split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or(0);
    let body = resp
        .split_once("\r\n\r\n")
        .map_or("", |(_, b)| b)
        .to_string();
    (status, body)
}

fn post_act(addr: &str, body: &str) -> (u16, String) {
    raw(
        addr,
        format!(
            "POST /act HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
            body.len()
        )
        .as_bytes(),
    )
}

fn png_body(instruction: &str) -> String {
    use base64::Engine as _;
    let png = base64::engine::general_purpose::STANDARD
        .encode(std::fs::read(asset("observation.png")).unwrap());
    serde_json::json!({"image": png, "instruction": instruction, "seed": 1}).to_string()
}

/// Seconds until the server closes a connection that sent `prefix` and then nothing.
fn closed_after(addr: &str, prefix: &[u8]) -> (f64, String) {
    let mut s = TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(WAIT)).unwrap();
    s.write_all(prefix).unwrap();
    let t0 = Instant::now();
    let mut resp = Vec::new();
    let r = s.read_to_end(&mut resp);
    assert!(r.is_ok(), "no close within {WAIT:?}: {r:?}");
    (
        t0.elapsed().as_secs_f64(),
        String::from_utf8_lossy(&resp).into_owned(),
    )
}

#[test]
fn over_long_instructions_are_refused_before_tokenizing() {
    let server = start(&asset("tiny-videovla"), &[]);
    let t0 = Instant::now();
    let (status, reply) = post_act(&server.addr, &png_body(&"pick ".repeat(2_000_000)));
    assert_eq!(status, 400, "{reply}");
    assert!(
        reply.contains("10000000 characters") && reply.contains("2000"),
        "{reply}"
    );
    assert!(t0.elapsed() < Duration::from_secs(20));
    // Right at the limit is fine, and the server still answers.
    let (status, reply) = post_act(&server.addr, &png_body(&"x".repeat(2000)));
    assert_eq!(status, 200, "{reply}");
}

#[test]
fn silent_slow_and_oversized_clients_are_cut_off() {
    let server = start(
        &asset("tiny-videovla"),
        &[
            "--header-timeout",
            "1",
            "--body-timeout",
            "1",
            "--max-message-mib",
            "1",
        ],
    );
    let a = server.addr.clone();
    // Nothing sent, or half a request head: closed after the header timeout.
    for prefix in [&b""[..], b"POST /act HTTP/1.1\r\nHost: x\r\n"] {
        let (secs, _) = closed_after(&a, prefix);
        assert!((0.5..10.0).contains(&secs), "closed after {secs} s");
    }
    // A declared 10 GB body: refused at once, never waited for.
    let t0 = Instant::now();
    let (status, reply) = raw(
        &a,
        b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 10000000000\r\n\r\n{\"image\":",
    );
    assert_eq!(status, 413, "{reply}");
    assert!(reply.contains("10000000000"), "{reply}");
    assert!(t0.elapsed() < Duration::from_secs(5));
    // A body that stops arriving: 408 after the body timeout.
    let (secs, resp) = closed_after(
        &a,
        b"POST /act HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\nContent-Length: 1000\r\n\r\n{\"image\":",
    );
    assert!(resp.starts_with("HTTP/1.1 408"), "{resp}");
    assert!((0.5..10.0).contains(&secs), "answered after {secs} s");
    // An idle keep-alive connection is closed too, after a served request.
    let (secs, resp) = closed_after(&a, b"GET /healthz HTTP/1.1\r\nHost: x\r\n\r\n");
    assert!(resp.starts_with("HTTP/1.1 200"), "{resp}");
    assert!(
        (0.5..10.0).contains(&secs),
        "idle connection closed after {secs} s"
    );
    // Still serving.
    assert_eq!(
        raw(
            &a,
            b"GET /healthz HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
        )
        .0,
        200
    );
}

#[test]
fn a_diverged_checkpoint_never_answers_200() {
    let dir = tempfile::tempdir().unwrap();
    let b = dir.path().join("nan");
    copy_dir(&asset("tiny-videovla"), &b);
    let p = b.join("model.safetensors");
    let mut t = common::load_tensors(&p);
    let w = (&t["action_proj_out.bias"] * f64::NAN).unwrap();
    t.insert("action_proj_out.bias".into(), w);
    candle_core::safetensors::save(&t, &p).unwrap();
    let server = start(&b, &[]);
    let (status, reply) = post_act(&server.addr, &png_body(PROMPT));
    assert_eq!(status, 422, "{reply}");
    assert!(
        reply.contains("non-finite") && reply.contains("action prediction"),
        "{reply}"
    );
}

#[test]
fn an_unnorm_key_without_norm_stats_stops_the_server() {
    let dir = tempfile::tempdir().unwrap();
    let b = dir.path().join("nostats");
    copy_dir(&asset("tiny-videovla"), &b);
    std::fs::remove_file(b.join("norm_stats.json")).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_videovla"))
        .args([
            "-q",
            "serve",
            "--checkpoint",
            b.to_str().unwrap(),
            "--port",
            "0",
        ])
        .args(["--unnorm-key", "fractal20220817_data"])
        .env_remove("RUST_LOG")
        .stdin(Stdio::null())
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = stderr(&out);
    assert!(
        err.contains("--unnorm-key") && err.contains("norm_stats.json"),
        "{err}"
    );
}
