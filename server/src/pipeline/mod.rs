//! The planning pipeline (paper §III-C and Algorithm 1, with our stages around it): one request
//! from a start pose to the goal.
//!
//! * [`plan`]: [`plan::RstpPlanner`] (the models loaded once), the request's settings and its
//!   result and report;
//! * the stages, each in the module of its concept: [`smoothing`], [`repair`], [`settle`]
//!   (refine), [`kinematic_fit`], [`retime`], [`splice`] (expand), [`safety_filter`] (the paper's
//!   filter and the tracking check), [`escape`], [`wait`] (fallbacks);
//! * [`explain`]: `plan --explain`, why a request ended as it did, candidate by candidate.
//!
//! May use `crate::model`, `crate::classical` (Hybrid A* for the splices) and `rstp_onboard` (the
//! tracking check drives the car's pure pursuit); nothing of the service or the evaluation.

pub mod plan;
pub mod safety_filter;
pub mod smoothing;
pub mod repair;
pub mod settle;
pub mod kinematic_fit;
pub mod retime;
pub mod splice;
pub mod escape;
pub mod wait;
pub mod explain;
