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
use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use clap::Args;
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use videovla::serve::closed_loop::COGACT_ENSEMBLE_ALPHA;
use videovla::serve::robot::{Robot, RobotConfig, StickyStyle};
use videovla::serve::{
    protocol, ClosedLoopConfig, LoadedPolicy, LoopMode, PolicyWorker, Session, StepReply,
};

/// Close code openpi's server uses after the error text frame (websockets' INTERNAL_ERROR).
const CLOSE_INTERNAL_ERROR: u16 = 1011;
/// Close reason openpi's server sends with it.
const CLOSE_REASON: &str = "Internal server error. Traceback included in previous frame.";
const MIB: usize = 1 << 20;
/// `POST /act` episode states kept at once (least recently used dropped first).
const MAX_HTTP_SESSIONS: usize = 256;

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
    /// Seconds a client has to send a request's headers; also how long an idle keep-alive
    /// connection stays open.
    #[arg(long, default_value_t = 30)]
    pub header_timeout: u64,
    /// Seconds a client has to send a `POST /act` body once its headers are in.
    #[arg(long, default_value_t = 60)]
    pub body_timeout: u64,
    #[command(flatten)]
    pub closed_loop: ClosedLoopOpts,
}

/// Closed-loop behaviour: chunking, temporal ensembling, per-robot post-processing.
#[derive(Args, Debug, Clone)]
pub struct ClosedLoopOpts {
    /// Post-process actions for this robot as SimplerEnv's wrappers do: google_robot (euler ->
    /// axis-angle, relative sticky gripper), widowx (euler -> axis-angle, gripper +1/-1) or none.
    #[arg(long, default_value = "none")]
    pub robot: String,
    /// Answer each request with one action from the first N of the current chunk and re-plan
    /// only when they run out (default: every request gets a whole new chunk).
    #[arg(long, conflicts_with = "ensemble")]
    pub execute_first: Option<usize>,
    /// Re-plan every request and answer with CogACT's adaptive ensemble of the overlapping
    /// chunks' predictions for the current step.
    #[arg(long)]
    pub ensemble: bool,
    /// Chunks the ensemble averages over (default: CogACT's 2 for google_robot, 7 for widowx,
    /// capped at the chunk length; 2 for none).
    #[arg(long)]
    pub ensemble_horizon: Option<usize>,
    /// Ensemble weights exp(alpha * cosine similarity to the newest prediction) (CogACT: 0.1).
    #[arg(long, default_value_t = COGACT_ENSEMBLE_ALPHA)]
    pub ensemble_alpha: f64,
    /// Google-robot sticky gripper logic: simpler (SimplerEnv Octo/OpenVLA) or cogact.
    #[arg(long, default_value = "simpler")]
    pub sticky_gripper: String,
    /// Steps a sticky gripper action is repeated (default: 15 simpler, 10 cogact).
    #[arg(long)]
    pub sticky_repeat: Option<usize>,
    /// Multiplies the processed translation and rotation (SimplerEnv's action_scale).
    #[arg(long, default_value_t = 1.0)]
    pub action_scale: f64,
}

impl ClosedLoopOpts {
    /// The closed-loop config for a model with `horizon` actions per chunk.
    pub fn config(&self, horizon: usize) -> Result<ClosedLoopConfig> {
        let robot: Robot = self.robot.parse()?;
        let sticky: StickyStyle = self.sticky_gripper.parse()?;
        let mode = if self.ensemble {
            let h = match self.ensemble_horizon {
                Some(h) => h,
                None => robot.default_ensemble_horizon().unwrap_or(2).min(horizon),
            };
            LoopMode::Ensemble {
                horizon: h,
                alpha: self.ensemble_alpha,
            }
        } else {
            if self.ensemble_horizon.is_some() {
                anyhow::bail!("--ensemble-horizon needs --ensemble");
            }
            match self.execute_first {
                Some(n) => LoopMode::Queue { execute_first: n },
                None => LoopMode::Chunk,
            }
        };
        if !self.action_scale.is_finite() {
            anyhow::bail!("--action-scale must be finite, found {}", self.action_scale);
        }
        let cfg = ClosedLoopConfig {
            mode,
            robot: RobotConfig::new(robot, sticky, self.sticky_repeat, self.action_scale),
        };
        cfg.validate(horizon)?;
        Ok(cfg)
    }
}

