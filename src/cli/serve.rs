//! `videovla serve`: the openpi websocket policy protocol (metadata on connect, msgpack-numpy
//! observation -> action chunk, `GET /healthz`, error text frame + close 1011) and an
//! OpenVLA-style `POST /act` JSON endpoint, on one port. Inference runs on one worker thread
//! (`videovla::serve::PolicyWorker`), requests in arrival order.

use super::policy_opts::{CheckpointOpts, SampleOpts};
use super::predict::predict_options;
use super::GlobalOpts;
use anyhow::{Context, Result};
use axum::body::Bytes;
use axum::extract::ws::{CloseFrame, Message, WebSocket, WebSocketUpgrade};
use axum::extract::{DefaultBodyLimit, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use clap::Args;
use std::sync::Arc;
use videovla::serve::{protocol, LoadedPolicy, PolicyWorker};

/// Close code openpi's server uses after the error text frame (websockets' INTERNAL_ERROR).
const CLOSE_INTERNAL_ERROR: u16 = 1011;
/// Close reason openpi's server sends with it.
const CLOSE_REASON: &str = "Internal server error. Traceback included in previous frame.";
const MIB: usize = 1 << 20;

#[derive(Args, Debug)]
pub struct ServeArgs {
    #[command(flatten)]
    pub checkpoint: CheckpointOpts,
    /// Address to bind (loopback by default; use 0.0.0.0 deliberately to serve other machines).
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Port (0 = any free port; the chosen address is printed on stdout).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Default dataset whose norm stats unnormalise the actions (a request may pass `unnorm_key`).
    #[arg(long)]
    pub unnorm_key: Option<String>,
    #[command(flatten)]
    pub sample: SampleOpts,
    /// Largest websocket message or HTTP body accepted, in MiB.
    #[arg(long, default_value_t = 32)]
    pub max_message_mib: usize,
    /// Requests waiting for the inference thread before new ones wait to be queued.
    #[arg(long, default_value_t = 64)]
    pub queue: usize,
}

struct AppState {
    worker: PolicyWorker,
    metadata: Bytes,
    max_bytes: usize,
}

pub fn run(g: &GlobalOpts, a: ServeArgs) -> Result<()> {
    let bundle = a.checkpoint.open()?;
    let opts = predict_options(g, &a.sample, a.checkpoint.text_cache.clone(), false)?;
    let unnorm = a.unnorm_key.clone();
    let t0 = std::time::Instant::now();
    let worker = PolicyWorker::spawn(move || LoadedPolicy::load(bundle, unnorm, opts), a.queue)
        .context("loading the policy")?;
    tracing::info!("policy loaded in {:.1} s", t0.elapsed().as_secs_f64());
    let max_bytes = a.max_message_mib.max(1) * MIB;
    let state = Arc::new(AppState {
        metadata: Bytes::from(protocol::encode_metadata(worker.metadata())),
        worker,
        max_bytes,
    });
    let app = Router::new()
        .route("/", get(ws_handler))
        .route("/healthz", get(|| async { "OK\n" }))
        .route("/act", post(act_handler))
        .layer(DefaultBodyLimit::max(max_bytes))
        .with_state(state);
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind((a.host.as_str(), a.port))
            .await
            .with_context(|| format!("binding {}:{}", a.host, a.port))?;
        let addr = listener.local_addr()?;
        println!(
            "videovla serve: listening on {addr} (websocket ws://{addr}, GET /healthz, POST /act)"
        );
        use std::io::Write as _;
        std::io::stdout().flush()?;
        axum::serve(listener, app)
            .with_graceful_shutdown(async {
                let _ = tokio::signal::ctrl_c().await;
            })
            .await
            .context("serving")
    })
}

async fn ws_handler(ws: WebSocketUpgrade, State(st): State<Arc<AppState>>) -> Response {
    ws.max_message_size(st.max_bytes)
        .max_frame_size(st.max_bytes)
        .on_upgrade(move |socket| session(socket, st))
}

/// One client: metadata first, then observation -> actions until it closes or sends garbage.
async fn session(mut ws: WebSocket, st: Arc<AppState>) {
    if ws.send(Message::Binary(st.metadata.clone())).await.is_err() {
        return;
    }
    while let Some(msg) = ws.recv().await {
        let bytes =
            match msg {
                Ok(Message::Binary(b)) => b,
                Ok(Message::Close(_)) => return,
                Ok(Message::Ping(_) | Message::Pong(_)) => continue,
                Ok(Message::Text(_)) => return fail(
                    ws,
                    "expected a binary frame holding a msgpack-numpy observation, got a text frame"
                        .into(),
                )
                .await,
                Err(e) => return fail(ws, format!("bad websocket message: {e}")).await,
            };
        let req = match protocol::decode_observation(&bytes) {
            Ok(r) => r,
            Err(e) => return fail(ws, format!("bad observation: {e}")).await,
        };
        match st.worker.infer(req).await {
            Ok(reply) => {
                if ws
                    .send(Message::Binary(Bytes::from(protocol::encode_reply(&reply))))
                    .await
                    .is_err()
                {
                    return;
                }
            }
            Err(e) => return fail(ws, format!("inference failed: {e}")).await,
        }
    }
}

/// As openpi's server: the error as a text frame, then close with 1011.
async fn fail(mut ws: WebSocket, text: String) {
    tracing::warn!("websocket client error: {text}");
    let _ = ws.send(Message::Text(text.into())).await;
    let _ = ws
        .send(Message::Close(Some(CloseFrame {
            code: CLOSE_INTERNAL_ERROR,
            reason: CLOSE_REASON.into(),
        })))
        .await;
}

fn json(status: StatusCode, v: serde_json::Value) -> Response {
    (
        status,
        [(header::CONTENT_TYPE, "application/json")],
        v.to_string(),
    )
        .into_response()
}

async fn act_handler(State(st): State<Arc<AppState>>, body: Bytes) -> Response {
    let req = match protocol::parse_act(&body) {
        Ok(r) => r,
        Err(e) => {
            return json(
                StatusCode::BAD_REQUEST,
                serde_json::json!({ "error": e.to_string() }),
            )
        }
    };
    match st.worker.infer(req).await {
        Ok(r) => json(StatusCode::OK, protocol::act_reply(&r)),
        // Bad keys/ids are caught here too (unknown unnorm_key, robot_id out of range).
        Err(e) => json(
            StatusCode::UNPROCESSABLE_ENTITY,
            serde_json::json!({ "error": e.to_string() }),
        ),
    }
}
