//! RSTP, RSTP-NSF and the plain Diffuser behind the [`Planner`] interface, for the evaluation
//! (`plan`) and the planning service (`serve`: the request's scene and settings).
//!
//! [`RstpPlanner::plan`] takes `&mut self` (the sampler keeps buffers), the trait `&self`: the
//! adapter holds it in a [`Mutex`]. The planner plans to the scene's goal from times 0; queries to
//! another goal plan on a copy of the scene with that goal, and the trajectory's times are shifted
//! by the query's `t0` (the obstacles are predicted from `t0`). The Diffuser is the plain
//! (non-energy) model alone: no obstacle term (it does not see the moving boxes), no filter.

use crate::model::energy::LoadOptions;
use crate::pipeline::plan::{ModelPaths, PlanSettings, PlanStatus, RstpPlanner};
use crate::classical::planner::{rebase, PlanOutcome, PlanQuery, PlanTrace, Planner, Served};
use crate::pipeline::plan::PlanError;
use rstp_proto::{Pose, Scene, Trajectory};
use serde_json::json;
use std::sync::Mutex;
use std::time::Instant;

/// Which variant.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Variant {
    /// The paper's planner: StM + DyM terms, the safety filter.
    Rstp,
    /// The safety filter off: the first candidate.
    Nsf,
    /// The plain diffusion model: no composition, no filter, the moving boxes unseen.
    Diffuser,
}

/// The adapter (see the module docs).
pub struct RstpAdapter {
    inner: Mutex<RstpPlanner>,
    scene: Scene,
    settings: PlanSettings,
    variant: Variant,
    name: String,
}

impl std::fmt::Debug for RstpAdapter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RstpAdapter").field("name", &self.name).field("variant", &self.variant).finish()
    }
}

impl RstpAdapter {
    /// Load the bundles of `paths` for `scene` with `settings` (`no_filter` is set by the variant).
    pub fn load(
        scene: &Scene,
        paths: &ModelPaths,
        opts: &LoadOptions,
        mut settings: PlanSettings,
        variant: Variant,
    ) -> Result<Self, crate::pipeline::plan::PlanError> {
        let mut scene = scene.clone();
        match variant {
            Variant::Rstp => settings.no_filter = false,
            Variant::Nsf => settings.no_filter = true,
            Variant::Diffuser => {
                settings.no_filter = true;
                scene.obstacles.clear();
            }
        }
        let planner = RstpPlanner::load(paths, opts, settings.ddim)?;
        let name = match variant {
            Variant::Rstp => "rstp",
            Variant::Nsf => "rstp-nsf",
            Variant::Diffuser => "diffuser",
        }
        .to_string();
        Ok(Self { inner: Mutex::new(planner), scene, settings, variant, name })
    }

    pub fn settings(&self) -> &PlanSettings {
        &self.settings
    }
}

impl Planner for RstpAdapter {
    fn name(&self) -> &str {
        &self.name
    }

    fn warm_up(&self) {
        let t = Instant::now();
        let r = match self.inner.lock() {
            Ok(mut p) => p.warm_up(&self.scene),
            Err(_) => return,
        };
        match r {
            Ok(()) => tracing::info!(ms = t.elapsed().as_secs_f64() * 1e3, "planner warmed up"),
            Err(e) => tracing::warn!(error = %e, "warm-up failed; the first request will be slower"),
        }
    }

    /// The request's scene and settings, planned as the variant plans (RSTP-NSF without the
    /// filter, the Diffuser without the boxes).
    fn serve(&self, scene: &Scene, start: &Pose, settings: &PlanSettings) -> Served {
        self.serve_traced(scene, start, settings).0
    }

    fn serve_traced(&self, scene: &Scene, start: &Pose, settings: &PlanSettings) -> (Served, Option<crate::pipeline::plan::PlanResult>) {
        let mut settings = settings.clone();
        settings.no_filter = self.variant != Variant::Rstp;
        let mut own;
        let scene = if self.variant == Variant::Diffuser {
            own = scene.clone();
            own.obstacles.clear();
            &own
        } else {
            scene
        };
        let result = match self.inner.lock() {
            Ok(mut p) => p.plan(scene, start, &settings),
            Err(_) => return (Served::Stop("planner error: the planner's lock was poisoned by an earlier panic".into()), None),
        };
        let served = match &result {
            Ok(r) => match (r.status, &r.trajectory) {
                (PlanStatus::Ok, Some(t)) if t.len() >= 2 => Served::Ok(rebase(t.points.clone())),
                _ => {
                    let why = if r.rejections.is_empty() {
                        "no acceptable candidate".to_string()
                    } else {
                        format!("safety filter rejected every batch: {}", r.rejections.join("; "))
                    };
                    // Why the fallbacks (escape, wait) found nothing either, where they were tried.
                    let fallbacks: Vec<String> = r.escape_failure.iter().chain(&r.wait_failure).cloned().collect();
                    Served::Stop(if fallbacks.is_empty() { why } else { format!("{why}; {}", fallbacks.join("; ")) })
                }
            },
            Err(PlanError::BadStart { start, why }) => Served::Refused(format!("start pose {start}: {why}")),
            Err(PlanError::BadInput(why)) => Served::Refused(why.clone()),
            Err(e) => {
                tracing::error!(error = %e, "planner error");
                Served::Stop(format!("planner error: {e}"))
            }
        };
        (served, result.ok())
    }

