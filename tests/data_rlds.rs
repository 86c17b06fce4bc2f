//! RLDS shards written by TensorFlow Datasets (scripts/fixtures/rlds.py, real RT-1/Bridge
//! frames) decode to exactly what TFDS returns; a flipped byte is caught.

mod common;

use candle_core::{DType, Tensor};
use serde_json::Value;
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use videovla::data::image::{decode_rgb, resize_cover_crop, Rgb8};
use videovla::data::rlds::{ReadOptions, RldsDataset, Values};
use videovla::data::tfrecord::OnCorrupt;

fn refs() -> HashMap<String, Tensor> {
    common::load_tensors(&common::fixture("rlds/reference.safetensors"))
}

fn open(name: &str, opts: ReadOptions) -> RldsDataset {
    let m = common::manifest("rlds");
    let dir = common::fixture("rlds").join(m["datasets"][name]["dir"].as_str().unwrap());
    RldsDataset::open(&dir, None, "train", opts).unwrap()
}

fn check_values(what: &str, got: &Values, want: &Tensor) {
    let want = want.flatten_all().unwrap();
    match got {
        Values::F32 { data, .. } => {
            assert_eq!(data, &want.to_vec1::<f32>().unwrap(), "{what}");
        }
        Values::I64 { data, .. } => {
            assert_eq!(data, &want.to_vec1::<i64>().unwrap(), "{what}");
        }
        Values::Bool { data, .. } => {
            let w: Vec<bool> = want
                .to_vec1::<u8>()
                .unwrap()
                .into_iter()
                .map(|x| x != 0)
                .collect();
            assert_eq!(data, &w, "{what}");
        }
        other => panic!("{what}: unexpected {other:?}"),
    }
}

#[test]
fn decodes_exactly_what_tfds_returns() {
    let m = common::manifest("rlds");
    let refs = refs();
    for (name, d) in m["datasets"].as_object().unwrap() {
        let ds = open(name, ReadOptions::default());
        let eps = d["episodes"].as_array().unwrap();
        assert_eq!(ds.num_episodes(), eps.len(), "{name}");
        let streamed: Vec<_> = ds.iter_episodes().collect::<Result<_, _>>().unwrap();
        for (i, eref) in eps.iter().enumerate() {
            let ep = ds.episode(i).unwrap();
            assert_eq!(ep, streamed[i], "{name} ep{i}: random access != streaming");
            assert_eq!(ep.num_steps as u64, eref["num_steps"].as_u64().unwrap());
            let steps = eref["steps"].as_object().unwrap();
            assert_eq!(ep.steps.len(), steps.len(), "{name} ep{i}: step keys");
            for (k, spec) in steps {
                let what = format!("{name} ep{i} steps/{k}");
                let got = &ep.steps[k];
                assert_eq!(got.len(), ep.num_steps, "{what}");
                match spec["kind"].as_str().unwrap() {
                    "image" => {
                        let Values::Images(imgs) = got else {
                            panic!("{what}: not images")
                        };
                        let want = spec["sha256"].as_array().unwrap();
                        for (j, img) in imgs.iter().enumerate() {
                            let h = format!("{:x}", Sha256::digest(img));
                            assert_eq!(h, want[j].as_str().unwrap(), "{what}[{j}]");
                        }
                    }
                    "text" => {
                        let Values::Text(t) = got else {
                            panic!("{what}: not text")
                        };
                        let want: Vec<&str> = spec["values"]
                            .as_array()
                            .unwrap()
                            .iter()
                            .map(|v| v.as_str().unwrap())
                            .collect();
                        assert_eq!(t, &want, "{what}");
                    }
                    _ => check_values(&what, got, &refs[&format!("{name}/ep{i}/steps/{k}")]),
                }
            }
            for (k, want) in eref["episode"].as_object().unwrap() {
                let got = &ep.meta[k];
                let ok = match (got, want) {
                    (Values::Text(t), Value::String(s)) => t == &vec![s.clone()],
                    (Values::Bool { data, .. }, Value::Bool(b)) => data == &vec![*b],
                    (Values::I64 { data, .. }, Value::Number(n)) => {
                        data == &vec![n.as_i64().unwrap()]
                    }
                    _ => false,
                };
                assert!(ok, "{name} ep{i} {k}: {got:?} vs {want}");
            }
        }
    }
}

