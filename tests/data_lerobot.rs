//! A LeRobot v3.0 dataset written by the `lerobot` package (scripts/fixtures/lerobot.py) reads
//! back identically to what `LeRobotDataset.__getitem__` returns.

mod common;

use videovla::data::image::decode_rgb;
use videovla::data::lerobot::LeRobotDataset;
use videovla::data::registry::Registry;
use videovla::data::rlds::{ReadOptions, Values};
use videovla::data::source::OpenedDataset;

#[test]
fn reads_back_what_lerobot_returns() {
    let m = common::manifest("lerobot");
    assert_eq!(m["codebase_version"], "v3.0");
    let refs = common::load_tensors(&common::fixture("lerobot/reference.safetensors"));
    let root = common::fixture("lerobot").join(m["root"].as_str().unwrap());
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(
        ds.num_episodes() as u64,
        m["num_episodes"].as_u64().unwrap()
    );
    assert_eq!(ds.info.fps, 3.0);
    let tasks = m["tasks"].as_array().unwrap();
    let col = |k: &str| refs[k].flatten_all().unwrap();
    let (action, state) = (
        col("action").to_vec1::<f32>().unwrap(),
        col("observation.state").to_vec1::<f32>().unwrap(),
    );
    let ts = col("timestamp").to_vec1::<f32>().unwrap();
    let (fi, gi) = (
        col("frame_index").to_vec1::<i64>().unwrap(),
        col("index").to_vec1::<i64>().unwrap(),
    );
    let img = refs["observation.images.image"].clone();
    let (_, c, h, w) = img.dims4().unwrap();
    let img = img.flatten_all().unwrap().to_vec1::<u8>().unwrap();
    let mut row = 0usize;
    for e in 0..ds.num_episodes() {
        let ep = ds.episode(e, "task").unwrap();
        let n = ep.num_steps;
        let Values::F32 { data, shape } = &ep.steps["action"] else {
            panic!("action")
        };
        assert_eq!(shape, &vec![7]);
        assert_eq!(
            data[..],
            action[row * 7..(row + n) * 7],
            "episode {e} action"
        );
        let Values::F32 { data, .. } = &ep.steps["observation.state"] else {
            panic!("state")
        };
        assert_eq!(data[..], state[row * 8..(row + n) * 8], "episode {e} state");
        let Values::F32 { data, .. } = &ep.steps["timestamp"] else {
            panic!("timestamp")
        };
        assert_eq!(data[..], ts[row..row + n]);
        let Values::I64 { data, .. } = &ep.steps["frame_index"] else {
            panic!("frame_index")
        };
        assert_eq!(data[..], fi[row..row + n]);
        let Values::I64 { data, .. } = &ep.steps["index"] else {
            panic!("index")
        };
        assert_eq!(data[..], gi[row..row + n]);
        let Values::Text(t) = &ep.steps["task"] else {
            panic!("task")
        };
        for (j, s) in t.iter().enumerate() {
            assert_eq!(s, tasks[row + j].as_str().unwrap());
        }
        let Values::Images(ims) = &ep.steps["observation.images.image"] else {
            panic!("images")
        };
        for (j, b) in ims.iter().enumerate() {
            let rgb = decode_rgb(b).unwrap();
            assert_eq!((rgb.height, rgb.width), (h, w));
            // Reference is CHW; ours HWC. PNG is lossless: exact.
            let base = (row + j) * c * h * w;
            for y in 0..h {
                for x in 0..w {
                    for ch in 0..c {
                        assert_eq!(
                            rgb.data[(y * w + x) * 3 + ch],
                            img[base + (ch * h + y) * w + x],
                            "ep {e} frame {j}"
                        );
                    }
                }
            }
        }
        row += n;
    }
    assert_eq!(row as u64, m["num_frames"].as_u64().unwrap());
}

