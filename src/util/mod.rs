//! Infrastructure shared by every layer: allocator tuning ([`alloc`]), f32 access to CPU storage for
//! custom kernels ([`cpu`]), atomic file writes ([`fs`]), process measurements
//! ([`proc`]), the seeded random streams ([`rng`]), message helpers ([`text`]) and finiteness
//! checks on model outputs ([`finite`]) and the worker-thread count fixed at start-up ([`threads`]).

pub mod alloc;
pub mod cpu;
pub mod finite;
pub mod fs;
pub mod proc;
pub mod rng;
pub mod text;
pub mod threads;

pub use finite::ensure_finite;
pub use text::{did_you_mean, edit_distance, human_bytes};