struct AppState {
    worker: PolicyWorker,
    metadata: Bytes,
    max_bytes: usize,
    body_timeout: Duration,
    closed_loop: ClosedLoopConfig,
    /// `POST /act` sessions by name, with a use counter for eviction.
    sessions: Mutex<HashMap<String, (u64, Session)>>,
    tick: std::sync::atomic::AtomicU64,
}

pub fn run(g: &GlobalOpts, a: ServeArgs) -> Result<()> {
    if a.header_timeout == 0 || a.body_timeout == 0 {
        anyhow::bail!(
            "--header-timeout and --body-timeout must be at least 1 second (found {} and {})",
            a.header_timeout,
            a.body_timeout
        );
    }
    let bundle = a.checkpoint.open()?;
    let opts = predict_options(g, &a.sample, a.checkpoint.text_cache.clone(), false)?;
    let unnorm = a.unnorm_key.clone();
    let t0 = std::time::Instant::now();
    let worker = PolicyWorker::spawn(move || LoadedPolicy::load(bundle, unnorm, opts), a.queue)
        .context("loading the policy")?;
    tracing::info!("policy loaded in {:.1} s", t0.elapsed().as_secs_f64());
    let max_bytes = a.max_message_mib.max(1) * MIB;
    let horizon = worker.metadata()["action_horizon"].as_u64().unwrap_or(0) as usize;
    let closed_loop = a.closed_loop.config(horizon)?;
    let mut meta = worker.metadata().clone();
    meta["closed_loop"] = closed_loop.metadata();
    tracing::info!("closed loop: {}", meta["closed_loop"]);
    let state = Arc::new(AppState {
        metadata: Bytes::from(protocol::encode_metadata(&meta)),
        worker,
        max_bytes,
        body_timeout: Duration::from_secs(a.body_timeout),
        closed_loop,
        sessions: Mutex::new(HashMap::new()),
        tick: Default::default(),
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
        accept_loop(listener, app, Duration::from_secs(a.header_timeout)).await
    })
}

/// Serves connections until Ctrl-C, each over hyper's HTTP/1 (with upgrades, for the
/// websocket) with a header-read timeout: a client that sends no (or half a) request head
/// within `header_timeout`, or idles that long between keep-alive requests, is disconnected.
async fn accept_loop(
    listener: tokio::net::TcpListener,
    app: Router,
    header_timeout: Duration,
) -> Result<()> {
    use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
    use hyper_util::server::conn::auto::Builder;
    use hyper_util::service::TowerToHyperService;
    let mut builder = Builder::new(TokioExecutor::new());
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(header_timeout);
    let builder = Arc::new(builder);
    let mut stop = std::pin::pin!(tokio::signal::ctrl_c());
    loop {
        let (stream, peer) = tokio::select! {
            r = listener.accept() => match r {
                Ok(c) => c,
                Err(e) => {
                    // Out of file descriptors and the like: back off, keep serving.
                    tracing::warn!("accept failed: {e}");
                    tokio::time::sleep(Duration::from_millis(50)).await;
                    continue;
                }
            },
            _ = &mut stop => return Ok(()),
        };
        let service = TowerToHyperService::new(app.clone());
        let builder = builder.clone();
        tokio::spawn(async move {
            if let Err(e) = builder
                .serve_connection_with_upgrades(TokioIo::new(stream), service)
                .await
            {
                tracing::debug!("connection {peer}: {e}");
            }
        });
    }
}

async fn ws_handler(ws: WebSocketUpgrade, State(st): State<Arc<AppState>>) -> Response {
    ws.max_message_size(st.max_bytes)
        .max_frame_size(st.max_bytes)
        .on_upgrade(move |socket| session(socket, st))
}

/// One closed-loop step: plan (or take from the queue), then post-process.
async fn step(
    st: &AppState,
    sess: &mut Session,
    req: videovla::serve::PolicyRequest,
    keys: &protocol::LoopKeys,
) -> Result<StepReply, String> {
    let plan = sess
        .begin(&keys.step_input(&req.instruction))
        .map_err(|e| format!("bad observation: {e}"))?;
    let fresh = match plan {
        videovla::serve::closed_loop::Plan::Infer => Some(
            st.worker
                .infer(req)
                .await
                .map_err(|e| format!("inference failed: {e}"))?,
        ),
        videovla::serve::closed_loop::Plan::Queued => None,
    };
    sess.finish(fresh)
        .map_err(|e| format!("closed loop failed: {e}"))
}

