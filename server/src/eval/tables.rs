//! Table III (composition weight sweep), Table IV (clearance along tracked runs) and the figures.
//!
//! * [`table3`]: on D_C, for each composed scene and each base (the static model's unconditional
//!   prediction, StM, or the dynamic model's, DyM with mask 0), plan from every start with the
//!   obstacle (conditional) weight nu in {0.8, 2.5, 5, 8}: F.Rate (stop, error, or a plan that is
//!   not collision-free) and the computation time's mean and standard deviation. The paper's
//!   "unconditional weight 5" has no place in its eq. (compose) (`eps_u + sum nu_i (eps_i - eps_u)`);
//!   with `--rule sum` the base weight is applied (`nu_base eps_u + sum nu_i eps_i`), with the
//!   default `shared` rule it is 1.
//! * [`table4`]: three starts per composed scene (the paper's, heading 0: the paper prints no
//!   heading), plan, track with pure pursuit in the simulated car with localization noise, and
//!   report along the executed run the share of ticks closer than 0.08 m to an obstacle (static map
//!   or moving box at that time) and the clearance's max / min / mean / std. One plan per start (no
//!   replanning while driving).
//! * [`yaw_rate_figure`], [`histogram_figure`], [`trajectories_figure`]: SVG figures.

use super::{build_planner, plan_min_clearance, EvalConfig, EvalError, PlannerName, Stats, Tracker};
use crate::model::energy::LoadOptions;
use crate::pipeline::plan::{ModelPaths, PlanSettings, Weights};
use crate::classical::planner::{PlanQuery, Planner};
use rstp_onboard::track::{run_tracking, TrackOptions};
use rstp_onboard::NoiseConfig;
use rstp_proto::geometry::Obstacles;
use rstp_proto::picture::{Picture, TrajStyle};
use rstp_proto::pose::wrap_angle;
use rstp_proto::{Pose, Scene, Trajectory};
use serde::Serialize;
use std::fmt::Write as _;

/// The paper's conditional weights of Table III, per scene and base: 0.8 / 2.5 / 5 / 8, except
/// that its first static-base rows are at 0.3 (CS_1) and 0.2 (CS_2).
pub fn table3_weights(scene: &str, base: Base) -> [f32; 4] {
    match (scene, base) {
        ("CS_1", Base::UncondStatic) => [0.3, 2.5, 5.0, 8.0],
        ("CS_2", Base::UncondStatic) => [0.2, 2.5, 5.0, 8.0],
        _ => [0.8, 2.5, 5.0, 8.0],
    }
}

/// The paper's Table IV starts (x, y) per composed scene.
pub const TABLE4_STARTS: [(&str, [[f64; 2]; 3]); 2] =
    [("CS_1", [[0.86, 0.03], [3.03, -0.07], [2.73, 0.32]]), ("CS_2", [[0.82, 0.07], [2.76, 0.47], [2.79, -0.11]])];

/// Danger threshold of Table IV (m).
pub const DANGER_M: f64 = 0.08;

/// Which unconditional prediction is the base of the composition.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Base {
    /// The dynamic model with mask 0.
    UncondDynamic,
    /// The static model.
    UncondStatic,
}

/// One cell of Table III.
#[derive(Debug, Clone, Serialize)]
pub struct Table3Row {
    pub scene: String,
    pub base: Base,
    pub weight: f32,
    pub n: usize,
    pub failures: usize,
    pub f_rate: f64,
    pub ct_mean_s: Option<f64>,
    pub ct_std_s: Option<f64>,
}

