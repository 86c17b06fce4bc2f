//! Proprio rows and statistics against numpy (fixture groups `rlds`: OpenVLA's `state_obs_keys`
//! concatenation, transcribed in TF on what TFDS returns, numpy stats; `lerobot_stats`: numpy on
//! the columns `lerobot`'s reader returns), and reads that skip the camera features: `videovla
//! stats` on a LeRobot copy whose videos are deleted, the primary camera alone for windows.

mod common;

use std::path::{Path, PathBuf};
use videovla::data::registry::Registry;
use videovla::data::rlds::{ReadOptions, Values};
use videovla::data::source::{Frames, OpenedDataset};
use videovla::data::stats::{compute_proprio_stats, read_norm_stats, DimStats};

fn floats(v: &serde_json::Value) -> Vec<f32> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap() as f32)
        .collect()
}

/// `got` against a numpy `{mean, std, max, min, q01, q99}` object.
fn check_stats(what: &str, got: &DimStats, want: &serde_json::Value) {
    common::assert_close(
        &format!("{what} mean"),
        &got.mean,
        &floats(&want["mean"]),
        1e-5,
    );
    common::assert_close(
        &format!("{what} std"),
        &got.std,
        &floats(&want["std"]),
        1e-5,
    );
    assert_eq!(got.min, floats(&want["min"]), "{what} min");
    assert_eq!(got.max, floats(&want["max"]), "{what} max");
    common::assert_close(
        &format!("{what} q01"),
        &got.q01,
        &floats(&want["q01"]),
        1e-6,
    );
    common::assert_close(
        &format!("{what} q99"),
        &got.q99,
        &floats(&want["q99"]),
        1e-6,
    );
}

fn stats_cmd(
    data: &Path,
    dataset: &str,
    out: &Path,
    registry: Option<&Path>,
) -> std::process::Output {
    let mut args = vec![
        "-q".to_string(),
        "stats".into(),
        "--data".into(),
        data.display().to_string(),
        "--dataset".into(),
        dataset.into(),
        "--output".into(),
        out.display().to_string(),
    ];
    if let Some(r) = registry {
        args.extend(["--registry".into(), r.display().to_string()]);
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    common::videovla(&args)
}

#[test]
fn rlds_proprio_rows_and_stats_match_numpy() {
    let m = common::manifest("rlds");
    let refs = common::load_tensors(&common::fixture("rlds/reference.safetensors"));
    for (name, d) in m["datasets"].as_object().unwrap() {
        let ds = common::open_rlds(name);
        let mut all = Vec::new();
        for i in 0..ds.num_episodes() {
            let (raw, std) = ds.episode_with(i, Frames::None).unwrap();
            assert!(
                !raw.steps.values().any(|v| matches!(v, Values::Images(_))),
                "{name} ep{i}: Frames::None keeps no camera"
            );
            let rows = ds.proprio(i, &raw, &std).unwrap().expect("built-in spec");
            assert_eq!(rows.dim, 8, "{name}: OpenVLA's 8-D state encodings");
            assert_eq!(
                rows.len(),
                std.actions.len(),
                "{name} ep{i}: one row per action"
            );
            let want = refs[&format!("{name}/ep{i}/proprio")]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            // Exact: copies of the f32 state values (and zeros) in OpenVLA's order.
            assert_eq!(rows.data, want, "{name} ep{i}: proprio rows");
            all.push(rows);
        }
        let st = compute_proprio_stats(&all).unwrap();
        check_stats(&format!("{name} proprio"), &st, &d["stats"]["proprio"]);
    }
}

#[test]
fn stats_command_writes_proprio_atomically_and_old_files_load() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("norm_stats.json");
    // An existing file in the pre-proprio layout (the tiny bundle's) is read and merged into.
    let bundle = Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tiny-videovla/norm_stats.json");
    std::fs::copy(bundle, &out).unwrap();
    let old = read_norm_stats(&out).unwrap();
    assert!(old.values().all(|s| s.proprio.is_none()));
    let data = common::fixture("rlds");
    for name in ["fractal", "bridge_orig"] {
        let o = stats_cmd(&data, name, &out, None);
        assert!(o.status.success(), "{}", common::stderr(&o));
    }
    let names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["norm_stats.json"], "no temp file left behind");
    let st = read_norm_stats(&out).unwrap();
    let m = common::manifest("rlds");
    for name in ["fractal20220817_data", "bridge_orig"] {
        let p = st[name].proprio.as_ref().expect("proprio entry");
        check_stats(
            &format!("{name} (videovla stats)"),
            p,
            &m["datasets"][name]["stats"]["proprio"],
        );
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
    let p = &json["bridge_orig"]["proprio"];
    assert!(p.get("mask").is_none(), "proprio mask omitted: {p}");
    assert_eq!(p["mean"][6], 0.0, "the null entry is a zero dim");
    assert!(json["bridge_orig"]["action"]["mask"].is_array());
}

