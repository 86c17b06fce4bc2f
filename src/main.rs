//! The `videovla` command line. Library code lives in `videovla::*`; this binary only parses
//! arguments, sets up logging and the device, and reports errors on one line.

mod cli;

use clap::Parser;

fn main() -> std::process::ExitCode {
    // Before any tensor exists: freed activation buffers are reused, not unmapped.
    videovla::util::alloc::tune_for_tensors();
    // Before any thread exists: candle re-derives its thread count per op otherwise.
    videovla::util::threads::pin_worker_count();
    let args = cli::Cli::parse();
    cli::init_logging(&args.global);
    match cli::run(args) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            // `{:#}` joins the context chain on one line: "inspect x: x.safetensors: truncated ...".
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
