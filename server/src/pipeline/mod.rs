//! The planning pipeline (paper §III-C and Algorithm 1, with our stages around it): one request
//! from a start pose to the goal.
//!
//! * [`plan`]: [`plan::RstpPlanner`] (the models loaded once), the request's settings and its
//!   result and report;
//! * [`candidate`]: a candidate with its origin, and the trace of a request;
//! * [`stages`]: the phases as small interfaces (refine, expand, verify) and the ordered lists of
//!   a request; [`fallback`]: the fallbacks (escape, wait); [`runner`]: runs them under one budget;
//! * the stages, each in the module of its concept: [`smoothing`], [`repair`], [`settle`]
//!   (refine), [`kinematic_fit`], [`retime`], [`compensate`], [`splice`] (expand), [`safety_filter`] (the paper's
//!   filter and the tracking check), [`escape`], [`wait`] (fallbacks);
//! * [`explain`]: `plan --explain`, why a request ended as it did, candidate by candidate;
//! * [`planner`]: RSTP (and RSTP-NSF, the plain Diffuser) behind the planner interface of
//!   `crate::classical::planner`, for the evaluation and the service.
//!
//! May use `crate::model`, `crate::classical` (Hybrid A* for the splices, the planner interface) and `rstp_onboard` (the
//! tracking check drives the car's pure pursuit); nothing of the service or the evaluation.

pub mod plan;
pub mod candidate;
pub mod stages;
pub mod runner;
pub mod fallback;
pub mod safety_filter;
pub mod smoothing;
pub mod repair;
pub mod settle;
pub mod kinematic_fit;
pub mod retime;
pub mod compensate;
pub mod splice;
pub mod route;
pub mod escape;
pub mod wait;
pub mod explain;
pub mod planner;
