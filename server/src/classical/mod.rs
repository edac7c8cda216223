//! The classical planners: the reference paths of the demonstrations, the paper's baselines and the
//! planner interface every planner implements (the learned one included, see [`planner`]).
//!
//! * [`reference_path`]: geometric guides with gear-shift points;
//! * [`reeds_shepp`], [`hybrid_astar`]: the reference planner and the paper's BLM baseline;
//! * [`astar`], [`mppi`], [`ompl`]: the other baselines of Table II;
//! * [`planner`]: the interface (`Planner`), one status, one query type.
//!
//! May use `rstp_proto` and `rstp_onboard`; the planner interface names the request settings of the
//! learned pipeline (`crate::pipeline::plan::PlanSettings`) for the service's requests. Nothing of
//! the service.

pub mod reference_path;
pub mod reeds_shepp;
pub mod hybrid_astar;
pub mod astar;
pub mod mppi;
pub mod ompl;
pub mod planner;
