//! `videovla preprocess` on the tiny bundle (assets/tiny-videovla) and the TFDS-written RLDS
//! fixtures: the cache equals on-the-fly VAE/T5 encoding of the same windows, a restart redoes
//! exactly the missing/truncated/unrecorded shards (bit-identically), and a flipped byte makes
//! `--verify` fail naming the shard.

mod common;

use candle_core::{DType, Device};
use std::path::{Path, PathBuf};
use videovla::data::latent_cache::{verify, CacheIndex, LatentCache};
use videovla::data::preprocess::{run, PreprocessConfig, PreprocessDataset, RunOptions};
use videovla::data::registry::Registry;
use videovla::data::rlds::ReadOptions;
use videovla::data::source::OpenedDataset;
use videovla::data::stats::read_norm_stats;
use videovla::data::window::{action_chunk, make_windows, WindowSpec};
use videovla::models::t5::{encode_instructions, EncodeOptions, T5Tokenizer};
use videovla::models::vae::AutoencoderKLCogVideoX;

fn bundle() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("assets/tiny-videovla")
}

fn config(out: &Path) -> PreprocessConfig {
    let data = common::fixture("rlds");
    PreprocessConfig {
        datasets: vec![
            PreprocessDataset {
                name: "fractal20220817_data".into(),
                path: data.clone(),
                max_episodes: Some(2),
            },
            PreprocessDataset {
                name: "bridge_orig".into(),
                path: data,
                max_episodes: Some(1),
            },
        ],
        registry: None,
        bundle: bundle(),
        window: None,
        start_stride: 7,
        norm_stats: None,
        output: out.to_path_buf(),
        shard_size: 3,
        text_shard_size: 1,
        text_batch_size: 2,
    }
}

fn shard_bytes(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let idx = CacheIndex::read(dir).unwrap();
    idx.shards
        .iter()
        .chain(&idx.text_shards)
        .map(|e| (e.file.clone(), std::fs::read(dir.join(&e.file)).unwrap()))
        .collect()
}