    fn plan(&self, query: &PlanQuery) -> PlanOutcome {
        self.plan_traced(query).0
    }

    /// [`Planner::plan`] and its trace: the settings of the query and the pipeline's result (moved,
    /// not copied: `plan` costs the same).
    fn plan_traced(&self, query: &PlanQuery) -> (PlanOutcome, Option<PlanTrace>) {
        let started = Instant::now();
        let mut settings = self.settings.clone();
        settings.t0 = query.t0;
        // A repeated request draws other noise, as serve's (seeded by the request id) do.
        settings.seed = settings.seed.wrapping_add(u64::from(query.attempt));
        let other;
        let scene = if query.goal.distance(&self.scene.goal) < 1e-9 && (query.goal.yaw - self.scene.goal.yaw).abs() < 1e-9 {
            &self.scene
        } else {
            let mut s = self.scene.clone();
            s.goal = query.goal;
            other = s;
            &other
        };
        let result = match self.inner.lock() {
            Ok(mut p) => p.plan(scene, &query.start, &settings),
            Err(_) => {
                let outcome = PlanOutcome {
                    path: None,
                    trajectory: None,
                    planning_time: started.elapsed(),
                    failure: Some("the planner's lock was poisoned by an earlier panic".into()),
                    stats: json!({ "planner": self.name, "error_kind": "poisoned" }),
                };
                return (outcome, None);
            }
        };
        let planning_time = started.elapsed();
        match result {
            Ok(r) => {
                let stats = json!({
                    "planner": self.name,
                    "status": r.status,
                    "batches": r.batches,
                    "retries": r.retries,
                    "inference_ms": r.timing_ms.inference,
                    "filter_ms": r.timing_ms.filter,
                    "total_ms": r.timing_ms.total,
                    "obstacle_terms": r.obstacle_terms,
                    "rejections": r.rejections,
                    "chosen_fit": r.chosen.map(|c| c.fit_of.is_some()),
                    "chosen_retime": r.chosen.map(|c| c.retime_of.is_some()),
                    "chosen_splice": r.chosen.map(|c| c.splice_of.is_some()),
                    "chosen_route": r.chosen.map(|c| c.route),
                    "chosen_compensated": r.chosen.map(|c| c.compensated),
                    "escape": r.escape,
                    "wait": r.wait,
                });
                // A drive to a refuge is safer than standing in a box's way, but it is no plan to
                // the goal: a planning failure here (`serve` sends it; the car asks again there).
                let refuge = r.escape.as_ref().filter(|e| e.refuge_only).map(|e| e.refuge);
                let outcome = match (r.status, &r.trajectory) {
                    (PlanStatus::Ok, Some(_)) if refuge.is_some() => PlanOutcome {
                        path: None,
                        trajectory: None,
                        planning_time,
                        failure: Some(format!(
                            "stop: no acceptable candidate in {} batch(es); a refuge at ({:.2}, {:.2}) was found, no plan to the goal",
                            r.batches,
                            refuge.map_or(f64::NAN, |p| p.x),
                            refuge.map_or(f64::NAN, |p| p.y)
                        )),
                        stats,
                    },
                    (PlanStatus::Ok, Some(t)) if !t.is_empty() => {
                        let shifted = Trajectory::new(
                            t.points.iter().map(|p| rstp_proto::TrajPoint { t: p.t + query.t0, ..*p }).collect(),
                        );
                        PlanOutcome { path: None, trajectory: Some(shifted), planning_time, failure: None, stats }
                    }
                    _ => PlanOutcome {
                        path: None,
                        trajectory: None,
                        planning_time,
                        failure: Some(format!("stop: no acceptable candidate in {} batch(es)", r.batches)),
                        stats,
                    },
                };
                (outcome, Some(PlanTrace { settings, result: r }))
            }
            Err(e) => {
                let outcome = PlanOutcome {
                    path: None,
                    trajectory: None,
                    planning_time,
                    failure: Some(e.to_string()),
                    stats: json!({ "planner": self.name, "error_kind": "error" }),
                };
                (outcome, None)
            }
        }
    }
}
