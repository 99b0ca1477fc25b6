//! `steermap`: inspect, validate, apply and benchmark steermap steering artifacts, and run the
//! conformance vectors.
//!
//! Errors go to stderr as `error[<code>]: <message>` with exit status 1; usage errors exit 2
//! (clap).

use std::process::ExitCode;

use clap::Parser;

mod args;
mod commands;
mod io;

use args::{Cli, Command};

fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Inspect { file, json } => commands::inspect::run(&file, json),
        Command::Validate { file, deep } => commands::validate::run(&file, deep),
        Command::Apply {
            file,
            input,
            output,
            step,
            alpha,
            tensor,
        } => commands::apply::run(&file, &input, &output, step, alpha, &tensor),
        Command::Conformance { dir } => commands::conformance::run(&dir),
        Command::Reencode { file, output } => commands::reencode::run(&file, &output),
        Command::Bench {
            file,
            step,
            tokens,
            iters,
            alpha,
            calls,
        } => commands::bench::run(&file, step, tokens, iters, alpha, calls.map(|c| c as usize)),
        Command::View {
            files,
            port,
            viewer,
        } => commands::view::run(&files, port, viewer.as_deref()),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error[{}]: {}", e.code(), e.message());
            ExitCode::FAILURE
        }
    }
}
