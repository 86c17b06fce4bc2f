//! The paper's imagination–execution *motion similarity* (VideoVLA §4.4 "Motion Similarity"):
//! keypoints on the first frame, foreground only, tracked through the video, trajectories of the
//! two videos matched with the Hungarian algorithm, mean cosine similarity of matched
//! trajectories. The paper uses SIFT + SAM + SAM-PT; this reimplementation uses light, dependency
//! free substitutes:
//!
//! - keypoints: Shi–Tomasi corners ([`klt::good_features`]) on the first frame;
//! - tracking: pyramidal Lucas–Kanade frame to frame with a forward–backward check
//!   ([`klt::track`]); a point lost in any frame is dropped (only full-length trajectories are
//!   compared);
//! - foreground: *by motion* — tracks whose largest displacement from their start is below
//!   `min_motion` pixels are static background and discarded (no segmenter; the same rule on
//!   both videos);
//! - matching: Hungarian ([`hungarian::assign`]) on the distance between trajectory start points
//!   (normalised coordinates), so points on the same part of the scene are paired;
//! - similarity: the cosine between the two flattened displacement-from-start sequences
//!   `[(x_t - x_0, y_t - y_0)]_{t=1..T-1}` of each matched pair, averaged over pairs.
//!
//! Both videos are brought to the model's view first: every frame is resized to cover
//! `size x size` and centre-cropped (what the policy sees, [`crate::data::image::resize_cover_crop`]),
//! and both are resampled to the same number of frames (the shorter one's, or `frames`).

use super::hungarian;
use super::klt::{self, CornerParams, Gray, LkParams, Pyramid};
use crate::data::image::{resize_cover_crop, Rgb8};
use crate::{Error, Result};
use image::RgbImage;

/// ITU-R BT.601 luma weights (what OpenCV's RGB2GRAY uses).
const LUMA: [f32; 3] = [0.299, 0.587, 0.114];
/// Fewest frames a trajectory needs (a start and at least one displacement).
pub const MIN_FRAMES: usize = 2;

/// Metric settings.
#[derive(Debug, Clone, PartialEq)]
pub struct MotionParams {
    /// Working resolution (square, as the model's input).
    pub size: usize,
    /// Frames both videos are resampled to (None: the shorter video's count).
    pub frames: Option<usize>,
    /// Foreground threshold: largest displacement from the start, in working pixels.
    pub min_motion: f32,
    /// Matched pairs whose start points are farther apart than this (fraction of the image side)
    /// are left out (None: keep every pair the assignment makes).
    pub max_match_distance: Option<f32>,
    pub corners: CornerParams,
    pub lk: LkParams,
}

impl Default for MotionParams {
    fn default() -> Self {
        Self {
            size: 256,
            frames: None,
            min_motion: 2.0,
            max_match_distance: None,
            corners: CornerParams::default(),
            lk: LkParams::default(),
        }
    }
}

/// Full-length point trajectories of one video, in working pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Tracks {
    /// Corners detected on the first frame.
    pub detected: usize,
    /// `[track][t] = (x, y)` for the points tracked through every frame.
    pub tracks: Vec<Vec<(f32, f32)>>,
}

impl Tracks {
    /// Largest displacement of each track from its start.
    pub fn motion(&self) -> Vec<f32> {
        self.tracks
            .iter()
            .map(|t| {
                let p0 = t[0];
                t.iter()
                    .map(|p| (p.0 - p0.0).hypot(p.1 - p0.1))
                    .fold(0f32, f32::max)
            })
            .collect()
    }
}

/// One matched pair.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MatchedPair {
    pub imagined: usize,
    pub executed: usize,
    pub start_distance: f32,
    pub cosine: f32,
}

/// The metric and what it was computed from.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct MotionReport {
    /// Mean cosine similarity of matched foreground trajectories, in [-1, 1]; None when either
    /// video has no moving foreground point (the metric is undefined).
    pub similarity: Option<f32>,
    pub frames: usize,
    pub size: usize,
    pub corners_imagined: usize,
    pub corners_executed: usize,
    pub tracked_imagined: usize,
    pub tracked_executed: usize,
    pub foreground_imagined: usize,
    pub foreground_executed: usize,
    pub matched: usize,
    pub pairs: Vec<MatchedPair>,
}

/// An RGB frame -> the model's square view in grayscale [0, 1].
pub fn to_gray_view(img: &RgbImage, size: usize) -> Gray {
    let rgb = Rgb8 {
        width: img.width() as usize,
        height: img.height() as usize,
        data: img.as_raw().clone(),
    };
    let chw = resize_cover_crop(&rgb, size, size);
    let n = size * size;
    let data = (0..n)
        .map(|i| {
            let g: f32 = (0..3).map(|c| LUMA[c] * (chw[c * n + i] + 1.0) * 0.5).sum();
            g.clamp(0.0, 1.0)
        })
        .collect();
    Gray::new(size, size, data)
}

/// Indices of `n` frames spread evenly over `len` (first and last included).
pub fn resample_indices(len: usize, n: usize) -> Vec<usize> {
    if n <= 1 || len <= 1 {
        return vec![0; n.min(1)];
    }
    (0..n)
        .map(|i| ((i as f64 * (len - 1) as f64 / (n - 1) as f64).round() as usize).min(len - 1))
        .collect()
}