#[test]
fn bad_proprio_specs_name_dataset_episode_key_and_widths() {
    let dir = tempfile::tempdir().unwrap();
    let reg = dir.path().join("reg.json");
    let out = dir.path().join("s.json");
    let data = common::fixture("rlds");
    let run = |proprio: &str| {
        std::fs::write(
            &reg,
            format!(
                r#"{{"bridge_orig": {{"format": "rlds", "image_key": "observation/image_0",
                "instruction_key": "language_instruction", "fps": 5, "transform": "bridge_orig",
                "proprio": {proprio}}}}}"#
            ),
        )
        .unwrap();
        let o = stats_cmd(&data, "bridge_orig", &out, Some(&reg));
        assert!(!o.status.success(), "{proprio} accepted");
        common::stderr(&o)
    };
    let e = run(r#"["observation/state[0:8]"]"#);
    assert!(
        e.contains("dataset `bridge_orig` episode 0")
            && e.contains("`observation/state[0:8]`")
            && e.contains("7 dims per step")
            && e.contains("[0, 8)"),
        "{e}"
    );
    let e = run(r#"["observation/stat"]"#);
    assert!(
        e.contains("episode 0") && e.contains("no step key `observation/stat`"),
        "{e}"
    );
    let e = run(r#"["observation/state[0:6"]"#);
    assert!(e.contains("`observation/state[0:6`"), "{e}");
    assert!(!out.exists(), "nothing written on error");
}

/// A copy of a LeRobot fixture dataset (so files can be removed).
fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let to = dst.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &to);
        } else {
            std::fs::copy(e.path(), &to).unwrap();
        }
    }
}

fn sha256(p: &Path) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(std::fs::read(p).unwrap())
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

#[test]
fn lerobot_stats_match_numpy_without_decoding_video() {
    let m = common::manifest("lerobot_stats");
    let tmp = tempfile::tempdir().unwrap();
    for (key, d) in m["datasets"].as_object().unwrap() {
        let src: PathBuf = common::fixture(key);
        for (rel, sha) in d["data_sha256"].as_object().unwrap() {
            assert_eq!(
                sha256(&src.join(rel)),
                sha.as_str().unwrap(),
                "{key}/{rel} changed since lerobot_stats was generated: regenerate it \
                 (scripts/fixtures/gen_fixtures.py --only lerobot_stats)"
            );
        }
        let root = tmp.path().join(key.replace('/', "_"));
        copy_dir(&src, &root);
        // No video file: `videovla stats` must not need one.
        let _ = std::fs::remove_dir_all(root.join("videos"));
        let out = tmp.path().join(format!("{}.json", key.replace('/', "_")));
        let o = stats_cmd(&root, "lerobot", &out, None);
        assert!(o.status.success(), "{key}: {}", common::stderr(&o));
        let st = &read_norm_stats(&out).unwrap()["lerobot"];
        let want = &d["stats"];
        check_stats(&format!("{key} action"), &st.action, &want["action"]);
        check_stats(
            &format!("{key} proprio"),
            st.proprio.as_ref().expect("proprio"),
            &want["proprio"],
        );
        assert_eq!(
            st.num_transitions as u64,
            want["num_transitions"].as_u64().unwrap()
        );
        assert_eq!(
            st.num_trajectories as u64,
            want["num_trajectories"].as_u64().unwrap()
        );
        // And against lerobot's own meta/stats.json (its writer's aggregate over all frames):
        // min/max exactly, the mean to f32 rounding.
        let own: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(src.join("meta/stats.json")).unwrap())
                .unwrap();
        let own = &own["observation.state"];
        let p = st.proprio.as_ref().unwrap();
        assert_eq!(p.min, floats(&own["min"]), "{key}: lerobot's min");
        assert_eq!(p.max, floats(&own["max"]), "{key}: lerobot's max");
        common::assert_close(
            &format!("{key}: lerobot's mean"),
            &p.mean,
            &floats(&own["mean"]),
            1e-6,
        );
    }
}

#[test]
fn windows_read_only_the_primary_camera() {
    let m = common::manifest("lerobot_video");
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("v");
    copy_dir(
        &common::fixture("lerobot_video").join(m["root"].as_str().unwrap()),
        &root,
    );
    let reg = Registry::builtin();
    let ds = OpenedDataset::open(&root, "lerobot", &reg, ReadOptions::default()).unwrap();
    let video = "observation.images.image";
    let (raw, _) = ds.episode(0).unwrap();
    assert!(matches!(raw.step(video).unwrap(), Values::Images(f) if f.len() == raw.num_steps));
    std::fs::remove_dir_all(root.join("videos")).unwrap();
    // Without the mp4: the primary camera cannot be read, numeric reads still work.
    let e = ds.episode(0).unwrap_err().to_string();
    assert!(e.contains(".mp4"), "{e}");
    let (raw, std) = ds.episode_with(0, Frames::None).unwrap();
    assert!(raw.step(video).is_err() && !std.actions.is_empty());
    // An entry whose image_key names another camera never touches this video.
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("reg.json");
    std::fs::write(
        &p,
        r#"{"other_cam": {"format": "lerobot", "image_key": "observation.images.wrist",
            "instruction_key": "task", "fps": null,
            "transform": {"action_keys": ["action"], "gripper": "absolute"}}}"#,
    )
    .unwrap();
    let other = OpenedDataset::open(
        &root,
        "other_cam",
        &Registry::with_file(&p).unwrap(),
        ReadOptions::default(),
    )
    .unwrap();
    let (raw, _) = other.episode(1).unwrap();
    assert!(raw.step(video).is_err());
    assert!(
        other.raw_episode_with(1, Frames::All).is_err(),
        "All decodes every video"
    );

    // RLDS: the primary camera of bridge_orig's four.
    let b = common::open_rlds("bridge_orig");
    let cams = |f: Frames| -> Vec<String> {
        let ep = b.raw_episode_with(0, f).unwrap();
        ep.steps
            .iter()
            .filter(|(_, v)| matches!(v, Values::Images(_)))
            .map(|(k, _)| k.clone())
            .collect()
    };
    assert_eq!(cams(Frames::Primary), vec!["observation/image_0"]);
    assert_eq!(cams(Frames::All).len(), 4);
    assert!(cams(Frames::None).is_empty());
}
