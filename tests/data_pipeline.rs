//! Standardisation, statistics and normalisation against the fixture script's reference (TF
//! transcription of OpenVLA's transforms + numpy statistics on TFDS-read data), windows at
//! episode boundaries, the mixture loader, and the `videovla stats` command.

mod common;

use std::sync::Arc;
use videovla::data::loader::{Loader, LoaderConfig, MixtureEntry};
use videovla::data::stats::{compute_stats, read_norm_stats, NormStats};
use videovla::data::transforms::{ActionOrder, ACTION_DIM};
use videovla::data::window::{make_windows, WindowSpec};

#[test]
fn standardisation_stats_and_normalisation_match_reference() {
    let m = common::manifest("rlds");
    let refs = common::load_tensors(&common::fixture("rlds/reference.safetensors"));
    for (name, d) in m["datasets"].as_object().unwrap() {
        let ds = common::open_rlds(name);
        let mut all = Vec::new();
        for i in 0..ds.num_episodes() {
            let (_, std) = ds.episode(i).unwrap();
            let want = refs[&format!("{name}/ep{i}/standardized_action")]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let got: Vec<f32> = std.actions.iter().flatten().copied().collect();
            // Exact: same f32 ops (state differences, threshold scans) as the TF reference.
            assert_eq!(got, want, "{name} ep{i}: standardised actions");
            all.push(std.actions);
        }
        let st = compute_stats(&all, ActionOrder::TranslationFirst).unwrap();
        let r = &d["stats"];
        let vec = |k: &str| -> Vec<f32> {
            r["action"][k]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_f64().unwrap() as f32)
                .collect()
        };
        common::assert_close(&format!("{name} mean"), &st.action.mean, &vec("mean"), 1e-5);
        common::assert_close(&format!("{name} std"), &st.action.std, &vec("std"), 1e-5);
        assert_eq!(st.action.min, vec("min"), "{name} min");
        assert_eq!(st.action.max, vec("max"), "{name} max");
        common::assert_close(&format!("{name} q01"), &st.action.q01, &vec("q01"), 1e-6);
        common::assert_close(&format!("{name} q99"), &st.action.q99, &vec("q99"), 1e-6);
        let mask: Vec<bool> = r["action"]["mask"]
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_bool().unwrap())
            .collect();
        assert_eq!(st.action.mask, mask);
        assert_eq!(
            st.num_transitions as u64,
            r["num_transitions"].as_u64().unwrap()
        );
        assert_eq!(
            st.num_trajectories as u64,
            r["num_trajectories"].as_u64().unwrap()
        );
        for (i, ep) in all.iter().enumerate() {
            let want = refs[&format!("{name}/ep{i}/normalized_action")]
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let mut got = Vec::new();
            for a in ep {
                let mut a = *a;
                st.action.normalize(&mut a);
                got.extend(a);
            }
            common::assert_close(&format!("{name} ep{i} normalised"), &got, &want, 1e-5);
        }
    }
}

