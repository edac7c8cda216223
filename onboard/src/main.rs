//! `rstp-onboard`: the car-side binary. Subcommands:
//!
//! * `track` — drive a planned trajectory with pure pursuit in the simulated car and report how
//!   it went (see `rstp_onboard::track`);
//! * `run` — the car on the MQTT deployment: pose out, plan requests, plans tracked with pure
//!   pursuit, failsafe stop (see `rstp_onboard::run`).
//!
//! Logs go to stderr, filtered by `RUST_LOG` (default `info`); reports go to stdout.

use anyhow::Context;
use clap::{Parser, Subcommand};
use std::process::ExitCode;
use rstp_onboard::run::{run_command, RunArgs};
use rstp_onboard::track::{track_command, TrackArgs};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;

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
    /// Drive the car through the MQTT planning service: publish the pose, request plans, track
    /// the newest valid plan, stop when plans go stale, say stop, or the broker is lost.
    #[command(after_help = rstp_onboard::run::EXIT_CODES_HELP)]
    Run(Box<RunArgs>),
}

fn main() -> ExitCode {
    rstp_proto::logging::init("info");
    let cli = Cli::parse();
    match run(cli) {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("error: {}", message(&e));
            ExitCode::FAILURE
        }
    }
}

/// The exit code: 0, or how the run went (`rstp_onboard::run::Outcome`).
fn run(cli: Cli) -> anyhow::Result<u8> {
    match cli.command {
        Cmd::Track(args) => {
            let (_, text) = track_command(&args)
                .with_context(|| format!("track {} on {}", args.trajectory.display(), args.scene.display()))?;
            println!("{}", text.trim_end());
        }
        Cmd::Run(args) => {
            check_sim_start(&args)?;
            let stop = Arc::new(AtomicBool::new(false));
            let flag = stop.clone();
            // SIGINT / SIGTERM: stop the car and leave cleanly (status offline).
            let _ = signal_thread(flag);
            let report = run_command(&args, stop).context("run")?;
            if args.json {
                println!("{}", serde_json::to_string(&report)?);
            } else {
                println!(
                    "vehicle {}: reached goal {}, collision {}, min clearance {:.3} m, plans {} ({} stop, {} adopted, {} rejected), stops {}, {:.1} s, control jitter p50 {:.3} ms p99 {:.3} ms",
                    report.vehicle,
                    report.reached_goal,
                    report.collision.is_some(),
                    report.min_clearance_m,
                    report.decisions.plans,
                    report.decisions.plans_stop,
                    report.decisions.plans_adopted,
                    report.decisions.plans_rejected,
                    report.decisions.stops.len(),
                    report.duration_s,
                    report.jitter.p50_ms,
                    report.jitter.p99_ms
                );
                for s in &report.decisions.stops {
                    println!("  stop at {:.2} s: {}", s.t, s.reason);
                }
            }
            return Ok(report.exit_code);
        }
    }
    Ok(0)
}

/// `run --start` of the simulated car: in range, inside the scene's bounds, clear of its map and of
/// its boxes at t = 0 (the car was started inside a wall or off the map).
fn check_sim_start(args: &RunArgs) -> anyhow::Result<()> {
    let (Some(start), Some(scene), rstp_onboard::run::BackendKind::Sim) = (&args.start, &args.scene, &args.backend) else {
        return Ok(());
    };
    let pose = rstp_proto::Pose::parse_csv(start).map_err(|e| anyhow::anyhow!("--start: {e}"))?;
    let scene = rstp_proto::Scene::load(scene)?;
    scene.check_pose_free("--start", &pose, 0.0).map_err(anyhow::Error::msg)
}

/// Sets `flag` on SIGINT or SIGTERM (a small tokio runtime on its own thread).
fn signal_thread(flag: Arc<AtomicBool>) -> std::io::Result<std::thread::JoinHandle<()>> {
    std::thread::Builder::new().name("signals".into()).spawn(move || {
        let Ok(rt) = tokio::runtime::Builder::new_current_thread().enable_all().build() else {
            return;
        };
        rt.block_on(async {
            #[cfg(unix)]
            {
                use tokio::signal::unix::{signal, SignalKind};
                if let Ok(mut term) = signal(SignalKind::terminate()) {
                    tokio::select! {
                        _ = tokio::signal::ctrl_c() => {},
                        _ = term.recv() => {},
                    }
                } else {
                    let _ = tokio::signal::ctrl_c().await;
                }
            }
            #[cfg(not(unix))]
            {
                let _ = tokio::signal::ctrl_c().await;
            }
        });
        tracing::info!("signal received: stopping the car");
        flag.store(true, Ordering::Relaxed);
    })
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