#[test]
fn lerobot_goes_through_the_registry() {
    let m = common::manifest("lerobot");
    let root = common::fixture("lerobot").join(m["root"].as_str().unwrap());
    let dir = tempfile::tempdir().unwrap();
    let reg = dir.path().join("reg.json");
    std::fs::write(&reg, r#"{"rt1_tiny": {"format": "lerobot", "image_key": "observation.images.image",
        "instruction_key": "task", "fps": null, "transform": {"action_keys": ["action"], "gripper": "absolute"}}}"#).unwrap();
    let ds = OpenedDataset::open(
        &root,
        "rt1_tiny",
        &Registry::with_file(&reg).unwrap(),
        ReadOptions::default(),
    )
    .unwrap();
    assert_eq!(ds.fps, Some(3.0));
    let (_, std) = ds.episode(0).unwrap();
    assert_eq!(std.actions.len(), 12);
    let out = dir.path().join("s.json");
    let o = common::videovla(&[
        "-q",
        "stats",
        "--data",
        root.to_str().unwrap(),
        "--dataset",
        "rt1_tiny",
        "--registry",
        reg.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The v2.x layout (one parquet per episode, jsonl metadata), laid out from the v3.0 fixture's
/// own data file: the reader filters rows by `episode_index`, so each episode reads the same.
#[test]
fn reads_the_v2_layout() {
    let m = common::manifest("lerobot");
    let root = common::fixture("lerobot").join(m["root"].as_str().unwrap());
    let v3 = LeRobotDataset::open(&root).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let v2 = dir.path();
    std::fs::create_dir_all(v2.join("meta")).unwrap();
    std::fs::create_dir_all(v2.join("data/chunk-000")).unwrap();
    let mut info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(root.join("meta/info.json")).unwrap())
            .unwrap();
    info["codebase_version"] = "v2.1".into();
    info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet".into();
    std::fs::write(v2.join("meta/info.json"), info.to_string()).unwrap();
    let data = root.join("data/chunk-000/file-000.parquet");
    let (mut eps, mut tasks) = (String::new(), String::new());
    for e in 0..v3.num_episodes() {
        let n = v3.episode(e, "task").unwrap().num_steps;
        eps += &format!("{{\"episode_index\": {e}, \"tasks\": [], \"length\": {n}}}\n");
        std::fs::copy(
            &data,
            v2.join(format!("data/chunk-000/episode_{e:06}.parquet")),
        )
        .unwrap();
    }
    for (i, t) in &v3.tasks {
        tasks += &serde_json::json!({"task_index": i, "task": t}).to_string();
        tasks.push('\n');
    }
    std::fs::write(v2.join("meta/episodes.jsonl"), eps).unwrap();
    std::fs::write(v2.join("meta/tasks.jsonl"), tasks).unwrap();
    let old = LeRobotDataset::open(v2).unwrap();
    assert_eq!(old.num_episodes(), v3.num_episodes());
    for e in 0..v3.num_episodes() {
        assert_eq!(
            old.episode(e, "task").unwrap(),
            v3.episode(e, "task").unwrap(),
            "episode {e}"
        );
    }
}

/// Frames of the video feature of fixture `group` decoded in Rust (frame
/// round((from_timestamp + timestamp)·fps)) against what LeRobot's reader returned (PyAV/FFmpeg):
/// (max |diff|, mean |diff|) over all frames.
fn video_feature_vs_lerobot(group: &str) -> (u8, f64) {
    let m = common::manifest(group);
    let refs = common::load_tensors(&common::fixture(&format!("{group}/reference.safetensors")));
    let root = common::fixture(group).join(m["root"].as_str().unwrap());
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.video_keys(), vec!["observation.images.image"]);
    let want = refs["lerobot_frames"].clone();
    let (n, h, w, c) = want.dims4().unwrap();
    let want = want.flatten_all().unwrap().to_vec1::<u8>().unwrap();
    let frame_len = h * w * c;
    let (mut row, mut max, mut sum, mut count) = (0usize, 0u8, 0u64, 0u64);
    for e in 0..ds.num_episodes() {
        let ep = ds.episode(e, "task").unwrap();
        let Values::Images(imgs) = ep.step("observation.images.image").unwrap() else {
            panic!("video feature not exposed as images")
        };
        for bytes in imgs {
            let img = decode_rgb(bytes).unwrap();
            assert_eq!((img.height, img.width), (h, w));
            let r = &want[row * frame_len..(row + 1) * frame_len];
            for (a, b) in img.data.iter().zip(r) {
                let d = a.abs_diff(*b);
                max = max.max(d);
                sum += u64::from(d);
                count += 1;
            }
            row += 1;
        }
    }
    assert_eq!(row, n, "one frame per dataset row");
    let mean = sum as f64 / count as f64;
    println!("{group}: Rust vs PyAV/FFmpeg rgb24: max |diff| {max}, mean |diff| {mean:.3} over {n} frames");
    windows_through_the_registry(&root);
    (max, mean)
}

/// The H.264 video feature of `tests/fixtures/lerobot_video` (LeRobot's own writer, libx264 High
/// profile, g=2, two episodes in one mp4), decoded by openh264.
#[test]
fn decodes_h264_video_features_like_lerobot() {
    let (max, mean) = video_feature_vs_lerobot("lerobot_video");
    // Same decoded YUV (H.264 decoding is bit-exact); the YUV->RGB conversion rounds differently
    // from FFmpeg's SIMD path (measured: max 2, mean ~0.6).
    assert!(max <= 2 && mean < 0.8, "max {max} mean {mean}");
}

/// The AV1 video feature of `tests/fixtures/lerobot_av1` (LeRobot's default `libsvtav1`, g=2),
/// decoded by rav1d; the reference decoded it with FFmpeg's libdav1d.
#[cfg(feature = "av1")]
#[test]
fn decodes_av1_video_features_like_lerobot() {
    let m = common::manifest("lerobot_av1");
    assert_eq!(m["video_info"]["video.codec"], "av1");
    let (max, mean) = video_feature_vs_lerobot("lerobot_av1");
    // AV1 decoding is normative (rav1d is a port of the libdav1d the reference used), so only
    // the YUV->RGB rounding differs, as for H.264.
    assert!(max <= 2 && mean < 0.8, "max {max} mean {mean}");
}

fn windows_through_the_registry(root: &std::path::Path) {
    // Through the registry into training windows.
    let od = OpenedDataset::open(
        root,
        "lerobot",
        &Registry::builtin(),
        ReadOptions::default(),
    )
    .unwrap();
    let (raw, std) = od.episode(1).unwrap();
    let spec = videovla::data::window::WindowSpec {
        num_frames: 5,
        height: 32,
        width: 32,
        ..Default::default()
    };
    let ws = videovla::data::window::make_windows(
        "lerobot",
        1,
        &raw,
        &std,
        "observation.images.image",
        "task",
        &spec,
        None,
        &[0, 3],
        &|_| true,
    )
    .unwrap();
    assert_eq!(ws.len(), 2);
    assert_eq!(ws[1].frame_mask, vec![true, true, false, false, false]);
}