/// Pixels against TF's `decode_jpeg`: TFDS itself uses TF's default INTEGER_FAST IDCT, so that
/// comparison is loose; against the accurate (ISLOW) IDCT the match is tight.
#[test]
fn jpeg_pixels_match_tensorflow_decode() {
    let m = common::manifest("rlds");
    let refs = refs();
    for (name, d) in m["datasets"].as_object().unwrap() {
        let ds = open(name, ReadOptions::default());
        for (i, eref) in d["episodes"].as_array().unwrap().iter().enumerate() {
            let ep = ds.episode(i).unwrap();
            for (k, fast) in eref["decoded_pixel_sums"].as_object().unwrap() {
                let accurate = &eref["decoded_pixel_sums_accurate"][k];
                let Values::Images(imgs) = &ep.steps[k] else {
                    panic!("{k}: not images")
                };
                for (j, img) in imgs.iter().enumerate() {
                    let rgb = decode_rgb(img).unwrap();
                    let s: i64 = rgb.data.iter().map(|&x| i64::from(x)).sum();
                    let n = rgb.data.len() as f64;
                    let d_fast = (s - fast[j].as_i64().unwrap()).abs() as f64 / n;
                    let d_acc = (s - accurate[j].as_i64().unwrap()).abs() as f64 / n;
                    eprintln!(
                        "{name} ep{i} {k}[{j}]: mean diff vs TFDS {d_fast:.4}, vs ISLOW {d_acc:.4}"
                    );
                    assert!(
                        d_fast < 1.5,
                        "{name} ep{i} {k}[{j}]: mean pixel diff {d_fast} vs TFDS"
                    );
                    assert!(
                        d_acc < ACCURATE_MEAN_TOL,
                        "{name} ep{i} {k}[{j}]: mean pixel diff {d_acc} vs ISLOW"
                    );
                }
            }
        }
        for k in d["image_keys"].as_array().unwrap() {
            let Some(full) = refs.get(&format!("{name}/ep0/decoded/{}/0", k.as_str().unwrap()))
            else {
                continue;
            };
            let ep = ds.episode(0).unwrap();
            let Values::Images(imgs) = &ep.steps[k.as_str().unwrap()] else {
                panic!()
            };
            let rgb = decode_rgb(&imgs[0]).unwrap();
            let full = full.flatten_all().unwrap().to_vec1::<u8>().unwrap();
            let max = rgb
                .data
                .iter()
                .zip(&full)
                .map(|(a, b)| a.abs_diff(*b))
                .max()
                .unwrap();
            let mad = rgb
                .data
                .iter()
                .zip(&full)
                .map(|(a, b)| f64::from(a.abs_diff(*b)))
                .sum::<f64>()
                / full.len() as f64;
            eprintln!("{name} {k}: vs ISLOW max {max} mean abs {mad:.4}");
            assert!(
                max <= ACCURATE_MAX_TOL && mad < ACCURATE_MEAN_TOL,
                "{name} {k}: max {max}, mean abs {mad}"
            );
        }
    }
}

/// Per-pixel tolerances against TF's accurate IDCT (decoders differ in upsampling rounding).
const ACCURATE_MEAN_TOL: f64 = 0.25;
const ACCURATE_MAX_TOL: u8 = 4;

#[test]
fn resize_matches_torchvision() {
    let m = common::manifest("rlds");
    let refs = refs();
    for r in m["resize"].as_array().unwrap() {
        let src = &refs[r["source"].as_str().unwrap()];
        let (h, w, _) = src.dims3().unwrap();
        let img = Rgb8 {
            width: w,
            height: h,
            data: src.flatten_all().unwrap().to_vec1::<u8>().unwrap(),
        };
        let size = r["size"].as_array().unwrap();
        let (th, tw) = (
            size[0].as_u64().unwrap() as usize,
            size[1].as_u64().unwrap() as usize,
        );
        let got = resize_cover_crop(&img, th, tw);
        let want = refs[r["tensor"].as_str().unwrap()]
            .to_dtype(DType::F32)
            .unwrap();
        assert_eq!(want.dims(), &[3, th, tw]);
        let got = Tensor::from_vec(got, (3, th, tw), &candle_core::Device::Cpu).unwrap();
        let err = common::max_abs(&got, &want);
        assert!(err < 1e-5, "{}: max abs {err}", r["tensor"]);
    }
}

#[test]
fn flipped_byte_is_detected() {
    let m = common::manifest("rlds");
    for (name, d) in m["datasets"].as_object().unwrap() {
        let c = &d["corrupt"];
        // TF itself rejects this exact corruption (recorded by the fixture script).
        assert!(c["tensorflow_error"]
            .as_str()
            .unwrap()
            .contains("corrupted record"));
        let src = common::fixture("rlds").join(d["dir"].as_str().unwrap());
        let tmp = tempfile::tempdir().unwrap();
        for e in std::fs::read_dir(&src).unwrap() {
            let p = e.unwrap().path();
            std::fs::copy(&p, tmp.path().join(p.file_name().unwrap())).unwrap();
        }
        let shard = tmp.path().join(c["shard"].as_str().unwrap());
        let mut bytes = std::fs::read(&shard).unwrap();
        bytes[c["flip_byte_at"].as_u64().unwrap() as usize] ^= 1;
        std::fs::write(&shard, &bytes).unwrap();

        let ds = RldsDataset::open(tmp.path(), None, "train", ReadOptions::default()).unwrap();
        let err = ds.episode(0).unwrap_err().to_string();
        assert!(
            err.contains(shard.to_str().unwrap()) && err.contains("byte offset 0"),
            "{err}"
        );
        assert!(err.contains("CRC"), "{err}");
        let n = ds.num_episodes();
        let all: Result<Vec<_>, _> = ds.iter_episodes().collect();
        assert!(all.is_err(), "{name}: corrupt shard read without error");

        let skip = ReadOptions {
            verify_crc: true,
            on_corrupt: OnCorrupt::Skip,
        };
        let ds = RldsDataset::open(tmp.path(), None, "train", skip).unwrap();
        let kept: Vec<_> = ds.iter_episodes().collect::<Result<_, _>>().unwrap();
        assert_eq!(
            kept.len(),
            n - 1,
            "{name}: the bad record is skipped, the rest kept"
        );
    }
}