/// Run Table III for one scene and base over `starts`.
#[allow(clippy::too_many_arguments)]
pub fn table3_rows(
    scene: &Scene,
    starts: &[Pose],
    models: &ModelPaths,
    base: Base,
    settings: &PlanSettings,
    base_weight: f32,
    opts: &LoadOptions,
    progress: &dyn Fn(usize),
) -> Result<Vec<Table3Row>, EvalError> {
    let world = scene.static_world().map_err(|e| EvalError::Scene(e.to_string()))?;
    let dym = models.obstacle.clone().ok_or_else(|| EvalError::Planner {
        planner: "rstp".into(),
        why: "Table III needs the obstacle (DyM) bundle".into(),
    })?;
    let paths = match base {
        Base::UncondStatic => models.clone(),
        Base::UncondDynamic => ModelPaths { base: dym, ..models.clone() },
    };
    let mut rows = Vec::new();
    let mut done = 0;
    for w in table3_weights(&scene.name, base) {
        let s = PlanSettings { weights: Weights { base: base_weight, obstacle: w }, ..settings.clone() };
        let planner = crate::pipeline::planner::RstpAdapter::load(scene, &paths, opts, s, crate::pipeline::planner::Variant::Rstp)
            .map_err(|e| EvalError::Planner { planner: "rstp".into(), why: e.to_string() })?;
        let (mut failures, mut ct) = (0, Vec::new());
        for start in starts {
            let out = planner.plan(&PlanQuery { start: *start, goal: scene.goal, t0: 0.0, attempt: 0 });
            ct.push(out.planning_time.as_secs_f64());
            let ok = out.failure.is_none() && out.trajectory.as_ref().is_some_and(|t| t.len() >= 2 && plan_min_clearance(scene, &world, t, 1.0) > 0.0);
            failures += usize::from(!ok);
            done += 1;
            progress(done);
        }
        let st = Stats::of(&ct);
        rows.push(Table3Row {
            scene: scene.name.clone(),
            base,
            weight: w,
            n: starts.len(),
            failures,
            f_rate: failures as f64 / starts.len().max(1) as f64,
            ct_mean_s: st.mean,
            ct_std_s: st.var.map(f64::sqrt),
        });
    }
    Ok(rows)
}

/// The paper's Table III values (F.Rate %, mean C.T, std C.T) per scene, base, weight index.
fn paper_table3(scene: &str, base: Base, k: usize) -> Option<(f64, f64, f64)> {
    let t: &[(f64, f64, f64); 4] = match (scene, base) {
        ("CS_1", Base::UncondDynamic) => &[(0.0, 0.643, 0.100), (13.92, 1.039, 1.157), (34.18, 1.800, 3.930), (51.90, 5.630, 30.508)],
        ("CS_1", Base::UncondStatic) => &[(0.0, 0.618, 0.002), (53.16, 1.730, 3.382), (43.04, 2.181, 3.013), (32.91, 5.179, 38.695)],
        ("CS_2", Base::UncondDynamic) => &[(0.0, 0.653, 0.011), (43.04, 1.446, 2.679), (40.51, 3.554, 11.316), (69.62, 13.163, 91.913)],
        ("CS_2", Base::UncondStatic) => &[(0.0, 0.622, 0.019), (68.35, 2.199, 4.812), (64.56, 4.498, 19.689), (53.16, 6.360, 31.140)],
        _ => return None,
    };
    t.get(k).copied()
}

/// Table III as Markdown, ours beside the paper's.
pub fn table3_markdown(rows: &[Table3Row]) -> String {
    let mut out = String::from(
        "| Scene | Base | Cond. weight | N | F.Rate (ours) | C.T mean (s) | C.T std | F.Rate (paper) | C.T mean (paper) | C.T std (paper) |\n|---|---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let k = table3_weights(&r.scene, r.base).iter().position(|&w| w == r.weight).unwrap_or(usize::MAX);
        let p = paper_table3(&r.scene, r.base, k);
        let base = match r.base {
            Base::UncondDynamic => "uncond-dynamic",
            Base::UncondStatic => "uncond-static",
        };
        let f = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "–".into());
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {:.2}% | {} | {} | {} | {} | {} |",
            r.scene,
            base,
            r.weight,
            r.n,
            100.0 * r.f_rate,
            f(r.ct_mean_s),
            f(r.ct_std_s),
            p.map(|p| format!("{:.2}%", p.0)).unwrap_or_else(|| "–".into()),
            p.map(|p| format!("{:.3}", p.1)).unwrap_or_else(|| "–".into()),
            p.map(|p| format!("{:.3}", p.2)).unwrap_or_else(|| "–".into()),
        );
    }
    out
}

/// One row of Table IV.
#[derive(Debug, Clone, Serialize)]
pub struct Table4Row {
    pub scene: String,
    pub start: [f64; 2],
    pub planner: String,
    /// "ok", or why there is no run (a planning failure).
    pub status: String,
    pub ticks: usize,
    pub danger_share: Option<f64>,
    pub max_m: Option<f64>,
    pub min_m: Option<f64>,
    pub mean_m: Option<f64>,
    pub std_m: Option<f64>,
    pub collision: bool,
    pub reached_goal: bool,
}

