//! Helpers shared by the integration tests: fixture paths, tensor files, error metrics, and
//! running the `videovla` binary.
#![allow(dead_code)]

use candle_core::{DType, Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::process::Output;
use std::sync::OnceLock;

/// Device of the parity suites: `VIDEOVLA_TEST_DEVICE` = `cpu` (default), `cuda` or `cuda:N`
/// (`scripts/gpu_check.sh` runs them on a GPU against the same fixtures).
pub fn device() -> Device {
    static DEV: OnceLock<Device> = OnceLock::new();
    DEV.get_or_init(|| {
        let name = std::env::var("VIDEOVLA_TEST_DEVICE").unwrap_or_default();
        match name.as_str() {
            "" | "cpu" => Device::Cpu,
            "cuda" => {
                Device::new_cuda(0).unwrap_or_else(|e| panic!("VIDEOVLA_TEST_DEVICE=cuda: {e}"))
            }
            other => {
                let n = other
                    .strip_prefix("cuda:")
                    .and_then(|n| n.parse::<usize>().ok())
                    .unwrap_or_else(|| {
                        panic!("VIDEOVLA_TEST_DEVICE={other}: expected cpu, cuda or cuda:N")
                    });
                Device::new_cuda(n).unwrap_or_else(|e| panic!("VIDEOVLA_TEST_DEVICE={other}: {e}"))
            }
        }
    })
    .clone()
}

/// Compute dtype of the model-vs-fixture cases that honour `VIDEOVLA_TEST_DTYPE` (`f32`, the
/// default, or `bf16`); the other tests keep their own dtypes.
pub fn dtype() -> DType {
    match std::env::var("VIDEOVLA_TEST_DTYPE").as_deref() {
        Err(_) | Ok("") | Ok("f32") => DType::F32,
        Ok("bf16") => DType::BF16,
        Ok(other) => panic!("VIDEOVLA_TEST_DTYPE={other}: expected f32 or bf16"),
    }
}

/// Rel-L2 bound of those cases: the test's own f32 bound, or 2e-2 in bf16 (bf16 keeps 8 bits of
/// mantissa; norms, softmax and RoPE still run in f32).
pub fn tol(f32_tol: f64) -> f64 {
    if dtype() == DType::BF16 {
        2e-2
    } else {
        f32_tol
    }
}

/// The repository root: `VIDEOVLA_TEST_ROOT` when test binaries built elsewhere run in another
/// checkout (`scripts/gpu_check.sh --bins`), else the one they were built in.
pub fn root() -> PathBuf {
    std::env::var_os("VIDEOVLA_TEST_ROOT")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
}

/// `assets/<rel>`.
pub fn asset(rel: &str) -> PathBuf {
    root().join("assets").join(rel)
}

/// Copies a directory tree (a bundle to modify in a test).
pub fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let p = e.unwrap().path();
        let t = dst.join(p.file_name().unwrap());
        if p.is_dir() {
            copy_dir(&p, &t);
        } else {
            std::fs::copy(&p, &t).unwrap();
        }
    }
}

/// `tests/fixtures/<rel>`.
pub fn fixture(rel: &str) -> PathBuf {
    root().join("tests").join("fixtures").join(rel)
}

/// The `manifest.json` of a fixture group.
pub fn manifest(group: &str) -> serde_json::Value {
    let p = fixture(group).join("manifest.json");
    let text = std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
    serde_json::from_str(&text).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// All tensors of a safetensors file, on the test [`device`], in their stored dtype.
pub fn load_tensors(path: &Path) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(path, &device())
        .unwrap_or_else(|e| panic!("{}: {e}", path.display()))
}

/// ||a - b||_2 / ||b||_2 computed in f64.
pub fn rel_l2(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    let a = a.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
    let b = b.to_dtype(DType::F64).unwrap().flatten_all().unwrap();
    let num = (&a - &b)
        .unwrap()
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
        .sqrt();
    let den = b
        .sqr()
        .unwrap()
        .sum_all()
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
        .sqrt();
    if den == 0.0 {
        num
    } else {
        num / den
    }
}

/// max |a - b| in f64.
pub fn max_abs(a: &Tensor, b: &Tensor) -> f64 {
    assert_eq!(a.dims(), b.dims(), "shape mismatch");
    let a = a.to_dtype(DType::F64).unwrap();
    let b = b.to_dtype(DType::F64).unwrap();
    (&a - &b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f64>()
        .unwrap()
}

/// The `videovla` binary: `VIDEOVLA_TEST_BIN`, else the one cargo built with these tests.
pub fn videovla_bin() -> PathBuf {
    std::env::var_os("VIDEOVLA_TEST_BIN")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_videovla")))
}

/// Runs the built `videovla` binary with `args`.
pub fn videovla(args: &[&str]) -> Output {
    std::process::Command::new(videovla_bin())
        .args(args)
        .env_remove("RUST_LOG")
        .output()
        .expect("run videovla")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The RLDS fixture dataset `name` (`tests/fixtures/rlds`) through the built-in registry.
pub fn open_rlds(name: &str) -> videovla::data::source::OpenedDataset {
    videovla::data::source::OpenedDataset::open(
        &fixture("rlds"),
        name,
        &videovla::data::registry::Registry::builtin(),
        videovla::data::rlds::ReadOptions::default(),
    )
    .unwrap()
}

/// Asserts `|got - want| <= tol * (1 + |want|)` element-wise, naming `what` and the index.
pub fn assert_close(what: &str, got: &[f32], want: &[f32], tol: f32) {
    assert_eq!(got.len(), want.len(), "{what}: dims");
    for (i, (g, w)) in got.iter().zip(want).enumerate() {
        assert!(
            (g - w).abs() <= tol * (1.0 + w.abs()),
            "{what}[{i}]: {g} vs reference {w}"
        );
    }
}

/// The first line a spawned child prints on stdout (a server's address), waiting at most `wait`.
pub fn first_stdout_line(child: &mut std::process::Child, wait: std::time::Duration) -> String {
    use std::io::BufRead;
    let out = child.stdout.take().expect("child stdout is piped");
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let mut line = String::new();
        let _ = std::io::BufReader::new(out).read_line(&mut line);
        let _ = tx.send(line);
    });
    rx.recv_timeout(wait)
        .expect("the child printed its first line in time")
}
