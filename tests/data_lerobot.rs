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