/// One client: metadata first, then observation -> actions until it closes or sends garbage.
/// Each connection is one closed-loop session (a new connection is a new episode).
async fn session(mut ws: WebSocket, st: Arc<AppState>) {
    if ws.send(Message::Binary(st.metadata.clone())).await.is_err() {
        return;
    }
    let mut sess = Session::new(st.closed_loop.clone());
    let robot = st.closed_loop.robot.robot.name();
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
        let (req, keys) = match protocol::decode_step(&bytes) {
            Ok(r) => r,
            Err(e) => return fail(ws, format!("bad observation: {e}")).await,
        };
        match step(&st, &mut sess, req, &keys).await {
            Ok(reply) => {
                let frame = protocol::encode_step_reply(&reply, robot);
                if ws.send(Message::Binary(Bytes::from(frame))).await.is_err() {
                    return;
                }
            }
            Err(e) => return fail(ws, e).await,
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

impl AppState {
    /// Takes a named session out of the map (a fresh one if unknown); [`AppState::put_session`]
    /// puts it back. Concurrent requests on one name each see their own copy.
    fn take_session(&self, name: Option<&str>) -> Session {
        let found = name.and_then(|n| {
            self.sessions
                .lock()
                .unwrap_or_else(|p| p.into_inner())
                .remove(n)
        });
        found.map_or_else(|| Session::new(self.closed_loop.clone()), |(_, s)| s)
    }

    fn put_session(&self, name: String, s: Session) {
        use std::sync::atomic::Ordering;
        let t = self.tick.fetch_add(1, Ordering::Relaxed);
        let mut map = self.sessions.lock().unwrap_or_else(|p| p.into_inner());
        if map.len() >= MAX_HTTP_SESSIONS && !map.contains_key(&name) {
            if let Some(old) = map
                .iter()
                .min_by_key(|(_, (t, _))| *t)
                .map(|(k, _)| k.clone())
            {
                map.remove(&old);
            }
        }
        map.insert(name, (t, s));
    }
}

/// The `POST /act` body, refused up front when its declared length is over the limit and cut
/// off when it does not arrive within the body timeout.
async fn read_body(st: &AppState, req: Request) -> Result<Bytes, Response> {
    let err = |status: StatusCode, msg: String| json(status, serde_json::json!({ "error": msg }));
    let declared = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if let Some(n) = declared.filter(|&n| n > st.max_bytes as u64) {
        return Err(err(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!(
                "body of {n} bytes is over the {} byte limit (--max-message-mib)",
                st.max_bytes
            ),
        ));
    }
    let body = axum::body::to_bytes(req.into_body(), st.max_bytes);
    match tokio::time::timeout(st.body_timeout, body).await {
        Ok(Ok(b)) => Ok(b),
        Ok(Err(e)) => Err(err(
            StatusCode::PAYLOAD_TOO_LARGE,
            format!("cannot read the body (limit {} bytes): {e}", st.max_bytes),
        )),
        Err(_) => Err(err(
            StatusCode::REQUEST_TIMEOUT,
            format!(
                "the body did not arrive within {} s",
                st.body_timeout.as_secs()
            ),
        )),
    }
}

async fn act_handler(State(st): State<Arc<AppState>>, req: Request) -> Response {
    let body = match read_body(&st, req).await {
        Ok(b) => b,
        Err(r) => return r,
    };
    let (req, keys) = match protocol::parse_act_step(&body) {
        Ok(r) => r,
        Err(e) => {
            return json(
                StatusCode::BAD_REQUEST,
                serde_json::json!({ "error": e.to_string() }),
            )
        }
    };
    let robot = st.closed_loop.robot.robot.name();
    let mut sess = st.take_session(keys.session.as_deref());
    let r = step(&st, &mut sess, req, &keys).await;
    if let Some(name) = keys.session.clone() {
        st.put_session(name, sess);
    }
    match r {
        Ok(r) => json(
            StatusCode::OK,
            protocol::act_step_reply(&r, robot, keys.session.as_deref()),
        ),
        // Bad keys/ids are caught here too (unknown unnorm_key, robot_id out of range).
        Err(e) => json(
            StatusCode::UNPROCESSABLE_ENTITY,
            serde_json::json!({ "error": e }),
        ),
    }
}
