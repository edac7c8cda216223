//! `rstp-onboard`: the car-side binary. Subcommands:
//!
//! * `track` — drive a planned trajectory with pure pursuit in the simulated car and report how
//!   it went (see `rstp_onboard::track`).
//!
//! Logs go to stderr, filtered by `RUST_LOG` (default `info`); reports go to stdout.

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::process::ExitCode;
use rstp_onboard::track::{track_command, TrackArgs};

#[derive(Debug, Parser)]
#[command(name = "rstp-onboard", version, about = "The car side of rstp: pure pursuit with reverse gear and the simulated car")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Debug, Subcommand)]
enum Cmd {
    /// Track a trajectory JSON with pure pursuit in the simulated car on a scene, and report
    /// whether it reached the goal, collided, and how closely it tracked.
    Track(TrackArgs),
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match run(cli) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", message(&e));
            ExitCode::FAILURE
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<()> {
    match cli.command {
        Cmd::Track(args) => {
            let (_, text) = track_command(&args)
                .with_context(|| format!("track {} on {}", args.trajectory.display(), args.scene.display()))?;
            println!("{}", text.trim_end());
        }
    }
    Ok(())
}

/// The error and its causes on one line, leaving out a cause that its parent's message already
/// spells out.
fn message(e: &anyhow::Error) -> String {
    let mut parts: Vec<String> = vec![];
    for cause in e.chain() {
        let m = cause.to_string();
        if parts.last().is_some_and(|p| p.contains(&m)) {
            continue;
        }
        parts.push(m);
    }
    parts.join(": ")
}
