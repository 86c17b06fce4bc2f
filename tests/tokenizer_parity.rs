//! T5 tokenizer parity: ids from transformers 5.23 `T5TokenizerFast` (fixture
//! `tests/fixtures/t5/token_ids.json`, built from a unigram `spiece.model` trained with the
//! `sentencepiece` package) must be reproduced exactly from the `.model` (converted in Rust) and
//! from the `tokenizer.json` that transformers wrote.

mod common;

use common::{fixture, manifest, stderr, stdout};
use std::path::PathBuf;
use videovla::models::t5::T5Tokenizer;

struct Reference {
    texts: Vec<String>,
    ids: Vec<Vec<u32>>,
    ids_short: Vec<Vec<u32>>,
    lengths: Vec<usize>,
}

fn reference() -> Reference {
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(fixture("t5/token_ids.json")).unwrap())
            .unwrap();
    Reference {
        texts: get(&v, "texts"),
        ids: get(&v, "input_ids"),
        ids_short: get(&v, "input_ids_short"),
        lengths: get(&v, "unpadded_lengths"),
    }
}

fn get<T: serde::de::DeserializeOwned>(v: &serde_json::Value, k: &str) -> T {
    serde_json::from_value(v[k].clone()).unwrap()
}

fn sources() -> Vec<(&'static str, PathBuf)> {
    vec![
        ("spiece.model", fixture("t5/spiece.model")),
        ("tokenizer.json", fixture("t5/tokenizer/tokenizer.json")),
        // Directories: t5/ holds only spiece.model, t5/tokenizer/ only tokenizer.json.
        ("dir with spiece.model", fixture("t5")),
        ("dir with tokenizer.json", fixture("t5/tokenizer")),
    ]
}

fn check(name: &str, tok: &T5Tokenizer, r: &Reference) {
    let m = manifest("t5");
    assert_eq!(
        tok.vocab_size() as u64,
        m["tokenizer"]["vocab_size"].as_u64().unwrap(),
        "{name}"
    );
    assert_eq!(tok.pad_id(), 0);
    assert_eq!(tok.eos_id(), 1);
    for (max_len, want) in [(226, &r.ids), (32, &r.ids_short)] {
        let b = tok.encode_batch(&r.texts, max_len).unwrap();
        for (i, (got, want)) in b.ids.iter().zip(want.iter()).enumerate() {
            assert_eq!(
                got, want,
                "{name}, max_length {max_len}, text {i} {:?}",
                r.texts[i]
            );
        }
        for (i, &full) in r.lengths.iter().enumerate() {
            assert_eq!(
                b.truncated[i],
                full.saturating_sub(max_len),
                "{name}: cut of text {i}"
            );
            assert_eq!(
                b.lengths[i],
                full.min(max_len),
                "{name}: length of text {i}"
            );
        }
    }
}

#[test]
fn reference_covers_the_required_cases() {
    let r = reference();
    assert!(r.texts.len() >= 50);
    assert!(r.texts.iter().any(|t| t.is_empty()));
    assert!(r.texts.iter().any(|t| t.split_whitespace().count() >= 400));
    assert!(r.texts.iter().any(|t| t.contains("  ")));
    assert!(r
        .texts
        .iter()
        .any(|t| t.chars().any(|c| "éèàüñç".contains(c))));
    assert!(r
        .texts
        .iter()
        .any(|t| t.chars().any(|c| c.is_ascii_digit())));
    assert!(
        r.lengths.iter().any(|&l| l > 226),
        "no text exceeds 226 tokens"
    );
}

#[test]
fn same_ids_as_t5_tokenizer_fast_from_every_source() {
    let r = reference();
    for (name, path) in sources() {
        let tok = T5Tokenizer::from_path(&path).unwrap_or_else(|e| panic!("{name}: {e}"));
        check(name, &tok, &r);
    }
    let verbatim =
        T5Tokenizer::from_tokenizer_json_verbatim(&fixture("t5/tokenizer/tokenizer.json")).unwrap();
    check("tokenizer.json verbatim", &verbatim, &r);
}

