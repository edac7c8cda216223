//! # rstp-server — the planning side of rstp
//!
//! Each concept of the paper lives in one module named after it (see ARCHITECTURE.md):
//! * [`reference_path`] — geometric guides with gear-shift points;
//! * `reeds_shepp`, `hybrid_astar` — the reference planner and the paper's BLM baseline;
//! * `mpc` — the data-generating MPC of eq. (mpc);
//! * [`scene_check`] — `rstp-server scene check`.

pub mod mpc;
pub mod datagen;
pub mod demo;
pub mod navigable;
pub mod npz;
pub mod reference_path;
pub mod reeds_shepp;
pub mod hybrid_astar;
pub mod planner;
pub mod safety_filter;
pub mod explain;
pub mod smoothing;
pub mod settle;
pub mod kinematic_fit;
pub mod retime;
pub mod splice;
pub mod escape;
pub mod wait;
pub mod repair;
pub mod guidance;
pub mod scene_check;
pub mod test_sets;
pub mod energy;
pub mod compose;
pub mod ddim;
pub mod plan;
pub mod serve;
pub mod confirm;
pub mod quality_gate;
pub mod astar;
pub mod mppi;
pub mod ompl;
pub mod eval;
