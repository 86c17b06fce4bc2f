//! Logs fit their destination: no ANSI escape codes when stderr is not a terminal, and `-q`
//! leaves only errors.

use std::process::Command;

fn predict(extra: &[&str], env: &[(&str, &str)]) -> std::process::Output {
    let root = env!("CARGO_MANIFEST_DIR");
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_videovla"));
    cmd.current_dir(root)
        .args(extra)
        .args([
            "predict",
            "--checkpoint",
            "assets/tiny-videovla",
            "--image",
            "assets/observation.png",
            "--instruction",
            "pick up the can",
            "--unnorm-key",
            "fractal20220817_data",
        ])
        .env_remove("RUST_LOG")
        .env_remove("NO_COLOR");
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().expect("runs videovla")
}

#[test]
fn piped_stderr_has_log_lines_and_no_escape_codes() {
    let out = predict(&[], &[]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("INFO"),
        "info logs expected on stderr, got: {err}"
    );
    assert!(
        !err.contains('\u{1b}'),
        "escape codes in piped stderr: {err:?}"
    );
}

#[test]
fn quiet_leaves_only_errors() {
    let out = predict(&["-q"], &[]);
    assert!(out.status.success());
    assert!(
        out.stderr.is_empty(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!out.stdout.is_empty(), "the actions still go to stdout");
}
