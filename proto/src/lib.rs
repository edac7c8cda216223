//! # rstp-proto — the shared vocabulary of rstp
//!
//! Everything the planning server and the onboard binary must agree on lives here exactly once:
//!
//! * [`pose`] — planar poses and angle helpers;
//! * [`vehicle`] — the F1TENTH vehicle parameters and its footprint (rectangle about the rear axle);
//! * [`kinematics`] — the kinematic bicycle and the improved-Euler step of the paper's eq. (mpc);
//! * [`trajectory`] — timed trajectories (the JSON that `rstp-onboard track` reads and
//!   `rstp-server plan` writes) and the conversion from the model's `[x, y, cos, sin]` form;
//! * [`scene`] — scene files (map, goal, bounds, vehicle, moving boxes) and the map loaders
//!   ([`map`]: TPCAP CSV polygons and ROS map_server occupancy grids);
//! * [`limits`] — the ranges every number from a file or a command line is checked against;
//! * [`geometry`] — collision tests and clearance of the footprint against static polygons and
//!   moving boxes (on `parry2d`);
//! * [`picture`] — SVG pictures of scenes, trajectories and executed runs;
//! * [`wire`] — the MQTT messages and topics between the car and the planning service (v1);
//! * [`record`] — recordings of runs in Foxglove's schemas (MCAP, and a live view's channels;
//!   feature `record`);
//! * [`auth`] — the plans' MAC with a key shared by the service and the car;
//! * [`fuzz`] — the fuzz targets' entry points (untrusted bytes into every parser above).

pub mod auth;
pub mod fuzz;
pub mod geometry;
pub mod logging;
pub mod kinematics;
pub mod limits;
pub mod map;
pub mod picture;
pub mod pose;
#[cfg(feature = "record")]
pub mod record;
pub mod scene;
pub mod stats;
pub mod trajectory;
pub mod vehicle;
pub mod wire;

pub use kinematics::{Control, State};
pub use pose::Pose;
pub use scene::{MovingBox, Scene};
pub use trajectory::{Gear, TrajPoint, Trajectory};
pub use vehicle::Vehicle;