/// Clearance (m, capped at `cap`) of every executed tick to the static map and the moving boxes
/// at its time.
pub fn run_clearances(scene: &Scene, executed: &Trajectory, cap: f64) -> Result<Vec<f64>, EvalError> {
    let world = scene.static_world().map_err(|e| EvalError::Scene(e.to_string()))?;
    let obstacles = Obstacles::new(&world, &scene.obstacles);
    Ok(executed.points.iter().map(|p| obstacles.clearance(&scene.vehicle, &p.pose(), p.t, cap)).collect())
}

/// Danger share and clearance statistics of a run.
pub fn clearance_row(clear: &[f64]) -> (Option<f64>, Stats) {
    if clear.is_empty() {
        return (None, Stats::of(&[]));
    }
    let danger = clear.iter().filter(|&&c| c < DANGER_M).count() as f64 / clear.len() as f64;
    (Some(danger), Stats::of(clear))
}

/// Table IV for one scene with `planner`: plan from each start, track with pure pursuit with
/// `noise`, clearance statistics along the run.
pub fn table4_rows(scene: &Scene, planner: &dyn Planner, starts: &[[f64; 2]], noise: f64, seed: u64) -> Result<Vec<Table4Row>, EvalError> {
    let mut rows = Vec::new();
    for (k, s) in starts.iter().enumerate() {
        let start = Pose::new(s[0], s[1], 0.0);
        let out = planner.plan(&PlanQuery { start, goal: scene.goal, t0: 0.0, attempt: 0 });
        let mut row = Table4Row {
            scene: scene.name.clone(),
            start: *s,
            planner: planner.name().into(),
            status: "ok".into(),
            ticks: 0,
            danger_share: None,
            max_m: None,
            min_m: None,
            mean_m: None,
            std_m: None,
            collision: false,
            reached_goal: false,
        };
        let traj = match (out.failure, out.trajectory) {
            (None, Some(t)) if t.len() >= 2 => t,
            (f, _) => {
                row.status = f.unwrap_or_else(|| "empty plan".into());
                rows.push(row);
                continue;
            }
        };
        let mut opts = TrackOptions::default();
        opts.sim.noise = NoiseConfig { sigma_xy: noise, sigma_yaw: noise };
        opts.sim.seed = seed.wrapping_add(k as u64);
        let report = run_tracking(scene, &traj, &opts).map_err(|e| EvalError::Scene(e.to_string()))?;
        let clear = run_clearances(scene, &report.executed, 2.0)?;
        let (danger, st) = clearance_row(&clear);
        row.ticks = clear.len();
        row.danger_share = danger;
        row.max_m = st.max;
        row.min_m = st.min;
        row.mean_m = st.mean;
        row.std_m = st.var.map(f64::sqrt);
        row.collision = report.collision.is_some();
        row.reached_goal = report.reached_goal;
        rows.push(row);
    }
    Ok(rows)
}

/// The paper's Table IV values (danger %, max, min, mean, std).
fn paper_table4(scene: &str, k: usize) -> Option<[f64; 5]> {
    let t: [[f64; 5]; 3] = match scene {
        "CS_1" => [[6.60, 0.591, 0.032, 0.283, 0.020], [8.54, 0.559, 0.038, 0.260, 0.020], [3.77, 0.532, 0.054, 0.288, 0.016]],
        "CS_2" => [[4.55, 0.590, 0.051, 0.278, 0.015], [0.00, 0.593, 0.086, 0.304, 0.019], [7.41, 0.550, 0.036, 0.275, 0.018]],
        _ => return None,
    };
    t.get(k).copied()
}

