//! T5 v1.1 encoder parity against transformers 5.23 `T5EncoderModel` outputs
//! (`scripts/fixtures/t5.py`): two tiny random configs and seeds, the 226-token padded input as
//! CogVideoX feeds it and a batch-2 short input, f32 (rel-L2 <= 1e-5) and bf16.

mod common;

use candle_core::{DType, Tensor};
use common::{fixture, load_tensors, manifest, max_abs, rel_l2, stderr, videovla};
use videovla::models::t5::model::relative_position_bucket;
use videovla::models::t5::{
    encode_instructions, EmbeddingCache, EncodeOptions, T5Config, T5Encoder, T5Tokenizer,
};

const F32_TOL: f64 = 1e-5;
/// bf16 rounds every matmul input to 8 bits of mantissa; the reference does the same in a
/// different order, so the two bf16 results agree only to bf16 precision.
const BF16_TOL: f64 = 2e-2;
/// fp16 keeps 11 mantissa bits.
const F16_TOL: f64 = 2e-3;

fn case(model: &str, case: &str) -> (Tensor, Tensor) {
    let t = load_tensors(&fixture(&format!("t5/{model}-{case}.safetensors")));
    (t["input_ids"].clone(), t["last_hidden_state"].clone())
}

#[test]
fn f32_matches_transformers_two_configs() {
    let m = manifest("t5");
    for model in ["t5-a", "t5-b"] {
        let enc = T5Encoder::load(
            &fixture(&format!("t5/{model}")),
            DType::F32,
            &common::device(),
        )
        .unwrap();
        for c in ["ids226", "short"] {
            let (ids, want) = case(model, c);
            let got = enc.forward(&ids).unwrap();
            assert_eq!(got.dims(), want.dims());
            let want_shape: Vec<usize> =
                serde_json::from_value(m["models"][model]["cases"][c]["shape"].clone()).unwrap();
            assert_eq!(got.dims(), want_shape.as_slice());
            let r = rel_l2(&got, &want);
            eprintln!(
                "{model} {c} {:?}: rel-L2 {r:.3e}, max-abs {:.3e}",
                ids.dims(),
                max_abs(&got, &want)
            );
            assert!(r <= F32_TOL, "{model} {c}: rel-L2 {r:.3e} > {F32_TOL:e}");
        }
    }
}

#[test]
fn half_precision_matches_transformers_half() {
    let m = manifest("t5");
    // transformers 5.23 keeps `wo` in fp32 for fp16 loads only; our loader mirrors that.
    assert_eq!(m["models"]["t5-a"]["bf16"]["wo_dtype"], "torch.bfloat16");
    assert_eq!(m["models"]["t5-a"]["f16"]["wo_dtype"], "torch.float32");
    let (_, f32_ref) = case("t5-a", "ids226");
    for (key, dtype, tol) in [
        ("bf16", DType::BF16, BF16_TOL),
        ("f16", DType::F16, F16_TOL),
    ] {
        let enc = T5Encoder::load(&fixture("t5/t5-a"), dtype, &common::device()).unwrap();
        let t = load_tensors(&fixture(&format!("t5/t5-a-{key}.safetensors")));
        let got = enc.forward(&t["input_ids"]).unwrap();
        assert_eq!(got.dtype(), dtype);
        let r = rel_l2(&got, &t["last_hidden_state"]);
        eprintln!(
            "t5-a {key}: rel-L2 {r:.3e} vs transformers {key}, {:.3e} vs transformers f32 \
             (transformers {key} vs f32: {:.3e})",
            rel_l2(&got, &f32_ref),
            rel_l2(&t["last_hidden_state"], &f32_ref)
        );
        assert!(r <= tol, "{key} rel-L2 {r:.3e} > {tol:e}");
    }
}

#[test]
fn relative_position_buckets_match_torch_exactly() {
    let m = manifest("t5");
    let t = load_tensors(&fixture("t5/buckets.safetensors"));
    let rel = t["relative_position"].to_vec1::<i64>().unwrap();
    for model in ["t5-a", "t5-b"] {
        let cfg = &m["models"][model]["config"];
        let nb = cfg["relative_attention_num_buckets"].as_u64().unwrap() as usize;
        let md = cfg["relative_attention_max_distance"].as_u64().unwrap() as usize;
        let want = t[model].to_vec1::<i64>().unwrap();
        for (r, w) in rel.iter().zip(&want) {
            assert_eq!(
                i64::from(relative_position_bucket(*r, nb, md)),
                *w,
                "{model}: bucket of relative position {r}"
            );
        }
    }
}

/// candle-transformers' T5 encoder, on the same weights, agrees in f32: the math is the same,
/// our port differs in dtype handling (see `models::t5::model`).
#[test]
fn candle_transformers_t5_agrees_in_f32() {
    use candle_transformers::models::t5 as ct5;
    let dir = fixture("t5/t5-a");
    let cfg: ct5::Config =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    let files = videovla::checkpoint::weight_files(&dir).unwrap();
    let vb = videovla::checkpoint::var_builder(&files, DType::F32, &common::device()).unwrap();
    let mut theirs = ct5::T5EncoderModel::load(vb, &cfg).unwrap();
    let (ids, want) = case("t5-a", "ids226");
    let y = theirs.forward(&ids.to_dtype(DType::U32).unwrap()).unwrap();
    let r = rel_l2(&y, &want);
    eprintln!("candle-transformers t5 vs transformers: rel-L2 {r:.3e}");
    assert!(r <= F32_TOL, "candle-transformers rel-L2 {r:.3e}");
}

