//! # rstp-onboard — the car side of rstp
//!
//! Pure Rust (no ONNX Runtime), so it builds for the car's aarch64 Linux computer.
//!
//! * [`sim`] — the simulated car: kinematic bicycle with actuator limits, moving obstacles,
//!   collision and clearance checks, seeded localisation noise;
//! * [`pure_pursuit`] — the pure-pursuit tracker with reverse gear that drives planned
//!   trajectories, on schedule, stopping at gear shifts and at the goal;
//! * [`track`] — `rstp-onboard track`: a trajectory driven in the simulator, and its report
//!   ([`track::run_tracking`], reusable by the server's evaluation);
//! * [`decisions`] — the car's decisions (the failsafe stop, which plan is driven, latency
//!   compensation, confirmation) as a pure state machine: events in, commands and messages out;
//! * [`run`] — `rstp-onboard run`: the MQTT client of the deployment, the I/O around
//!   [`decisions`];
//! * [`mqtt`] — the MQTT client options every client of ours starts from (the car's, the
//!   planning service's);
//! * [`plan_lead`] — latency compensation: requests ask for plans that start once they will
//!   have arrived;
//! * [`udp`] — the JSON-over-UDP pose-in / command-out link to the real car's drivers;
//! * [`ros2`] (cargo feature `ros2`, on by default) — the native ROS 2 link over DDS (pure Rust,
//!   no ROS installation): Odometry in, AckermannDriveStamped out (docs/f1tenth.md).

pub mod decisions;
pub mod mqtt;
pub mod plan_lead;
pub mod pure_pursuit;
#[cfg(feature = "ros2")]
pub mod ros2;
pub mod run;
pub mod sim;
pub mod track;
pub mod udp;

pub use pure_pursuit::{PurePursuit, PurePursuitConfig};
pub use sim::{Command, NoiseConfig, SimCar, SimConfig};
pub use track::{run_tracking, TrackOptions, TrackReport};