/// Table IV as Markdown, the paper's row beside ours.
pub fn table4_markdown(rows: &[Table4Row]) -> String {
    let mut out = String::from(
        "| Scene | Start | Planner | Danger | Max (m) | Min | Mean | Std | Collision | Goal | paper: Danger / Max / Min / Mean / Std |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
    );
    let mut k_by_scene = std::collections::HashMap::<String, usize>::new();
    for r in rows {
        let k = k_by_scene.entry(r.scene.clone()).or_insert(0);
        let paper = paper_table4(&r.scene, *k)
            .map(|p| format!("{:.2}% / {:.3} / {:.3} / {:.3} / {:.3}", p[0], p[1], p[2], p[3], p[4]))
            .unwrap_or_else(|| "–".into());
        *k += 1;
        let f = |v: Option<f64>| v.map(|x| format!("{x:.3}")).unwrap_or_else(|| "–".into());
        if r.status != "ok" {
            let _ = writeln!(
                out,
                "| {} | [{:.2}, {:.2}] | {} | no plan: {} | – | – | – | – | – | – | {} |",
                r.scene, r.start[0], r.start[1], r.planner, r.status.replace('|', "/"), paper
            );
            continue;
        }
        let _ = writeln!(
            out,
            "| {} | [{:.2}, {:.2}] | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.scene,
            r.start[0],
            r.start[1],
            r.planner,
            r.danger_share.map(|d| format!("{:.2}%", 100.0 * d)).unwrap_or_else(|| "–".into()),
            f(r.max_m),
            f(r.min_m),
            f(r.mean_m),
            f(r.std_m),
            r.collision,
            r.reached_goal,
            paper
        );
    }
    out
}

/// Yaw rate (rad/s) along a trajectory: the heading change between consecutive points over their
/// time step, at the earlier point's time.
pub fn yaw_rates(traj: &Trajectory) -> Vec<(f64, f64)> {
    traj.points
        .windows(2)
        .filter(|w| w[1].t > w[0].t)
        .map(|w| (w[0].t, wrap_angle(w[1].yaw - w[0].yaw) / (w[1].t - w[0].t)))
        .collect()
}

const COLORS: [&str; 8] = ["#0b3dbd", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2", "#17becf"];

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// A small line plot (SVG) of several series, with optional horizontal limit lines.
pub fn line_plot(title: &str, xlabel: &str, ylabel: &str, series: &[(String, Vec<(f64, f64)>)], hlines: &[(f64, &str)]) -> String {
    let (w, h, ml, mr, mt, mb) = (760.0, 420.0, 64.0, 180.0, 36.0, 48.0);
    let pts = series.iter().flat_map(|(_, s)| s.iter().copied());
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for (x, y) in pts.chain(hlines.iter().map(|&(y, _)| (f64::NAN, y))) {
        if x.is_finite() {
            x0 = x0.min(x);
            x1 = x1.max(x);
        }
        if y.is_finite() {
            y0 = y0.min(y);
            y1 = y1.max(y);
        }
    }
    if !(x0.is_finite() && x1 > x0) {
        (x0, x1) = (0.0, 1.0);
    }
    if !(y0.is_finite() && y1 > y0) {
        (y0, y1) = (-1.0, 1.0);
    }
    let pad = 0.05 * (y1 - y0);
    let (y0, y1) = (y0 - pad, y1 + pad);
    let px = |x: f64| ml + (x - x0) / (x1 - x0) * (w - ml - mr);
    let py = |y: f64| mt + (y1 - y) / (y1 - y0) * (h - mt - mb);
    let mut s = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" viewBox=\"0 0 {w} {h}\" font-family=\"sans-serif\" font-size=\"12\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{}\" y=\"22\" font-size=\"15\" text-anchor=\"middle\">{}</text>\n",
        (ml + w - mr) / 2.0,
        esc(title)
    );
    let _ = writeln!(s, "<rect x=\"{ml}\" y=\"{mt}\" width=\"{}\" height=\"{}\" fill=\"none\" stroke=\"#333\"/>", w - ml - mr, h - mt - mb);
    for k in 0..=5 {
        let xv = x0 + (x1 - x0) * k as f64 / 5.0;
        let yv = y0 + (y1 - y0) * k as f64 / 5.0;
        let _ = writeln!(s, "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{:.2}</text>", px(xv), h - mb + 16.0, xv);
        let _ = writeln!(s, "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{:.2}</text>", ml - 6.0, py(yv) + 4.0, yv);
        let _ = writeln!(s, "<line x1=\"{ml}\" x2=\"{}\" y1=\"{:.1}\" y2=\"{:.1}\" stroke=\"#e4e4e4\"/>", w - mr, py(yv), py(yv));
    }
    let _ = writeln!(s, "<text x=\"{}\" y=\"{}\" text-anchor=\"middle\">{}</text>", (ml + w - mr) / 2.0, h - 10.0, esc(xlabel));
    let _ = writeln!(s, "<text x=\"16\" y=\"{}\" text-anchor=\"middle\" transform=\"rotate(-90 16 {})\">{}</text>", (mt + h - mb) / 2.0, (mt + h - mb) / 2.0, esc(ylabel));
    for &(y, label) in hlines {
        let _ = writeln!(s, "<line x1=\"{ml}\" x2=\"{}\" y1=\"{:.1}\" y2=\"{:.1}\" stroke=\"#555\" stroke-dasharray=\"6 4\"/>", w - mr, py(y), py(y));
        let _ = writeln!(s, "<text x=\"{}\" y=\"{:.1}\" fill=\"#555\">{}</text>", w - mr + 4.0, py(y) + 4.0, esc(label));
    }
    for (k, (label, pts)) in series.iter().enumerate() {
        let c = COLORS[k % COLORS.len()];
        let path: Vec<String> = pts.iter().map(|&(x, y)| format!("{:.1},{:.1}", px(x), py(y))).collect();
        let _ = writeln!(s, "<polyline fill=\"none\" stroke=\"{c}\" stroke-width=\"1.8\" points=\"{}\"/>", path.join(" "));
        let ly = mt + 16.0 + 18.0 * k as f64;
        let _ = writeln!(s, "<line x1=\"{}\" x2=\"{}\" y1=\"{ly}\" y2=\"{ly}\" stroke=\"{c}\" stroke-width=\"3\"/>", w - mr + 8.0, w - mr + 28.0);
        let _ = writeln!(s, "<text x=\"{}\" y=\"{}\">{}</text>", w - mr + 32.0, ly + 4.0, esc(label));
    }
    s.push_str("</svg>\n");
    s
}

