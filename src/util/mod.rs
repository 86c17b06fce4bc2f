//! Infrastructure shared by every layer: atomic file writes ([`fs`]), process measurements
//! ([`proc`]), the seeded random streams ([`rng`]) and message helpers ([`text`]).

pub mod fs;
pub mod proc;
pub mod rng;
pub mod text;

pub use text::{did_you_mean, edit_distance, human_bytes};
