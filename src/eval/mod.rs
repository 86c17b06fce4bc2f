//! Evaluation metrics. [`motion`]: the paper's imagination–execution motion similarity, built
//! from [`klt`] (Shi–Tomasi corners, pyramidal Lucas–Kanade) and [`hungarian`] (assignment).

pub mod hungarian;
pub mod klt;
pub mod motion;
pub mod report;

pub use motion::{motion_similarity, MotionParams, MotionReport};