#[test]
fn cache_equals_on_the_fly_encoding() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("cache");
    let cfg = config(&out);
    let r = run(&cfg, &RunOptions::default()).unwrap();
    // fractal: 29 steps -> starts 0,7,14,21,28; 16 -> 0,7,14; bridge_orig (first and last step
    // dropped) 26 -> 0,7,14,21.
    assert_eq!(r.samples, 12);
    assert_eq!((r.shards_written, r.shards_skipped), (4, 0));
    assert_eq!(r.text_shards_written, r.instructions);
    let v = verify(&out).unwrap();
    assert_eq!((v.samples, v.shards), (12, 4));

    let cache = LatentCache::open(&out).unwrap();
    assert_eq!(cache.len(), 12);
    let idx = cache.index();
    assert_eq!(idx.shapes.latent, vec![4, 3, 8, 8]);
    assert_eq!(idx.shapes.text, vec![16, 32]);
    assert!(
        idx.instructions.len() >= 2 && idx.instructions.len() < 12,
        "deduplicated"
    );

    // On the fly: the loader's windows, the VAE and T5 loaded here.
    let dev = Device::Cpu;
    let vae = AutoencoderKLCogVideoX::load(&bundle().join("vae"), DType::F32, &dev).unwrap();
    let stats = read_norm_stats(&bundle().join("norm_stats.json")).unwrap();
    let spec = WindowSpec {
        num_frames: 9,
        action_chunk: 6,
        height: 64,
        width: 64,
        ..Default::default()
    };
    let tok = T5Tokenizer::from_path(&bundle().join("tokenizer/spiece.model")).unwrap();
    let mut max_vae = 0f64;
    let mut max_t5 = 0f64;
    let mut padded = 0;
    for i in 0..cache.len() {
        let s = cache.get(i).unwrap();
        let ds = OpenedDataset::open(
            &common::fixture("rlds"),
            &s.meta.dataset,
            &Registry::builtin(),
            ReadOptions::default(),
        )
        .unwrap();
        let (raw, std) = ds.episode(s.meta.episode).unwrap();
        let w = make_windows(
            &ds.name,
            s.meta.episode,
            &raw,
            &std,
            &ds.config.image_key,
            &ds.config.instruction_key,
            &spec,
            Some(&stats[&ds.name].action),
            &[s.meta.step],
            &|_| true,
        )
        .unwrap()
        .remove(0);
        let x = w
            .frames_tensor(&spec, &dev)
            .unwrap()
            .permute((1, 0, 2, 3))
            .unwrap()
            .unsqueeze(0)
            .unwrap();
        let post = vae.encode(&x).unwrap();
        max_vae = max_vae
            .max(common::max_abs(
                &s.video_mean,
                &post.mean.squeeze(0).unwrap(),
            ))
            .max(common::max_abs(
                &s.video_logvar,
                &post.logvar.squeeze(0).unwrap(),
            ));
        assert_eq!(s.instruction, w.instruction);
        let want_a: Vec<f32> = w.actions.iter().flatten().copied().collect();
        assert_eq!(
            s.actions.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            want_a
        );
        let (raw_a, _) = action_chunk(&std, s.meta.step, &spec, None);
        let want_r: Vec<f32> = raw_a.iter().flatten().copied().collect();
        assert_eq!(
            s.actions_raw
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap(),
            want_r
        );
        assert_eq!(s.action_mask, w.action_mask);
        assert_eq!(s.frame_mask, w.frame_mask);
        padded += usize::from(s.frame_mask.contains(&false));
        let e = encode_instructions(
            &tok,
            &[w.instruction.as_str()],
            &EncodeOptions {
                model_dir: &bundle().join("text_encoder"),
                dtype: DType::F32,
                device: &dev,
                max_length: 16,
                batch_size: 1,
                cache: None,
                model_id: None,
            },
        )
        .unwrap();
        max_t5 = max_t5.max(common::max_abs(
            &s.text_embedding,
            &e.embeddings.squeeze(0).unwrap(),
        ));
        // The posterior sample helper: scaling_factor * (mean + std * noise).
        let noise = videovla::models::vae::gaussian_noise(s.video_mean.dims(), 9).unwrap();
        let want = ((&s.video_mean
            + (&s.video_logvar * 0.5)
                .unwrap()
                .exp()
                .unwrap()
                .mul(&noise)
                .unwrap())
        .unwrap()
            * 0.7)
            .unwrap();
        assert!(common::max_abs(&s.sample_latents(9).unwrap(), &want) < 1e-6);
    }
    println!(
        "max |cache - on the fly|: VAE {max_vae:.3e}, T5 {max_t5:.3e}; {padded} padded windows"
    );
    assert!(padded > 0, "some windows reach past the episode end");
    assert!(max_vae <= 1e-5, "VAE moments differ by {max_vae}");
    assert!(max_t5 <= 1e-5, "T5 embeddings differ by {max_t5}");
}

