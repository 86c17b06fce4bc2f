//! The MP4 files videovla writes are read back by an independent decoder (FFmpeg's `ffprobe`),
//! with the right codec, frame count, size and frame rate. `.ci/run` installs FFmpeg; on a
//! developer machine without it the test says so and passes only when not under CI.

use image::RgbImage;
use std::process::Command;

fn ffprobe_available() -> bool {
    Command::new("ffprobe")
        .arg("-version")
        .output()
        .is_ok_and(|o| o.status.success())
}

fn clip(n: usize, w: u32, h: u32) -> Vec<RgbImage> {
    (0..n)
        .map(|t| {
            RgbImage::from_fn(w, h, |x, y| {
                image::Rgb([(x * 3 + t as u32 * 5) as u8, (y * 2) as u8, 90])
            })
        })
        .collect()
}

#[test]
fn ffprobe_reads_our_mp4() {
    if !ffprobe_available() {
        assert!(
            std::env::var_os("CI").is_none(),
            "ffprobe is required under CI (.ci/run installs ffmpeg)"
        );
        eprintln!("ffprobe not found: skipping the independent-decoder check");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("imagined.mp4");
    videovla::video::write_mp4(&path, &clip(49, 256, 256), 8.0).unwrap();
    let out = Command::new("ffprobe")
        .args([
            "-v",
            "error",
            "-select_streams",
            "v:0",
            "-count_frames",
            "-show_entries",
            "stream=codec_name,width,height,nb_read_frames,avg_frame_rate",
            "-of",
            "json",
        ])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "ffprobe failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let s = &j["streams"][0];
    assert_eq!(s["codec_name"], "h264");
    assert_eq!(s["width"], 256);
    assert_eq!(s["height"], 256);
    assert_eq!(s["nb_read_frames"], "49");
    assert_eq!(s["avg_frame_rate"], "8/1");

    // A full decode by FFmpeg reports no errors.
    let dec = Command::new("ffmpeg")
        .args(["-v", "error", "-i"])
        .arg(&path)
        .args(["-f", "null", "-"])
        .output()
        .unwrap();
    assert!(
        dec.status.success() && dec.stderr.is_empty(),
        "ffmpeg decode: {}",
        String::from_utf8_lossy(&dec.stderr)
    );
}
