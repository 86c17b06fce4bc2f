//! `videovla serve` end to end on the committed tiny checkpoint: the real binary on 127.0.0.1
//! (port 0), an openpi-style websocket client (metadata, msgpack-numpy with bin keys), error
//! frames + close 1011 on malformed input, `/healthz` and `POST /act`. Loopback only, every wait
//! bounded.

mod common;

use common::{stderr, stdout, videovla};
use futures_util::{SinkExt, StreamExt};
use rmpv::Value;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Duration;
use tokio::time::timeout;
use tokio_tungstenite::tungstenite::Message;

const PROMPT: &str = "pick up the coke can";
const UNNORM: &str = "fractal20220817_data";
const WAIT: Duration = Duration::from_secs(60);
/// The server's message limit in these tests (MiB), so the oversize case stays cheap.
const MAX_MIB: usize = 4;

fn asset(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("assets")
        .join(rel)
}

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

fn start() -> Server {
    let ckpt = asset("tiny-videovla");
    let max = MAX_MIB.to_string();
    let mut child = Command::new(env!("CARGO_BIN_EXE_videovla"))
        .args([
            "-q",
            "serve",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--host",
            "127.0.0.1",
            "--port",
            "0",
        ])
        .args([
            "--unnorm-key",
            UNNORM,
            "--seed",
            "1",
            "--max-message-mib",
            &max,
        ])
        .env_remove("RUST_LOG")
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .expect("start videovla serve");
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

/// `videovla predict --json` on the same observation: the reference chunk.
fn predict(seed: u64) -> (Vec<Vec<f32>>, Vec<Vec<f32>>) {
    let (ckpt, img, seed) = (
        asset("tiny-videovla"),
        asset("observation.png"),
        seed.to_string(),
    );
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
        UNNORM,
        "--seed",
        &seed,
        "--json",
    ]);
    assert!(out.status.success(), "predict failed: {}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(stdout(&out).trim()).unwrap();
    (
        serde_json::from_value(v["actions"].clone()).unwrap(),
        serde_json::from_value(v["raw_actions"].clone()).unwrap(),
    )
}

fn bin(s: &str) -> Value {
    Value::Binary(s.as_bytes().to_vec())
}

/// An ndarray exactly as openpi-client's `msgpack_numpy.pack_array` writes it (bin keys).
fn ndarray(dtype: &str, shape: &[usize], data: Vec<u8>) -> Value {
    Value::Map(vec![
        (bin("__ndarray__"), Value::Boolean(true)),
        (bin("data"), Value::Binary(data)),
        (bin("dtype"), Value::from(dtype)),
        (
            bin("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
    ])
}

fn observation_png() -> (usize, usize, Vec<u8>) {
    let img = image::open(asset("observation.png")).unwrap().to_rgb8();
    (img.height() as usize, img.width() as usize, img.into_raw())
}

fn obs(image_key: &str, prompt_key: &str, seed: Option<u64>) -> Vec<u8> {
    let (h, w, data) = observation_png();
    let mut m = vec![
        (Value::from(image_key), ndarray("|u1", &[h, w, 3], data)),
        (Value::from(prompt_key), Value::from(PROMPT)),
    ];
    if let Some(s) = seed {
        m.push((Value::from("seed"), Value::from(s)));
    }
    pack(&Value::Map(m))
}

fn pack(v: &Value) -> Vec<u8> {
    let mut b = Vec::new();
    rmpv::encode::write_value(&mut b, v).unwrap();
    b
}

fn get<'a>(v: &'a Value, key: &str) -> &'a Value {
    let m = v.as_map().unwrap_or_else(|| panic!("not a map: {v}"));
    m.iter()
        .find(|(k, _)| k.as_str() == Some(key) || k.as_slice() == Some(key.as_bytes()))
        .map(|(_, v)| v)
        .unwrap_or_else(|| panic!("no `{key}` in reply"))
}

/// A reply ndarray: checks the keys are bin (what openpi's `unpack_array` looks for), dtype
/// `<f4`, and returns its rows.
fn f32_rows(v: &Value) -> Vec<Vec<f32>> {
    let m = v.as_map().expect("ndarray map");
    assert!(
        m.iter().all(|(k, _)| matches!(k, Value::Binary(_))),
        "ndarray keys must be msgpack bin: {v}"
    );
    assert_eq!(get(v, "dtype").as_str(), Some("<f4"));
    let shape: Vec<usize> = get(v, "shape")
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d.as_u64().unwrap() as usize)
        .collect();
    let data = get(v, "data").as_slice().unwrap();
    assert_eq!(shape.len(), 2);
    assert_eq!(data.len(), shape[0] * shape[1] * 4);
    let flat: Vec<f32> = data
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
        .collect();
    flat.chunks(shape[1]).map(<[f32]>::to_vec).collect()
}

