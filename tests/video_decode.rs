//! Video decoding against PyAV/FFmpeg on the `video_streams` fixtures (LeRobot's H.264 encoder
//! settings; an AV1 stream with hierarchical GOPs), seeking, and corrupt AV1 input.

mod common;

use image::RgbImage;
use videovla::video::decode::{sniff_codec, VideoCodec, VideoTrack};

fn max_mean(a: &[RgbImage], want: &[u8]) -> (u8, f64) {
    let (mut max, mut sum) = (0u8, 0u64);
    for (x, y) in a.iter().flat_map(|f| f.as_raw().iter()).zip(want) {
        max = max.max(x.abs_diff(*y));
        sum += u64::from(x.abs_diff(*y));
    }
    (max, sum as f64 / want.len() as f64)
}

/// Full decode vs PyAV, then every seek (each first frame, mid-GOP included, to itself, +3 and
/// the end) returns exactly the frames of the full decode.
fn check_stream(name: &str) {
    let m = common::manifest("video_streams");
    let s = m["streams"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["tensor"] == name)
        .unwrap_or_else(|| panic!("stream {name} not in the manifest"));
    let path = common::fixture("video_streams").join(s["file"].as_str().unwrap());
    let refs = common::load_tensors(&common::fixture("video_streams/reference.safetensors"));
    let want = refs[name].clone();
    let (n, h, w, _) = want.dims4().unwrap();
    let want = want.flatten_all().unwrap().to_vec1::<u8>().unwrap();
    let codec = sniff_codec(&path).unwrap();
    match s["codec"].as_str().unwrap() {
        "h264" => assert_eq!(codec, VideoCodec::H264),
        "av1" => assert_eq!(codec, VideoCodec::Av1),
        c => panic!("codec {c}"),
    }
    let mut t = VideoTrack::open(&path).unwrap();
    assert_eq!((t.len(), t.width as usize, t.height as usize), (n, w, h));
    let all = t.frames(0, n - 1).unwrap();
    let (max, mean) = max_mean(&all, &want);
    println!("{name}: videovla vs PyAV rgb24: max |diff| {max}, mean {mean:.3} over {n} frames");
    // Decoding is bit-exact for both codecs; FFmpeg's SIMD YUV->RGB rounds differently (max 2).
    assert!(max <= 2 && mean < 0.8, "{name}: max {max} mean {mean}");
    for first in 0..n {
        for last in [first, (first + 3).min(n - 1), n - 1] {
            let got = t.frames(first, last).unwrap();
            assert_eq!(got.len(), last - first + 1);
            for (k, f) in got.iter().enumerate() {
                assert!(
                    f == &all[first + k],
                    "{name} frames({first}, {last}): frame {}",
                    first + k
                );
            }
        }
    }
    assert!(t.frames(0, n).is_err(), "past the end");
    // The whole-file reader used for user videos (motion similarity) goes the same way.
    assert_eq!(videovla::video::read_mp4_frames(&path).unwrap(), all);
}

/// libx264 as LeRobot runs it (g=2, High, reorder delay 1): openh264 with the crate's default
/// flush-after-decode fails on the fourth GOP (`dsOutOfMemory`); ours decodes all 24 frames.
#[test]
fn h264_as_lerobot_encodes_it() {
    check_stream("h264_lerobot");
}

/// AV1 with key frames every 8 frames and hidden alt-ref frames, through rav1d.
#[cfg(feature = "av1")]
#[test]
fn av1_seeks_into_hierarchical_gops() {
    check_stream("av1_long_gop");
}

/// Flipped bits inside the AV1 samples (300 seeded variants, 1-8 flips each): every decode
/// returns frames or an error naming the file, and the process survives (rav1d aborts on decode
/// errors with one frame context, memorysafety/rav1d#1497: this test binary would die).
#[cfg(feature = "av1")]
#[test]
fn corrupt_av1_is_an_error_not_an_abort() {
    const VARIANTS: u64 = 300;
    let src = std::fs::read(common::fixture("video_streams/av1_long_gop.mp4")).unwrap();
    let at = src.windows(4).position(|w| w == b"mdat").unwrap();
    let size = u32::from_be_bytes(src[at - 4..at].try_into().unwrap()) as usize;
    let (lo, hi) = (at + 4, at - 4 + size);
    let dir = tempfile::tempdir().unwrap();
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        rng
    };
    let (mut errors, mut decoded) = (0, 0);
    for v in 0..VARIANTS {
        let mut b = src.clone();
        for _ in 0..1 + next() % 8 {
            let i = lo + (next() as usize) % (hi - lo);
            b[i] ^= 1 << (next() % 8);
        }
        let p = dir.path().join(format!("v{v}.mp4"));
        std::fs::write(&p, &b).unwrap();
        let mut t = VideoTrack::open(&p).unwrap();
        match t.frames(0, t.len() - 1) {
            Ok(f) => {
                assert_eq!(f.len(), t.len());
                decoded += 1;
            }
            Err(e) => {
                assert!(e.to_string().contains(&format!("v{v}.mp4")), "{e}");
                errors += 1;
            }
        }
    }
    println!("{VARIANTS} corrupt variants: {errors} errors, {decoded} decoded (with damage)");
    assert!(errors > 0, "no variant was detected as corrupt");
}
