//! The committed Meta-World demo dataset (`assets/demo-data`, written by TFDS through
//! `examples/metaworld/metaworld_demos.py`) opens through the built-in registry, its splits hold the
//! episodes the recording summary lists, and its 7-D actions follow the documented mapping of
//! the executed Meta-World action (`action_metaworld`: xyz clipped to [-1, 1], rotations 0,
//! gripper = (1 - effort) / 2).

use std::path::PathBuf;
use videovla::data::registry::Registry;
use videovla::data::rlds::ReadOptions;
use videovla::data::source::OpenedDataset;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/demo-data")
}

fn summary() -> serde_json::Value {
    let p = root().join("metaworld_demo/1.0.0/metaworld_summary.json");
    serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap()
}

#[test]
fn splits_hold_the_recorded_episodes_and_actions_follow_the_mapping() {
    let s = summary();
    let tasks = s["tasks"].as_object().unwrap();
    let want = |k: &str| -> usize {
        tasks
            .values()
            .map(|t| t[k].as_u64().unwrap() as usize)
            .sum()
    };
    // Per task, mean_steps is over all of its recorded (train + val) episodes.
    let want_steps: f64 = tasks
        .values()
        .map(|t| {
            t["mean_steps"].as_f64().unwrap()
                * (t["train"].as_f64().unwrap() + t["val"].as_f64().unwrap())
        })
        .sum();
    let reg = Registry::builtin();
    let mut total_steps = 0usize;
    for (name, split_key) in [("metaworld_demo", "train"), ("metaworld_demo_val", "val")] {
        let ds = OpenedDataset::open(&root(), name, &reg, ReadOptions::default()).unwrap();
        assert_eq!(ds.num_episodes(), want(split_key), "{name}: episodes");
        for i in 0..ds.num_episodes() {
            let (raw, std) = ds.episode(i).unwrap();
            assert_eq!(
                std.actions.len(),
                raw.num_steps,
                "{name} ep{i}: no step dropped"
            );
            total_steps += raw.num_steps;
            let (w, mw) = raw.step("action_metaworld").unwrap().as_f32().unwrap();
            assert_eq!(w, 4, "{name} ep{i}: action_metaworld width");
            for (t, a) in std.actions.iter().enumerate() {
                let m = &mw[t * 4..t * 4 + 4];
                for d in 0..3 {
                    assert!(
                        (a[d] - m[d].clamp(-1.0, 1.0)).abs() < 1e-6,
                        "{name} ep{i} t{t} dim {d}"
                    );
                    assert_eq!(a[3 + d], 0.0, "{name} ep{i} t{t}: rotation dim {}", 3 + d);
                }
                assert!(
                    (a[6] - (1.0 - m[3]) / 2.0).abs() < 1e-6,
                    "{name} ep{i} t{t}: gripper"
                );
            }
        }
    }
    assert!(
        (total_steps as f64 - want_steps).abs() < 0.5,
        "steps: {total_steps} vs summary {want_steps}"
    );
}
