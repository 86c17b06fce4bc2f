//! `videovla motion-similarity` on synthetic H.264 videos: textured blobs moving over a static
//! textured background. A video scored against itself is ≈ 1, against its time reversal < 0
//! (every matched trajectory runs the other way), and a re-rendering with the same motion over
//! another background stays high while different motion scores lower.

mod common;

use common::{stderr, stdout, videovla};
use image::RgbImage;
use std::path::Path;

const SIZE: u32 = 128;
const FRAMES: usize = 20;

fn tex(x: f32, y: f32, a: f32, b: f32) -> f32 {
    ((a * x + b * y).sin() * (b * x - a * 0.7 * y).cos() + 0.5 * (0.9 * a * x - 1.3 * b * y).sin())
        * 0.5
}

/// Blob centres at frame t for a motion pattern (pixels).
fn centres(t: f32, pattern: u32) -> [(f32, f32); 3] {
    match pattern {
        0 => [
            (30.0 + 1.6 * t, 40.0),
            (95.0, 95.0 - 1.3 * t),
            (40.0 + 1.0 * t, 92.0 - 0.8 * t),
        ],
        _ => [
            (30.0, 40.0 + 1.5 * t),
            (95.0 - 1.4 * t, 95.0),
            (40.0 + 1.2 * t, 92.0),
        ],
    }
}

fn render(pattern: u32, background: f32) -> Vec<RgbImage> {
    (0..FRAMES)
        .map(|t| {
            let cs = centres(t as f32, pattern);
            RgbImage::from_fn(SIZE, SIZE, |x, y| {
                let (xf, yf) = (x as f32, y as f32);
                let mut v = 0.5 + 0.35 * tex(xf, yf, 0.12 * background, 0.15);
                for (k, &(cx, cy)) in cs.iter().enumerate() {
                    let (dx, dy) = (xf - cx, yf - cy);
                    let r = (dx * dx + dy * dy).sqrt();
                    let w = (1.0 - (r - 13.0) / 2.0).clamp(0.0, 1.0);
                    if w > 0.0 {
                        // Texture in the blob's own coordinates: it moves with the blob.
                        let o = 0.5 + 0.45 * tex(dx + 7.0 * k as f32, dy, 0.45, 0.37);
                        v = v * (1.0 - w) + o * w;
                    }
                }
                let g = (v.clamp(0.0, 1.0) * 255.0) as u8;
                image::Rgb([g, g.saturating_add(10), g / 2 + 60])
            })
        })
        .collect()
}

fn score(dir: &Path, a: &[RgbImage], b: &[RgbImage], name: &str) -> serde_json::Value {
    let (pa, pb) = (
        dir.join(format!("{name}_a.mp4")),
        dir.join(format!("{name}_b.mp4")),
    );
    videovla::video::write_mp4(&pa, a, 8.0).unwrap();
    videovla::video::write_mp4(&pb, b, 8.0).unwrap();
    let out = videovla(&[
        "-q",
        "motion-similarity",
        "--imagined",
        pa.to_str().unwrap(),
        "--executed",
        pb.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "{name}: {}", stderr(&out));
    let v: serde_json::Value = serde_json::from_str(stdout(&out).trim()).unwrap();
    eprintln!(
        "{name}: similarity {} (foreground {} / {}, matched {}, {:.0} ms)",
        v["similarity"],
        v["foreground_imagined"],
        v["foreground_executed"],
        v["matched"],
        v["elapsed_ms"].as_f64().unwrap_or(0.0)
    );
    v
}

#[test]
fn self_reversal_and_other_motion() {
    let dir = tempfile::tempdir().unwrap();
    let video = render(0, 1.0);
    let mut reversed = video.clone();
    reversed.reverse();

    let same = score(dir.path(), &video, &video, "self");
    let s = same["similarity"].as_f64().unwrap();
    assert!(s > 0.99, "self similarity {s}");
    // Background tracks are static and discarded; the blobs' tracks remain.
    assert!(
        same["foreground_imagined"].as_u64().unwrap() >= 10,
        "{same}"
    );
    assert!(
        same["foreground_imagined"].as_u64() < same["tracked_imagined"].as_u64(),
        "{same}"
    );

    let rev = score(dir.path(), &video, &reversed, "reversed");
    let r = rev["similarity"].as_f64().unwrap();
    assert!(r < 0.0, "time-reversed similarity {r}");

    let rerendered = score(dir.path(), &video, &render(0, 2.3), "same-motion");
    let other = score(dir.path(), &video, &render(1, 1.0), "other-motion");
    let (m, o) = (
        rerendered["similarity"].as_f64().unwrap(),
        other["similarity"].as_f64().unwrap(),
    );
    assert!(m > 0.9, "same motion, other background: {m}");
    assert!(
        o < m - 0.2,
        "different motion {o} should score clearly below {m}"
    );

    // A static video has no foreground: the metric is undefined, not a number.
    let still = vec![video[0].clone(); FRAMES];
    let none = score(dir.path(), &video, &still, "static");
    assert!(none["similarity"].is_null(), "{none}");
}

#[test]
fn bad_inputs_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let out = videovla(&[
        "motion-similarity",
        "--imagined",
        dir.path().join("missing.mp4").to_str().unwrap(),
        "--executed",
        dir.path().join("missing.mp4").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(stderr(&out).contains("missing.mp4"), "{}", stderr(&out));
}