#[test]
fn windows_pad_and_mask_at_episode_end() {
    let ds = common::open_rlds("bridge_orig");
    let (raw, std) = ds.episode(1).unwrap();
    let n = std.actions.len();
    let spec = WindowSpec {
        num_frames: 9,
        frame_stride: 3,
        action_chunk: 6,
        height: 32,
        width: 32,
        ..Default::default()
    };
    let t = n - 4;
    let build = |decode: &dyn Fn(usize) -> bool| {
        make_windows(
            "bridge_orig",
            1,
            &raw,
            &std,
            &ds.config.image_key,
            &ds.config.instruction_key,
            &spec,
            None,
            &[t, 0],
            decode,
        )
        .unwrap()
    };
    let w = build(&|_| true);
    let last = &w[0];
    // Frames t, t+3 are real; the rest repeat the last frame.
    assert_eq!(
        last.frame_mask,
        vec![true, true, false, false, false, false, false, false, false]
    );
    let fl = 3 * 32 * 32;
    assert_eq!(last.frames[2 * fl..3 * fl], last.frames[8 * fl..9 * fl]);
    assert!(last.frames.iter().all(|x| (-1.5..=1.5).contains(x)));
    assert_eq!(last.action_mask, vec![true, true, true, true, false, false]);
    let g = std.actions[n - 1][6];
    assert_eq!(last.actions[5], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, g]);
    assert_eq!(last.actions[0], std.actions[t]);
    assert!(!last.instruction.is_empty());
    let real = w[1].frame_mask.iter().filter(|&&m| m).count();
    assert_eq!(
        real,
        n.div_ceil(3).min(9),
        "window at step 0 of a {n}-step episode"
    );
    let dev = candle_core::Device::Cpu;
    assert_eq!(
        last.frames_tensor(&spec, &dev).unwrap().dims(),
        &[9, 3, 32, 32]
    );
    assert_eq!(last.actions_tensor(&dev).unwrap().dims(), &[6, ACTION_DIM]);

    // A window whose start `decode` rejects is the same window without its frames.
    let skipped = build(&|s| s != t);
    assert!(skipped[0].frames.is_empty());
    assert!(skipped[0].frames_tensor(&spec, &dev).is_err());
    assert_eq!(skipped[1], w[1]);
    let mut without = last.clone();
    without.frames.clear();
    assert_eq!(skipped[0], without);
}

#[test]
fn mixture_loader_is_deterministic_and_bounded() {
    let mix = || {
        vec![
            MixtureEntry {
                dataset: Arc::new(common::open_rlds("fractal20220817_data")),
                weight: 1.0,
            },
            MixtureEntry {
                dataset: Arc::new(common::open_rlds("bridge_orig")),
                weight: 2.0,
            },
        ]
    };
    let spec = WindowSpec {
        num_frames: 5,
        frame_stride: 2,
        action_chunk: 6,
        height: 16,
        width: 16,
        ..Default::default()
    };
    let cfg = LoaderConfig {
        seed: 3,
        workers: 2,
        buffer: 2,
        windows_per_episode: 2,
        max_visits: Some(8),
    };
    let run = |workers: usize| -> Vec<(String, usize, usize, Vec<f32>)> {
        let cfg = LoaderConfig {
            workers,
            ..cfg.clone()
        };
        Loader::new(mix(), NormStats::new(), spec.clone(), &cfg)
            .unwrap()
            .map(|w| {
                let w = w.unwrap();
                (w.dataset, w.episode, w.step, w.frames[..8].to_vec())
            })
            .collect()
    };
    let a = run(2);
    assert_eq!(a.len(), 16);
    assert_eq!(a, run(1), "same order whatever the worker count");
    assert!(
        a.iter().any(|x| x.0 == "bridge_orig") && a.iter().any(|x| x.0 == "fractal20220817_data")
    );
}

#[test]
fn stats_command_writes_openvla_layout() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("norm_stats.json");
    let data = common::fixture("rlds");
    for name in ["fractal", "bridge_orig"] {
        let o = common::videovla(&[
            "-q",
            "stats",
            "--data",
            data.to_str().unwrap(),
            "--dataset",
            name,
            "--output",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let st = read_norm_stats(&out).unwrap();
    let m = common::manifest("rlds");
    for name in ["fractal20220817_data", "bridge_orig"] {
        let s = &st[name];
        assert_eq!(
            s.num_trajectories as u64,
            m["datasets"][name]["stats"]["num_trajectories"]
                .as_u64()
                .unwrap()
        );
        assert_eq!(
            s.action.mask,
            vec![true, true, true, true, true, true, false]
        );
    }
    let o = common::videovla(&[
        "stats",
        "--data",
        data.to_str().unwrap(),
        "--dataset",
        "fractl",
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("unknown dataset `fractl`"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}
