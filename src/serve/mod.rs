//! Policy serving, minus the sockets: a [`policy::LoadedPolicy`] that keeps the tokenizer, VAE
//! and DiT loaded, a worker thread that runs it off the async executor in request order, and
//! the wire formats (openpi's msgpack-numpy, OpenVLA-style `POST /act` JSON). The listening
//! server itself (axum) lives at the CLI edge, `src/cli/serve.rs`. Closed-loop state (action
//! chunking, CogACT's adaptive ensemble, per-robot post-processing) is in [`closed_loop`] and
//! [`robot`].

pub mod closed_loop;
pub mod msgpack_numpy;
pub mod policy;
pub mod protocol;
pub mod robot;

pub use closed_loop::{ClosedLoopConfig, LoopMode, Session, StepInput, StepReply};
pub use policy::{LoadedPolicy, PolicyReply, PolicyRequest, PolicyWorker, ServerTiming};
