//! `rstp-server`: the planning side of rstp.

use anyhow::Result;
use clap::{Parser, Subcommand};
use std::path::PathBuf;
use std::process::ExitCode;

#[derive(Parser)]
#[command(name = "rstp-server", version, about = "RSTP planning server: scenes, demonstrations, planning")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Scene files.
    Scene {
        #[command(subcommand)]
        command: SceneCommand,
    },
}

#[derive(Subcommand)]
enum SceneCommand {
    /// Validate scene files and say clearly what is wrong.
    Check {
        /// Scene files (TOML).
        #[arg(required = true)]
        files: Vec<PathBuf>,
        /// Print the report as JSON.
        #[arg(long)]
        json: bool,
    },
}

fn init_logging() {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr).init();
}

fn main() -> ExitCode {
    init_logging();
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Command::Scene { command: SceneCommand::Check { files, json } } => {
            let mut failed = false;
            for f in &files {
                match rstp_server::scene_check::check_scene(f) {
                    Ok(report) => {
                        if json {
                            println!("{}", serde_json::to_string(&report)?);
                        } else {
                            println!(
                                "{}: ok — scene {:?}, {} polygons, bounds x [{:.2}, {:.2}] y [{:.2}, {:.2}], {} moving obstacle(s)",
                                f.display(),
                                report.name,
                                report.polygons,
                                report.bounds[0],
                                report.bounds[2],
                                report.bounds[1],
                                report.bounds[3],
                                report.moving_obstacles
                            );
                            for w in &report.warnings {
                                println!("  warning: {w}");
                            }
                        }
                    }
                    Err(e) => {
                        failed = true;
                        if json {
                            println!("{}", serde_json::json!({"file": f.display().to_string(), "error": e.to_string()}));
                        } else {
                            eprintln!("{}: invalid — {e}", f.display());
                        }
                    }
                }
            }
            Ok(if failed { ExitCode::from(1) } else { ExitCode::SUCCESS })
        }
    }
}
