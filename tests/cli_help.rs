//! `videovla --help` lists the user commands only; the developer commands stay reachable
//! (`videovla help-dev`, and each still answers `--help`).

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_videovla");

const USER: &[&str] = &[
    "inspect",
    "config",
    "stats",
    "preprocess",
    "predict",
    "imagine",
    "convert",
    "serve",
    "train",
    "train-vae",
    "merge-lora",
    "motion-similarity",
    "report",
];
const DEVELOPER: &[&str] = &["component", "tokenize", "encode-text", "schedule", "bench"];

fn run(args: &[&str]) -> String {
    let out = Command::new(BIN).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "videovla {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// Names of the entries of the `Commands:` section of a clap help text.
fn listed_commands(help: &str) -> Vec<String> {
    help.lines()
        .skip_while(|l| !l.starts_with("Commands:"))
        .skip(1)
        .take_while(|l| l.starts_with("  "))
        .filter_map(|l| l.split_whitespace().next().map(str::to_string))
        .collect()
}

#[test]
fn main_help_lists_user_commands_only() {
    for flag in ["--help", "-h"] {
        let help = run(&[flag]);
        let listed = listed_commands(&help);
        for c in USER {
            assert!(
                listed.iter().any(|l| l == c),
                "`{c}` missing from {flag}:\n{help}"
            );
        }
        for c in DEVELOPER {
            assert!(
                !listed.iter().any(|l| l == c),
                "`{c}` listed by {flag}:\n{help}"
            );
        }
        assert!(help.contains("videovla help-dev"), "{help}");
    }
}

#[test]
fn developer_commands_are_listed_by_help_dev_and_answer_help() {
    let dev = run(&["help-dev"]);
    for c in DEVELOPER {
        assert!(
            dev.lines().any(|l| l.split_whitespace().next() == Some(c)),
            "`{c}` missing from help-dev:\n{dev}"
        );
        let help = run(&[c, "--help"]);
        assert!(
            help.contains(&format!("videovla {c}")),
            "{c} --help:\n{help}"
        );
    }
    for c in USER {
        assert!(
            !dev.lines().any(|l| l.split_whitespace().next() == Some(c)),
            "user command `{c}` in help-dev:\n{dev}"
        );
    }
    // The subcommands of `component` and `bench` keep their names.
    let component = run(&["component", "--help"]);
    for sub in ["transformer", "dit", "vae-encode", "vae-decode", "t5"] {
        assert!(
            listed_commands(&component).iter().any(|l| l == sub),
            "{component}"
        );
    }
    let bench = run(&["bench", "--help"]);
    for sub in ["vae", "data", "predict", "train", "video", "make-bundle"] {
        assert!(listed_commands(&bench).iter().any(|l| l == sub), "{bench}");
    }
}