#[test]
fn resume_redoes_missing_truncated_and_unrecorded_shards() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("cache");
    let cfg = config(&out);
    run(&cfg, &RunOptions::default()).unwrap();
    let before = shard_bytes(&out);

    // A rerun of a complete cache does nothing.
    let r = run(&cfg, &RunOptions::default()).unwrap();
    assert_eq!((r.shards_written, r.shards_skipped), (0, 4));
    assert_eq!(r.text_shards_written, 0);

    // Shard 1 deleted, shard 2 truncated, shard 3 written but not recorded (a run stopped
    // between the rename and the index update) plus a temp file of an interrupted write.
    std::fs::remove_file(out.join("shard-00001.safetensors")).unwrap();
    let p2 = out.join("shard-00002.safetensors");
    let b2 = std::fs::read(&p2).unwrap();
    std::fs::write(&p2, &b2[..b2.len() / 2]).unwrap();
    let mut idx = CacheIndex::read(&out).unwrap();
    idx.shards.retain(|e| e.file != "shard-00003.safetensors");
    idx.text_shards.pop();
    idx.write(&out).unwrap();
    std::fs::write(out.join(".shard-00003.safetensors.tmp-1"), b"partial").unwrap();
    assert!(LatentCache::open(&out).is_err(), "incomplete cache refused");

    let r = run(&cfg, &RunOptions::default()).unwrap();
    assert_eq!((r.shards_written, r.shards_skipped), (3, 1));
    assert_eq!(r.text_shards_written, 1);
    assert_eq!(shard_bytes(&out), before, "redone shards are bit-identical");
    assert!(!out.join(".shard-00003.safetensors.tmp-1").exists());
    verify(&out).unwrap();

    // Another config into the same directory is refused.
    let mut other = config(&out);
    other.start_stride = 5;
    let e = run(&other, &RunOptions::default()).unwrap_err().to_string();
    assert!(e.contains("another config"), "{e}");
}

/// Shards are recorded by appending to `shards.jsonl`, not by rewriting `index.json`; reading
/// merges the journal (a torn last line is an unrecorded shard, a bad middle line an error) and a
/// finished run folds it back into the index.
#[test]
fn shards_are_journaled_and_folded_into_the_index() {
    use videovla::data::latent_cache::{ShardKind, INDEX_FILE, JOURNAL_FILE};
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("cache");
    let cfg = config(&out);
    run(&cfg, &RunOptions::default()).unwrap();
    assert!(
        !out.join(JOURNAL_FILE).exists(),
        "a finished run leaves no journal"
    );
    let full = CacheIndex::read(&out).unwrap();
    let index_bytes = std::fs::read(out.join(INDEX_FILE)).unwrap();

    // As after an interrupted run: the index knows shards 0-1, the journal shard 2, and the
    // append of shard 3's line was cut short.
    let mut idx = full.clone();
    idx.shards.truncate(2);
    idx.write(&out).unwrap();
    let head = std::fs::read(out.join(INDEX_FILE)).unwrap();
    idx.record(&out, ShardKind::Video, full.shards[2].clone())
        .unwrap();
    assert_eq!(
        std::fs::read(out.join(INDEX_FILE)).unwrap(),
        head,
        "index untouched by record"
    );
    let torn = format!(
        "{{\"kind\":\"video\",\"entry\":{{\"file\":\"{}\"",
        full.shards[3].file
    );
    let mut j = std::fs::OpenOptions::new()
        .append(true)
        .open(out.join(JOURNAL_FILE))
        .unwrap();
    std::io::Write::write_all(&mut j, torn.as_bytes()).unwrap();
    drop(j);
    let merged = CacheIndex::read(&out).unwrap();
    assert_eq!(merged.shards, full.shards[..3].to_vec());

    let r = run(&cfg, &RunOptions::default()).unwrap();
    assert_eq!((r.shards_written, r.shards_skipped), (1, 3));
    assert!(!out.join(JOURNAL_FILE).exists());
    let now = std::fs::read_to_string(out.join(INDEX_FILE)).unwrap();
    let once = String::from_utf8(index_bytes).unwrap();
    if now != once {
        let at = now
            .bytes()
            .zip(once.bytes())
            .position(|(a, b)| a != b)
            .unwrap_or(0);
        panic!(
            "index differs from one run's at byte {at}: {:?} vs {:?}",
            &now[at.saturating_sub(80)..(at + 80).min(now.len())],
            &once[at.saturating_sub(80)..(at + 80).min(once.len())]
        );
    }
    verify(&out).unwrap();

    // A damaged line that is not the last one is reported with its line number.
    std::fs::write(out.join(JOURNAL_FILE), format!("{{oops\n{torn}}}}}\n")).unwrap();
    let e = CacheIndex::read(&out).unwrap_err().to_string();
    assert!(e.contains(JOURNAL_FILE) && e.contains("line 1"), "{e}");
}