/// A histogram (SVG) of several samples over shared log-spaced bins (planning times span decades).
pub fn histogram(title: &str, xlabel: &str, samples: &[(String, Vec<f64>)], bins: usize) -> String {
    let all: Vec<f64> = samples.iter().flat_map(|(_, v)| v.iter().copied()).filter(|v| v.is_finite() && *v > 0.0).collect();
    let lo = all.iter().copied().fold(f64::INFINITY, f64::min).log10().floor();
    let hi = all.iter().copied().fold(f64::NEG_INFINITY, f64::max).log10().ceil();
    let (lo, hi) = if lo.is_finite() && hi > lo { (lo, hi) } else { (-3.0, 1.0) };
    let bins = bins.max(1);
    let series: Vec<(String, Vec<(f64, f64)>)> = samples
        .iter()
        .map(|(label, v)| {
            let mut counts = vec![0usize; bins];
            for &x in v.iter().filter(|x| x.is_finite() && **x > 0.0) {
                let f = ((x.log10() - lo) / (hi - lo) * bins as f64).floor() as isize;
                counts[f.clamp(0, bins as isize - 1) as usize] += 1;
            }
            let n = v.len().max(1) as f64;
            let mut pts = Vec::with_capacity(2 * bins);
            for (k, c) in counts.iter().enumerate() {
                let a = lo + (hi - lo) * k as f64 / bins as f64;
                let b = lo + (hi - lo) * (k + 1) as f64 / bins as f64;
                pts.push((a, *c as f64 / n));
                pts.push((b, *c as f64 / n));
            }
            (label.clone(), pts)
        })
        .collect();
    line_plot(title, &format!("log10 {xlabel}"), "share of starts", &series, &[])
}

/// Yaw-rate profiles of RSTP under each composition rule from one start.
pub fn yaw_rate_figure(scene: &Scene, start: &Pose, models: &ModelPaths, settings: &PlanSettings, opts: &LoadOptions) -> Result<String, EvalError> {
    use crate::model::compose::Rule;
    let mut series = Vec::new();
    for (rule, label) in [(Rule::Shared, "shared (RSTP)"), (Rule::PerModel, "per_model (potential-based)"), (Rule::Sum, "sum (naive)")] {
        let s = PlanSettings { rule, no_filter: true, ..settings.clone() };
        let p = crate::pipeline::planner::RstpAdapter::load(scene, models, opts, s, crate::pipeline::planner::Variant::Nsf)
            .map_err(|e| EvalError::Planner { planner: "rstp".into(), why: e.to_string() })?;
        let out = p.plan(&PlanQuery { start: *start, goal: scene.goal, t0: 0.0, attempt: 0 });
        match out.trajectory {
            Some(t) => series.push((label.to_string(), yaw_rates(&t))),
            None => series.push((format!("{label}: no plan"), Vec::new())),
        }
    }
    let lim = scene.vehicle.max_yaw_rate(scene.vehicle.max_speed.min(1.0));
    Ok(line_plot(
        &format!("Yaw rate along planned trajectories, {} from ({:.2}, {:.2}), filter off", scene.name, start.x, start.y),
        "t (s)",
        "yaw rate (rad/s)",
        &series,
        &[(lim, "limit at 1 m/s"), (-lim, "")],
    ))
}

