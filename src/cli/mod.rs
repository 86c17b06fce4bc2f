//! Argument parsing and dispatch: one file per subcommand, shared option groups flattened in.

use anyhow::Result;
use clap::{Parser, Subcommand};

mod bench;
mod bench_bundle;
mod bench_data;
mod bench_predict;
mod bench_train;
mod bench_video;
mod component;
mod component_t5;
mod component_transformer;
mod component_vae;
mod config;
mod convert;
mod encode_text;
mod export;
mod imagine;
mod inspect;
mod measure;
mod merge_lora;
mod motion_similarity;
mod opts;
mod policy_opts;
mod predict;
mod preprocess;
mod report;
mod schedule;
mod serve;
mod stats;
mod tokenize;
mod train;
mod train_vae;

pub use opts::{ComponentIo, ConfigOpts, GlobalOpts, SetOpts};

/// VideoVLA in Rust: a robot policy made from the CogVideoX-5B video diffusion transformer.
///
/// Given a camera image and an instruction, one diffusion transformer jointly denoises a chunk of
/// future 7-D robot actions and the video latents of the future it imagines.
#[derive(Parser, Debug)]
#[command(
    name = "videovla",
    version,
    about,
    long_about,
    propagate_version = true,
    after_help = "Developer commands (per-component runs, tokenizer, schedules, benchmarks): \
                  `videovla help-dev`."
)]
pub struct Cli {
    #[command(flatten)]
    pub global: GlobalOpts,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Show what a checkpoint holds: format, tensor count, parameters, dtypes (and every tensor).
    Inspect(inspect::InspectArgs),
    /// Print a resolved, validated config (a preset or file plus --set overrides) as JSON.
    Config(config::ConfigArgs),
    /// Run one network (VAE, T5, transformer) on tensors from a safetensors file.
    #[command(hide = true)]
    Component(component::ComponentArgs),
    /// Time a component (and its peak memory) for comparison with the PyTorch reference.
    #[command(hide = true)]
    Bench(bench::BenchArgs),
    /// Action statistics of a robot dataset (mean/std/min/max/q01/q99 per dim) for normalisation.
    Stats(stats::StatsArgs),
    /// Encode training windows once with the frozen VAE and T5 into latent shards (resumable).
    Preprocess(preprocess::PreprocessArgs),
    /// T5 token ids of instructions, padded/truncated as the text encoder is fed.
    #[command(hide = true)]
    Tokenize(tokenize::TokenizeArgs),
    /// Instructions -> T5 embeddings [B, 226, 4096] (safetensors), with an optional cache.
    #[command(hide = true)]
    EncodeText(encode_text::EncodeTextArgs),
    /// A sampler's per-step table: timesteps, alphas_cumprod, CFG scales, coefficients.
    #[command(hide = true)]
    Schedule(schedule::ScheduleArgs),
    /// Predict the next action chunk from an observation image and an instruction.
    Predict(predict::PredictArgs),
    /// Predict, then decode the imagined future: MP4, PNG frames and a contact sheet.
    Imagine(imagine::ImagineArgs),
    /// Convert a released SAT checkpoint (or a diffusers backbone) into a videovla checkpoint.
    Convert(convert::ConvertArgs),
    /// Serve the policy: openpi websocket protocol (msgpack-numpy), GET /healthz, POST /act.
    Serve(serve::ServeArgs),
    /// Train or fine-tune the DiT (recipes: demo, oxe-pretrain, finetune); resumable.
    Train(train::TrainArgs),
    /// Train or fine-tune the CogVideoX VAE on dataset clips (recipe: demo-vae); resumable.
    TrainVae(train_vae::TrainVaeArgs),
    /// Make a training checkpoint a self-contained bundle (weights, norm stats, VAE, T5, tokenizer).
    Export(export::ExportArgs),
    /// Fold LoRA adapters into the base weights: W' = W + (alpha/r)·B·A; writes a plain checkpoint.
    MergeLora(merge_lora::MergeLoraArgs),
    /// Imagination-execution motion similarity of two videos (tracked foreground trajectories,
    /// Hungarian matching, mean cosine similarity).
    MotionSimilarity(motion_similarity::MotionSimilarityArgs),
    /// Write a closed-loop evaluation's HTML report: success table with intervals and baselines,
    /// and per episode the observation, the imagined future and the executed rollout.
    Report(report::ReportArgs),
    /// List the developer commands (component, tokenize, encode-text, schedule, bench).
    #[command(hide = true)]
    HelpDev,
}