/// Detects corners on the first frame and tracks them through every frame.
pub fn track_video(frames: &[Gray], p: &MotionParams) -> Result<Tracks> {
    if frames.len() < MIN_FRAMES {
        return Err(Error::msg(format!(
            "motion tracking needs at least {MIN_FRAMES} frames, found {}",
            frames.len()
        )));
    }
    let border = p.lk.win_radius + 1;
    let start = klt::good_features(&frames[0], &p.corners, border);
    let detected = start.len();
    let mut tracks: Vec<Vec<(f32, f32)>> = start.iter().map(|&s| vec![s]).collect();
    let mut prev = Pyramid::new(&frames[0], p.lk.max_level, p.lk.win_radius);
    for f in &frames[1..] {
        let next = Pyramid::new(f, p.lk.max_level, p.lk.win_radius);
        let pts: Vec<(f32, f32)> = tracks
            .iter()
            .map(|t| *t.last().expect("non-empty"))
            .collect();
        let moved = klt::track(&prev, &next, &pts, &p.lk);
        tracks = tracks
            .into_iter()
            .zip(moved)
            .filter_map(|(mut t, q)| {
                t.push(q?);
                Some(t)
            })
            .collect();
        prev = next;
    }
    Ok(Tracks { detected, tracks })
}

fn displacement(t: &[(f32, f32)], size: f32) -> Vec<f32> {
    let p0 = t[0];
    t[1..]
        .iter()
        .flat_map(|p| [(p.0 - p0.0) / size, (p.1 - p0.1) / size])
        .collect()
}

fn cosine(a: &[f32], b: &[f32]) -> f32 {
    let dot: f64 = a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum();
    let na: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    let nb: f64 = b.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
    if na == 0.0 || nb == 0.0 {
        0.0
    } else {
        (dot / (na * nb)) as f32
    }
}

/// The metric between two videos' frames (the imagination and the execution).
pub fn motion_similarity(
    imagined: &[RgbImage],
    executed: &[RgbImage],
    p: &MotionParams,
) -> Result<MotionReport> {
    if p.size < 32 {
        return Err(Error::msg(format!(
            "motion similarity: size {} is too small (>= 32)",
            p.size
        )));
    }
    let n = p
        .frames
        .unwrap_or_else(|| imagined.len().min(executed.len()));
    for (name, v) in [("imagined", imagined), ("executed", executed)] {
        if v.len() < MIN_FRAMES {
            return Err(Error::msg(format!(
                "{name} video has {} frames; the metric needs at least {MIN_FRAMES}",
                v.len()
            )));
        }
    }
    if n < MIN_FRAMES {
        return Err(Error::msg(format!(
            "frames = {n}: need at least {MIN_FRAMES}"
        )));
    }
    let view = |v: &[RgbImage]| -> Vec<Gray> {
        resample_indices(v.len(), n)
            .into_iter()
            .map(|i| to_gray_view(&v[i], p.size))
            .collect()
    };
    let ta = track_video(&view(imagined), p)?;
    let tb = track_video(&view(executed), p)?;
    let fg = |t: &Tracks| -> Vec<usize> {
        t.motion()
            .iter()
            .enumerate()
            .filter(|(_, m)| **m >= p.min_motion)
            .map(|(i, _)| i)
            .collect()
    };
    let (fa, fb) = (fg(&ta), fg(&tb));
    let size = p.size as f32;
    let mut report = MotionReport {
        similarity: None,
        frames: n,
        size: p.size,
        corners_imagined: ta.detected,
        corners_executed: tb.detected,
        tracked_imagined: ta.tracks.len(),
        tracked_executed: tb.tracks.len(),
        foreground_imagined: fa.len(),
        foreground_executed: fb.len(),
        matched: 0,
        pairs: Vec::new(),
    };
    if fa.is_empty() || fb.is_empty() {
        tracing::warn!(
            "motion similarity undefined: {} / {} moving foreground tracks (imagined / executed; min motion {} px)",
            fa.len(),
            fb.len(),
            p.min_motion
        );
        return Ok(report);
    }
    let start = |t: &Tracks, i: usize| (t.tracks[i][0].0 / size, t.tracks[i][0].1 / size);
    let cost = ndarray::Array2::from_shape_fn((fa.len(), fb.len()), |(r, c)| {
        let (a, b) = (start(&ta, fa[r]), start(&tb, fb[c]));
        ((a.0 - b.0) as f64).hypot((a.1 - b.1) as f64)
    });
    let pairs = hungarian::assign(cost.view())?;
    for (r, c) in pairs {
        let d = cost[[r, c]] as f32;
        if p.max_match_distance.is_some_and(|m| d > m) {
            continue;
        }
        let (i, j) = (fa[r], fb[c]);
        let cos = cosine(
            &displacement(&ta.tracks[i], size),
            &displacement(&tb.tracks[j], size),
        );
        report.pairs.push(MatchedPair {
            imagined: i,
            executed: j,
            start_distance: d,
            cosine: cos,
        });
    }
    report.matched = report.pairs.len();
    if report.matched > 0 {
        let s: f64 = report.pairs.iter().map(|q| q.cosine as f64).sum();
        report.similarity = Some((s / report.matched as f64) as f32);
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resampling_spans_the_video() {
        assert_eq!(resample_indices(49, 5), vec![0, 12, 24, 36, 48]);
        assert_eq!(resample_indices(3, 3), vec![0, 1, 2]);
        assert_eq!(resample_indices(10, 1), vec![0]);
    }

    #[test]
    fn cosine_of_opposite_and_equal_motion() {
        let t = vec![(0.0, 0.0), (1.0, 0.5), (2.0, 1.0)];
        let r: Vec<(f32, f32)> = t.iter().map(|p| (-p.0, -p.1)).collect();
        assert!((cosine(&displacement(&t, 1.0), &displacement(&t, 1.0)) - 1.0).abs() < 1e-6);
        assert!((cosine(&displacement(&t, 1.0), &displacement(&r, 1.0)) + 1.0).abs() < 1e-6);
        assert_eq!(cosine(&[0.0, 0.0], &[1.0, 0.0]), 0.0);
    }
}