/// Each planner's trajectory from one start over the map.
pub fn trajectories_figure(scene: &Scene, start: &Pose, cfg: &EvalConfig, planners: &[PlannerName]) -> Result<(Picture, Vec<String>), EvalError> {
    let mut pic = Picture::new(scene);
    let mut notes = Vec::new();
    for (k, &name) in planners.iter().enumerate() {
        let c = EvalConfig { planner: name, tracker: Tracker::Mpc, ..cfg.clone() };
        let planner = match build_planner(scene, &c) {
            Ok(p) => p,
            Err(e) => {
                notes.push(format!("{}: not available ({e})", name.label()));
                continue;
            }
        };
        let out = planner.plan(&PlanQuery { start: *start, goal: scene.goal, t0: 0.0, attempt: 0 });
        match out.trajectory {
            Some(t) => {
                let style = TrajStyle::Custom { color: COLORS[k % COLORS.len()].into(), width: 2.2, opacity: 0.9 };
                pic.trajectory(&t, style, Some(name.label()));
                notes.push(format!("{}: {:.2} s planning, {:.2} m", name.label(), out.planning_time.as_secs_f64(), t.path_length()));
            }
            None => notes.push(format!("{}: no plan ({})", name.label(), out.failure.unwrap_or_default())),
        }
    }
    pic.marker(start.x, start.y, "#6a3d9a", "start");
    pic.title(&format!("Planned trajectories from ({:.2}, {:.2}, {:.2}) on {}", start.x, start.y, start.yaw, scene.name));
    Ok((pic, notes))
}

#[cfg(test)]
mod tests {
    use super::*;
    use rstp_proto::TrajPoint;

    #[test]
    fn danger_share_and_clearance_stats() {
        let (d, st) = clearance_row(&[0.05, 0.1, 0.2, 0.07]);
        assert_eq!(d, Some(0.5));
        assert_eq!(st.min, Some(0.05));
        assert_eq!(st.max, Some(0.2));
        assert_eq!(clearance_row(&[]).0, None);
    }

    #[test]
    fn yaw_rate_of_a_circle() {
        // 1 rad/s: yaw grows 0.1 rad every 0.1 s, across the wrap at pi too.
        let pts: Vec<TrajPoint> = (0..40).map(|k| TrajPoint { t: 0.1 * k as f64, x: 0.0, y: 0.0, yaw: wrap_angle(0.1 * k as f64), v: 1.0 }).collect();
        let r = yaw_rates(&Trajectory::new(pts));
        assert_eq!(r.len(), 39);
        assert!(r.iter().all(|&(_, w)| (w - 1.0).abs() < 1e-9));
    }

    #[test]
    fn plots_are_svg() {
        let s = line_plot("t", "x", "y", &[("a".into(), vec![(0.0, 1.0), (1.0, 2.0)])], &[(1.5, "lim")]);
        assert!(s.starts_with("<svg") && s.contains("polyline") && s.trim_end().ends_with("</svg>"));
        let h = histogram("h", "s", &[("a".into(), vec![0.01, 0.1, 1.0])], 6);
        assert!(h.contains("polyline"));
    }

    #[test]
    fn table4_with_hybrid_astar_on_cs1() {
        let scene = Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/cs1.toml")).unwrap();
        let cfg = EvalConfig::new(PlannerName::HybridAStar, Tracker::PurePursuit);
        let planner = build_planner(&scene, &cfg).unwrap();
        let rows = table4_rows(&scene, planner.as_ref(), &TABLE4_STARTS[0].1[..1], 0.01, 0).unwrap();
        assert_eq!(rows.len(), 1);
        let r = &rows[0];
        assert_eq!(r.status, "ok");
        assert!(r.ticks > 10 && r.min_m.unwrap() <= r.mean_m.unwrap() && r.mean_m.unwrap() <= r.max_m.unwrap());
        let md = table4_markdown(&rows);
        assert!(md.contains("6.60%"), "the paper's row is beside ours");
    }
}