#[test]
fn flipped_byte_fails_verify_naming_the_shard() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("cache");
    // The CLI end to end: a JSON config, then --verify.
    let mut cfg = config(&out);
    cfg.datasets.truncate(1);
    cfg.datasets[0].max_episodes = Some(1);
    let cfg_path = tmp.path().join("pre.json");
    std::fs::write(&cfg_path, serde_json::to_string_pretty(&cfg).unwrap()).unwrap();
    let o = common::videovla(&["-q", "preprocess", "--config", cfg_path.to_str().unwrap()]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    let o = common::videovla(&["preprocess", "--verify", "-o", out.to_str().unwrap()]);
    assert!(o.status.success(), "{}", common::stderr(&o));
    assert!(
        common::stdout(&o).contains("OK: 5 samples"),
        "{}",
        common::stdout(&o)
    );

    let p = out.join("shard-00001.safetensors");
    let mut b = std::fs::read(&p).unwrap();
    let at = b.len() - 100;
    b[at] ^= 0x01;
    std::fs::write(&p, &b).unwrap();
    let e = verify(&out).unwrap_err().to_string();
    assert!(
        e.contains("shard-00001.safetensors") && e.contains("sha256"),
        "{e}"
    );
    let o = common::videovla(&["preprocess", "--verify", "-o", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        common::stderr(&o).contains("shard-00001.safetensors"),
        "{}",
        common::stderr(&o)
    );
    // Unknown config keys are refused.
    std::fs::write(
        &cfg_path,
        r#"{"datasets": [], "bundle": "x", "output": "y", "shardsize": 1}"#,
    )
    .unwrap();
    let o = common::videovla(&["preprocess", "--config", cfg_path.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(
        common::stderr(&o).contains("shardsize"),
        "{}",
        common::stderr(&o)
    );
}

/// The loader with augmentation on: reproducible for a seed whatever the worker count, off is
/// the plain loader bit for bit, on changes the frames.
#[test]
fn loader_augmentation_is_seeded_and_off_by_default() {
    use std::sync::Arc;
    use videovla::data::augment::AugmentConfig;
    use videovla::data::loader::{Loader, LoaderConfig, MixtureEntry};
    use videovla::data::stats::NormStats;
    let ds = Arc::new(
        OpenedDataset::open(
            &common::fixture("rlds"),
            "bridge_orig",
            &Registry::builtin(),
            ReadOptions::default(),
        )
        .unwrap(),
    );
    let spec = WindowSpec {
        num_frames: 5,
        height: 16,
        width: 16,
        ..Default::default()
    };
    let run = |workers: usize, aug: Option<AugmentConfig>| -> Vec<Vec<f32>> {
        let cfg = LoaderConfig {
            seed: 5,
            workers,
            buffer: 2,
            windows_per_episode: 2,
            max_visits: Some(4),
        };
        let mix = vec![MixtureEntry {
            dataset: ds.clone(),
            weight: 1.0,
        }];
        let l = match aug {
            Some(a) => Loader::with_augment(mix, NormStats::new(), spec.clone(), &cfg, a),
            None => Loader::new(mix, NormStats::new(), spec.clone(), &cfg),
        };
        l.unwrap().map(|w| w.unwrap().frames).collect()
    };
    let plain = run(2, None);
    assert_eq!(
        run(1, Some(AugmentConfig::default())),
        plain,
        "off = identity"
    );
    let on = AugmentConfig {
        enabled: true,
        ..Default::default()
    };
    let a = run(1, Some(on.clone()));
    assert_eq!(a, run(2, Some(on)), "same windows for 1 and 2 workers");
    assert_eq!(a.len(), plain.len());
    assert!(
        a.iter().zip(&plain).all(|(x, y)| x != y),
        "every window augmented"
    );
}
