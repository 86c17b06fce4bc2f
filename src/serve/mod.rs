//! Policy serving, minus the sockets: a [`policy::LoadedPolicy`] that keeps the tokenizer, VAE
//! and DiT loaded, a worker thread that runs it off the async executor in request order, and
//! the wire formats (openpi's msgpack-numpy, OpenVLA-style `POST /act` JSON). The listening
//! server itself (axum) lives at the CLI edge, `src/cli/serve.rs`.

pub mod msgpack_numpy;
pub mod policy;
pub mod protocol;

pub use policy::{LoadedPolicy, PolicyReply, PolicyRequest, PolicyWorker, ServerTiming};