#[test]
fn loads_the_shared_sharded_fixture_and_reports_missing_keys() {
    let dir = fixture("models/t5-tiny");
    let enc = T5Encoder::load(&dir, DType::F32, &common::device()).unwrap();
    assert!(enc.config().activation().unwrap().0);
    let ids = Tensor::new(&[[5i64, 9, 1, 0]], &common::device()).unwrap();
    let y = enc.forward(&ids).unwrap();
    assert_eq!(y.dims(), &[1, 4, 32]);
    // A config whose sizes do not match the weights is a clear error, not a panic.
    let tmp = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(&dir).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, tmp.path().join(p.file_name().unwrap())).unwrap();
    }
    let mut cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("config.json")).unwrap()).unwrap();
    cfg["num_layers"] = 5.into();
    std::fs::write(tmp.path().join("config.json"), cfg.to_string()).unwrap();
    let e = T5Encoder::load(tmp.path(), DType::F32, &common::device())
        .unwrap_err()
        .to_string();
    assert!(e.contains("block.3"), "{e}");
    assert!(T5Config::from_path(&fixture("t5")).is_err());
}

#[test]
fn component_cli_matches_reference() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("out.safetensors");
    let input = fixture("t5/t5-b-short.safetensors");
    let model = fixture("t5/t5-b");
    let o = videovla(&[
        "component",
        "t5",
        "--model",
        model.to_str().unwrap(),
        "--input",
        input.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let got = &load_tensors(&out)["last_hidden_state"];
    let (_, want) = case("t5-b", "short");
    let r = rel_l2(got, &want);
    assert!(r <= F32_TOL, "rel-L2 {r:.3e}");
    // Wrong input tensor name.
    let bad = tmp.path().join("bad.safetensors");
    let x = Tensor::zeros((1, 3), DType::I64, &common::device()).unwrap();
    candle_core::safetensors::save(&std::collections::HashMap::from([("ids", x)]), &bad).unwrap();
    let o = videovla(&[
        "component",
        "t5",
        "--model",
        model.to_str().unwrap(),
        "--input",
        bad.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no `input_ids`"), "{}", stderr(&o));
}

/// Tokenizer + encoder end to end: the instruction behind `ids226`, encoded from text.
#[test]
fn encode_text_cli_end_to_end_with_cache() {
    let texts: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("t5/token_ids.json")).unwrap())
            .unwrap();
    let text = texts["texts"][1].as_str().unwrap();
    let (_, want) = case("t5-a", "ids226");
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("emb.safetensors");
    let cache = tmp.path().join("cache");
    let model = fixture("t5/t5-a");
    let args = |extra: &[&str]| {
        let mut v = vec![
            "encode-text".to_string(),
            "--model".into(),
            model.to_str().unwrap().into(),
            "--output".into(),
            out.to_str().unwrap().into(),
            "--cache".into(),
            cache.to_str().unwrap().into(),
        ];
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };
    // Tokenizer found next to the model (../tokenizer/tokenizer.json, diffusers layout).
    for round in 0..2 {
        let a = args(&[text, ""]);
        let o = videovla(&a.iter().map(String::as_str).collect::<Vec<_>>());
        assert!(o.status.success(), "{}", stderr(&o));
        let err = stderr(&o);
        assert!(
            err.contains(&format!("({} from cache)", 2 * round)),
            "{err}"
        );
        let t = load_tensors(&out);
        let emb = &t["last_hidden_state"];
        assert_eq!(emb.dims(), &[2, 226, 32]);
        let r = rel_l2(&emb.get(0).unwrap().unsqueeze(0).unwrap(), &want);
        assert!(r <= F32_TOL, "round {round}: rel-L2 {r:.3e}");
        let ids = t["input_ids"].to_vec2::<i64>().unwrap();
        assert_eq!(ids[1][..2], [1, 0]); // empty instruction: </s> then padding
    }
    // Same through the library, from spiece.model, with the cache warm.
    let tok = T5Tokenizer::from_path(&fixture("t5/spiece.model")).unwrap();
    let c = EmbeddingCache::open(&cache).unwrap();
    let opts = EncodeOptions {
        model_dir: &model,
        dtype: DType::F32,
        device: &common::device(),
        max_length: 226,
        batch_size: 1,
        cache: Some(&c),
        model_id: None,
    };
    let e = encode_instructions(&tok, &[text, "a new one"], &opts).unwrap();
    assert_eq!(e.cache_hits, 1);
    assert_eq!(e.embeddings.dims(), &[2, 226, 32]);
    let r = rel_l2(&e.embeddings.get(0).unwrap().unsqueeze(0).unwrap(), &want);
    assert!(r <= F32_TOL);
}