fn max_diff(a: &[Vec<f32>], b: &[Vec<f32>]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .flatten()
        .zip(b.iter().flatten())
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(addr: &str) -> (Ws, Value) {
    let (mut ws, _) = timeout(
        WAIT,
        tokio_tungstenite::connect_async(format!("ws://{addr}")),
    )
    .await
    .expect("connect in time")
    .expect("connect");
    let meta = recv_binary(&mut ws).await;
    (ws, meta)
}

async fn recv_binary(ws: &mut Ws) -> Value {
    match timeout(WAIT, ws.next()).await.expect("reply in time") {
        Some(Ok(Message::Binary(b))) => {
            rmpv::decode::read_value(&mut &b[..]).expect("msgpack reply")
        }
        other => panic!("expected a binary frame, got {other:?}"),
    }
}

async fn act(ws: &mut Ws, frame: Vec<u8>) -> Value {
    timeout(WAIT, ws.send(Message::Binary(frame.into())))
        .await
        .unwrap()
        .unwrap();
    recv_binary(ws).await
}

/// Sends `frame` and expects openpi's error behaviour: a text frame, then close 1011.
async fn expect_error(addr: &str, frame: Message, want: &str) {
    let (mut ws, _) = connect(addr).await;
    let big = frame.len() > MAX_MIB << 20;
    let sent = timeout(WAIT, ws.send(frame)).await.expect("send in time");
    if big && sent.is_err() {
        return; // The server may drop an oversize frame's connection before we finish writing it.
    }
    sent.unwrap();
    let mut text = None;
    loop {
        match timeout(WAIT, ws.next()).await.expect("error reply in time") {
            Some(Ok(Message::Text(t))) => text = Some(t.to_string()),
            Some(Ok(Message::Close(Some(c)))) => {
                assert_eq!(u16::from(c.code), 1011, "close code for {want}");
                break;
            }
            Some(Ok(other)) => panic!("{want}: unexpected {other:?}"),
            Some(Err(_)) | None if big => return,
            Some(Err(e)) => panic!("{want}: {e}"),
            None => panic!("{want}: closed without a close frame"),
        }
    }
    let text = text.unwrap_or_else(|| panic!("{want}: no error text frame before the close"));
    assert!(
        text.contains(want),
        "error text {text:?} should mention {want:?}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_speaks_openpi() {
    let server = start();
    let addr = server.addr.clone();
    let (want, want_raw) = predict(1);

    let (mut ws, meta) = connect(&addr).await;
    assert_eq!(get(&meta, "action_horizon").as_u64(), Some(6));
    assert_eq!(get(&meta, "action_dim").as_u64(), Some(7));
    assert_eq!(get(&meta, "unnorm_key").as_str(), Some(UNNORM));

    // The server's --seed 1 is the default; the reply equals `predict --seed 1`.
    let r = act(&mut ws, obs("observation/image", "prompt", None)).await;
    let actions = f32_rows(get(&r, "actions"));
    assert_eq!((actions.len(), actions[0].len()), (6, 7));
    assert!(actions.iter().flatten().all(|x| x.is_finite()));
    assert!(
        max_diff(&actions, &want) < 1e-6,
        "server {actions:?} vs predict {want:?}"
    );
    assert!(max_diff(&f32_rows(get(&r, "raw_actions")), &want_raw) < 1e-6);
    assert!(get(get(&r, "server_timing"), "infer_ms").as_f64().unwrap() > 0.0);

    // Aliases and a per-request seed.
    let r2 = act(&mut ws, obs("image", "instruction", Some(2))).await;
    let a2 = f32_rows(get(&r2, "actions"));
    assert!(
        max_diff(&a2, &actions) > 1e-4,
        "seed 2 should give another chunk"
    );
    assert!(max_diff(&a2, &predict(2).0) < 1e-6);
    ws.close(None).await.unwrap();

    // Malformed input: error text + close 1011, each on its own connection.
    let (h, w, data) = observation_png();
    let f32_img = pack(&Value::Map(vec![
        (
            Value::from("image"),
            ndarray("<f4", &[h, w, 3], vec![0; h * w * 12]),
        ),
        (Value::from("prompt"), Value::from(PROMPT)),
    ]));
    let no_prompt = pack(&Value::Map(vec![(
        Value::from("image"),
        ndarray("|u1", &[h, w, 3], data.clone()),
    )]));
    let short = pack(&Value::Map(vec![
        (
            Value::from("image"),
            ndarray("|u1", &[h, w, 3], data[1..].to_vec()),
        ),
        (Value::from("prompt"), Value::from(PROMPT)),
    ]));
    let bad_robot = pack(&Value::Map(vec![
        (Value::from("image"), ndarray("|u1", &[h, w, 3], data)),
        (Value::from("prompt"), Value::from(PROMPT)),
        (Value::from("robot_id"), Value::from(1u64 << 20)),
    ]));
    expect_error(&addr, Message::Binary(vec![0xc1, 0x00].into()), "msgpack").await;
    expect_error(&addr, Message::Binary(f32_img.into()), "uint8").await;
    expect_error(&addr, Message::Binary(no_prompt.into()), "prompt").await;
    expect_error(&addr, Message::Binary(short.into()), "bytes").await;
    expect_error(&addr, Message::Binary(bad_robot.into()), "robot_id").await;
    expect_error(&addr, Message::Text("{\"prompt\": 1}".into()), "text frame").await;
    expect_error(
        &addr,
        Message::Binary(vec![0x80; (MAX_MIB << 20) + 1024].into()),
        "too",
    )
    .await;

    // Still serving: 4 concurrent clients, 3 requests each, all equal to predict.
    let tasks: Vec<_> = (0..4)
        .map(|_| {
            let addr = addr.clone();
            tokio::spawn(async move {
                let (mut ws, _) = connect(&addr).await;
                let mut out = Vec::new();
                for _ in 0..3 {
                    out.push(f32_rows(get(
                        &act(&mut ws, obs("observation/image", "prompt", Some(1))).await,
                        "actions",
                    )));
                }
                out
            })
        })
        .collect();
    for t in tasks {
        for a in timeout(WAIT, t).await.unwrap().unwrap() {
            assert!(max_diff(&a, &want) < 1e-6);
        }
    }
    drop(server);
}

/// One HTTP/1.1 request over loopback: (status, body).
fn http(addr: &str, method: &str, path: &str, body: &str) -> (u16, String) {
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    s.set_read_timeout(Some(WAIT)).unwrap();
    write!(
        s,
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{body}",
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
    let body = resp
        .split_once("\r\n\r\n")
        .map(|(_, b)| b.to_string())
        .unwrap_or_default();
    (status, body)
}

#[test]
fn http_healthz_and_act() {
    use base64::Engine as _;
    let server = start();
    let addr = server.addr.clone();
    assert_eq!(
        http(&addr, "GET", "/healthz", ""),
        (200, "OK\n".to_string())
    );

    let png = base64::engine::general_purpose::STANDARD
        .encode(std::fs::read(asset("observation.png")).unwrap());
    let body = serde_json::json!({"image": png, "instruction": PROMPT, "seed": 1}).to_string();
    let (status, reply) = http(&addr, "POST", "/act", &body);
    assert_eq!(status, 200, "{reply}");
    let v: serde_json::Value = serde_json::from_str(&reply).unwrap();
    let actions: Vec<Vec<f32>> = serde_json::from_value(v["actions"].clone()).unwrap();
    assert_eq!((actions.len(), actions[0].len()), (6, 7));
    assert!(max_diff(&actions, &predict(1).0) < 1e-6);
    assert_eq!(v["unnorm_key"], UNNORM);
    assert!(v["server_timing"]["infer_ms"].as_f64().unwrap() > 0.0);

    for (body, code, want) in [
        ("not json", 400, "not JSON"),
        ("{\"instruction\": \"go\"}", 400, "image"),
        (
            "{\"image\": \"AAAA\", \"instruction\": \"go\"}",
            400,
            "neither JPEG nor PNG",
        ),
    ] {
        let (status, reply) = http(&addr, "POST", "/act", body);
        assert_eq!(status, code, "{body}: {reply}");
        let v: serde_json::Value =
            serde_json::from_str(&reply).unwrap_or_else(|_| panic!("{body}: not JSON: {reply}"));
        assert!(
            v["error"].as_str().unwrap().contains(want),
            "{body}: {reply}"
        );
    }
    let bad_key =
        serde_json::json!({"image": png, "instruction": PROMPT, "unnorm_key": "nope"}).to_string();
    let (status, reply) = http(&addr, "POST", "/act", &bad_key);
    assert_eq!(status, 422, "{reply}");
    assert!(reply.contains("nope"), "{reply}");
    // Still serving after the errors.
    assert_eq!(http(&addr, "POST", "/act", &body).0, 200);
    drop(server);
}