/// Logging to stderr: RUST_LOG wins, else -q/-v pick the level.
pub fn init_logging(g: &GlobalOpts) {
    let default = match (g.quiet, g.verbose) {
        (true, _) => "error",
        (false, 0) => "info",
        (false, 1) => "debug",
        _ => "trace",
    };
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(stderr_colours())
        .with_target(false)
        .try_init();
}

/// Colours only on a terminal, and never with `NO_COLOR` set to a non-empty value (no-color.org).
fn stderr_colours() -> bool {
    use std::io::IsTerminal;
    std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
}

pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Inspect(a) => inspect::run(&cli.global, a),
        Command::Report(a) => report::run(&cli.global, a),
        Command::Config(a) => config::run(&cli.global, a),
        Command::Convert(a) => convert::run(&cli.global, a),
        Command::Predict(a) => predict::run(&cli.global, a),
        Command::Imagine(a) => imagine::run(&cli.global, a),
        Command::Component(a) => component::run(&cli.global, a),
        Command::Bench(a) => bench::run(&cli.global, a),
        Command::Stats(a) => stats::run(&cli.global, a),
        Command::Preprocess(a) => preprocess::run(&cli.global, a),
        Command::Tokenize(a) => tokenize::run(&cli.global, a),
        Command::EncodeText(a) => encode_text::run(&cli.global, a),
        Command::Schedule(a) => schedule::run(&cli.global, a),
        Command::Serve(a) => serve::run(&cli.global, a),
        Command::Train(a) => train::run(&cli.global, a),
        Command::TrainVae(a) => train_vae::run(&cli.global, a),
        Command::Export(a) => export::run(&cli.global, a),
        Command::MergeLora(a) => merge_lora::run(&cli.global, a),
        Command::MotionSimilarity(a) => motion_similarity::run(&cli.global, a),
        Command::HelpDev => {
            print!("{}", dev_help());
            Ok(())
        }
    }
}

/// The developer commands, which `videovla --help` leaves out (their names, flags and outputs
/// are contracts of the parity scripts and benchmarks), with their one-line descriptions.
pub fn dev_help() -> String {
    use clap::CommandFactory;
    let cmd = Cli::command();
    let dev: Vec<&clap::Command> = cmd
        .get_subcommands()
        .filter(|c| c.is_hide_set() && c.get_name() != "help-dev")
        .collect();
    let width = dev.iter().map(|c| c.get_name().len()).max().unwrap_or(0);
    let mut out =
        String::from("Developer commands (not in `videovla --help`; each answers `--help`):\n");
    for c in dev {
        let about = c.get_about().map(|a| a.to_string()).unwrap_or_default();
        out += &format!("  {:width$}  {about}\n", c.get_name());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::Cli;
    use clap::CommandFactory;

    fn check(cmd: &clap::Command, path: &str, missing: &mut Vec<String>) {
        if cmd.get_about().is_none() && !path.is_empty() {
            missing.push(format!("`{path}` has no description"));
        }
        for a in cmd.get_arguments() {
            let id = a.get_id().as_str();
            if id == "help" || id == "version" {
                continue;
            }
            if a.get_help().is_none() && a.get_long_help().is_none() {
                missing.push(format!("`{path} --{id}` has no help text"));
            }
        }
        for sub in cmd.get_subcommands() {
            if sub.get_name() == "help" {
                continue;
            }
            check(sub, format!("{path} {}", sub.get_name()).trim(), missing);
        }
    }

    #[test]
    fn every_subcommand_and_option_is_documented() {
        let cmd = Cli::command();
        cmd.clone().debug_assert();
        let mut missing = Vec::new();
        check(&cmd, "", &mut missing);
        assert!(
            missing.is_empty(),
            "undocumented CLI items:\n{}",
            missing.join("\n")
        );
    }

    #[test]
    fn every_subcommand_has_work_to_do() {
        // A command group without subcommands would be a command that does nothing.
        fn walk(c: &clap::Command) {
            for s in c.get_subcommands() {
                if s.is_subcommand_required_set() || s.get_subcommands().next().is_some() {
                    assert!(
                        s.get_subcommands().any(|x| x.get_name() != "help"),
                        "`{}` has no subcommands",
                        s.get_name()
                    );
                }
                walk(s);
            }
        }
        walk(&Cli::command());
    }
}