#[test]
fn converted_spm_saves_an_equivalent_tokenizer_json() {
    let r = reference();
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("tokenizer.json");
    T5Tokenizer::from_path(&fixture("t5/spiece.model"))
        .unwrap()
        .save(&p)
        .unwrap();
    check(
        "saved",
        &T5Tokenizer::from_tokenizer_json_verbatim(&p).unwrap(),
        &r,
    );
}

#[test]
fn corrupt_or_foreign_files_are_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let bad = tmp.path().join("spiece.model");
    let bytes = std::fs::read(fixture("t5/spiece.model")).unwrap();
    std::fs::write(&bad, &bytes[..bytes.len() / 3]).unwrap();
    let e = T5Tokenizer::from_path(&bad).unwrap_err().to_string();
    assert!(e.contains("spiece.model"), "{e}");
    let json = tmp.path().join("tokenizer.json");
    std::fs::write(&json, r#"{"model": {"type": "BPE", "vocab": {}}}"#).unwrap();
    let e = T5Tokenizer::from_path(&json).unwrap_err().to_string();
    assert!(e.contains("Unigram"), "{e}");
    let e = T5Tokenizer::from_path(&tmp.path().join("nothing"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("no such"), "{e}");
}

#[test]
fn tokenize_cli_prints_padded_ids_and_warns_on_truncation() {
    let r = reference();
    let long = r.lengths.iter().position(|&l| l > 226).unwrap();
    let picks = [0, 10, long];
    for tok in ["t5/spiece.model", "t5/tokenizer"] {
        let path = fixture(tok);
        let mut args = vec!["tokenize", "--tokenizer", path.to_str().unwrap(), "--json"];
        args.extend(picks.iter().map(|&i| r.texts[i].as_str()));
        let o = common::videovla(&args);
        assert!(o.status.success(), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_str(stdout(&o).trim()).unwrap();
        let got: Vec<Vec<u32>> = serde_json::from_value(v["input_ids"].clone()).unwrap();
        let want: Vec<Vec<u32>> = picks.iter().map(|&i| r.ids[i].clone()).collect();
        assert_eq!(got, want, "{tok}");
        let cut = r.lengths[long] - 226;
        assert!(
            stderr(&o).contains(&format!("{cut} tokens were cut")),
            "{}",
            stderr(&o)
        );
    }
    // --max-length and the plain (one line per text) output.
    let path = fixture("t5/spiece.model");
    let o = common::videovla(&[
        "tokenize",
        "--tokenizer",
        path.to_str().unwrap(),
        "--max-length",
        "32",
        r.texts[1].as_str(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let line: Vec<u32> = stdout(&o)
        .split_whitespace()
        .map(|s| s.parse().unwrap())
        .collect();
    assert_eq!(line, r.ids_short[1]);
}

#[cfg(unix)]
#[test]
fn non_utf8_input_is_rejected_explicitly() {
    use std::os::unix::ffi::OsStringExt;
    let path = fixture("t5/spiece.model");
    let o = std::process::Command::new(env!("CARGO_BIN_EXE_videovla"))
        .args(["tokenize", "--tokenizer", path.to_str().unwrap(), "ok"])
        .arg(std::ffi::OsString::from_vec(b"caf\xe9 latin-1".to_vec()))
        .env_remove("RUST_LOG")
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = stderr(&o);
    assert!(
        err.contains("instruction #2 is not valid UTF-8") && err.contains("0xe9"),
        "{err}"
    );
    // The same through --file, with the line number.
    let tmp = tempfile::tempdir().unwrap();
    let f = tmp.path().join("in.txt");
    std::fs::write(&f, b"pick up the cup\nopen the dr\xffawer\n").unwrap();
    let o = common::videovla(&[
        "tokenize",
        "--tokenizer",
        path.to_str().unwrap(),
        "--file",
        f.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("line 2 of"), "{}", stderr(&o));
}
