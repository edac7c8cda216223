//! The DDIM sampler of the composed diffusion planner (paper §III-A, §IV-A).
//!
//! Reproduces `scripts/rstp_learn/ddim.py` `ddim_sample` (eta = 0):
//! * step indices `(np.arange(steps) * (T // steps))[::-1]` ([`ddim_timesteps`]; 8 of 100:
//!   [84, 72, 60, 48, 36, 24, 12, 0], the rule of the potential-based diffusion code), alpha_bar_prev
//!   = 1 after the last;
//! * per step, coefficients computed in f64 from the manifest's alpha_bar and cast to f32, tensor
//!   arithmetic in f32: `x0 = c1·x − c2·eps; x0 = clamp(x0, −1, 1); eps' = (x − c3·x0)·c4;
//!   x = c5·x0 + c6·eps'`, then start (index 0) and goal (index L−1) overwritten (also on x_T);
//! * with `anchor` R > 0 (ours; default [`DEFAULT_ANCHOR`] = 32 states; 0 = the paper's sampler),
//!   right after the clamp the x0 prediction's positions are pulled onto the start and then the goal
//!   along linear ramps: `x0[c][j] += (start[c] − x0[c][1])·ws[j]`, `ws[j] = max(0, 1 − max(j−1, 0)/R)`,
//!   then `x0[c][j] += (goal[c] − x0[c][L−2])·wg[j]`, `wg[j] = max(0, 1 − max(L−2−j, 0)/R)`, for
//!   c = x, y (ramps in f64, cast to f32), then x0 is clamped again. Inpainting alone fixes only
//!   the first and last state; a model that has not learnt to leave from the start (ours,
//!   CPU-trained) draws trajectories that begin metres away and join the start with a jump, which
//!   the safety filter rejects. The ramp makes the
//!   remaining steps denoise a trajectory that starts where the car is (quality gate: connected raw
//!   samples 7 % -> 98 % on SS); the safety filter still checks every candidate;
//! * eps from a [`Composition`] (one ONNX Runtime call per model per step).
//!
//! Positions are normalised with the manifest's bounds; obstacle conditions come from a
//! constant-velocity prediction of each obstacle's current state ([`predict_constant_velocity`]).

use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha20Rng;
use rand_distr::{Distribution, StandardNormal};
use rstp_proto::pose::Pose;

use crate::model::compose::{CallStats, ComposeError, Composer, Composition, ModelSet};
use crate::model::energy::{Normalisation, Schedule};

/// A hook on the x0 prediction of each DDIM step: `guide(step, steps, x0)`, x0 [B, 4, L]
/// normalised (`Sampler::sample_guided`, `crate::model::guidance`).
pub type X0Guide<'a> = &'a mut dyn FnMut(usize, usize, &mut [f32]);

/// Errors of the sampler.
#[derive(Debug, thiserror::Error)]
pub enum DdimError {
    #[error("ddim: {0}")]
    Invalid(String),
    #[error(transparent)]
    Compose(#[from] ComposeError),
    /// The deadline ([`Sampler::set_deadline`]) passed before the last step: no candidates.
    #[error("ddim: the deadline passed after {steps_done} of {steps} steps")]
    Deadline { steps_done: usize, steps: usize },
}

/// Descending DDIM step indices, evenly spaced from 0: `(np.arange(steps) * (T // steps))[::-1]`
/// ("leading" spacing, the potential-based diffusion code's rule; 8 of 100: [84, 72, …, 0]).
/// Starting at t = T − 1 instead (linspace spacing) puts the first step where the cosine schedule's
/// alpha-bar is 2.4e-7, which amplifies any eps error 2000-fold and throws samples to the clip bounds.
pub fn ddim_timesteps(t: usize, steps: usize) -> Result<Vec<i64>, DdimError> {
    if steps < 1 || steps > t {
        return Err(DdimError::Invalid(format!(
            "steps must be in 1..={t}, got {steps}"
        )));
    }
    let stride = (t / steps) as i64;
    Ok((0..steps as i64).rev().map(|i| i * stride).collect())
}

/// One DDIM step: index t, next index (-1 after the last) and c1..c6 as f32.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DdimStep {
    pub t: i64,
    pub t_prev: i64,
    pub c: [f32; 6],
}

/// The steps for `steps` DDIM steps over the schedule (eta = 0). With the manifest's own step count,
/// the indices must equal the manifest's.
pub fn ddim_steps(schedule: &Schedule, steps: usize) -> Result<Vec<DdimStep>, DdimError> {
    let ts = ddim_timesteps(schedule.t, steps)?;
    if steps == schedule.ddim.steps && ts != schedule.ddim.timesteps {
        return Err(DdimError::Invalid(format!(
            "DDIM timesteps {ts:?} differ from the manifest's {:?}",
            schedule.ddim.timesteps
        )));
    }
    let ab = &schedule.alpha_bar;
    Ok(ts
        .iter()
        .enumerate()
        .map(|(k, &t)| {
            let t_prev = ts.get(k + 1).copied().unwrap_or(-1);
            let a = ab[t as usize];
            let ap = if t_prev >= 0 {
                ab[t_prev as usize]
            } else {
                1.0
            };
            let c = [
                (1.0 / a).sqrt(),
                (1.0 / a - 1.0).sqrt(),
                a.sqrt(),
                1.0 / (1.0 - a).sqrt(),
                ap.sqrt(),
                (1.0 - ap).max(0.0).sqrt(),
            ];
            DdimStep {
                t,
                t_prev,
                c: c.map(|v| v as f32),
            }
        })
        .collect())
}

/// Sampler settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DdimConfig {
    /// DDIM steps (default 8).
    pub steps: usize,
    /// Candidates per request when the noise is drawn from a seed (default 8).
    pub candidates: usize,
    /// Clip x0 to [-1, 1] (default true).
    pub clip: bool,
    /// Length (states) of the x0 anchoring ramps (see the module docs); 0 = off, the paper's
    /// sampler. Default [`DEFAULT_ANCHOR`].
    pub anchor: f64,
}

/// Default x0 anchoring ramp (states), as `rstp_learn.ddim.DEFAULT_ANCHOR`.
pub const DEFAULT_ANCHOR: f64 = 32.0;

impl Default for DdimConfig {
    fn default() -> Self {
        Self {
            steps: 8,
            candidates: 8,
            clip: true,
            anchor: DEFAULT_ANCHOR,
        }
    }
}

/// The anchoring ramps `(ws, wg)` of length `l` for a ramp of `r` states (r > 0).
pub fn anchor_weights(l: usize, r: f64) -> (Vec<f32>, Vec<f32>) {
    let ws = (0..l)
        .map(|j| (1.0 - (j as f64 - 1.0).max(0.0) / r).max(0.0) as f32)
        .collect();
    let wg = (0..l)
        .map(|j| (1.0 - ((l as f64 - 2.0) - j as f64).max(0.0) / r).max(0.0) as f32)
        .collect();
    (ws, wg)
}

/// Pulls the positions (channels 0, 1) of every candidate of x0 [B·4·L] onto `start`, then onto
/// `goal`, along the ramps of [`anchor_weights`].
pub fn anchor_x0(x0: &mut [f32], l: usize, start: &[f32; 4], goal: &[f32; 4], ws: &[f32], wg: &[f32]) {
    for cand in x0.chunks_exact_mut(4 * l) {
        for c in 0..2 {
            let row = &mut cand[c * l..(c + 1) * l];
            let off = start[c] - row[1];
            for (v, w) in row.iter_mut().zip(ws) {
                *v += off * *w;
            }
            let off = goal[c] - row[l - 2];
            for (v, w) in row.iter_mut().zip(wg) {
                *v += off * *w;
            }
        }
    }
}

/// The initial noise x_T.
#[derive(Debug, Clone, Copy)]
pub enum Noise<'a> {
    /// Drawn with [`standard_normal`] (`candidates` x 4 x L).
    Seed(u64),
    /// Given, [B·4·L] in the normalised space (B = its length / (4 L)).
    Given(&'a [f32]),
}

/// A warm start of the sampler (SDEdit, Meng et al. 2022): trajectories `x0` [B·4·L] (normalised,
/// as many values as the noise) noised to the level of DDIM step `step` (0 = the first, the
/// noisiest) with the call's noise, `x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise`,
/// and denoised from that step on by the composed models. The later the step, the closer the
/// samples stay to `x0`; the model's part is the shape and the time law.
#[derive(Debug, Clone, Copy)]
pub struct Warm<'a> {
    pub x0: &'a [f32],
    pub step: usize,
}

/// `n` standard-normal f32 from ChaCha20 seeded with `seed`.
pub fn standard_normal(seed: u64, n: usize) -> Vec<f32> {
    let mut rng = ChaCha20Rng::seed_from_u64(seed);
    (0..n).map(|_| StandardNormal.sample(&mut rng)).collect()
}

/// A moving obstacle's current state (world frame, metres, m/s, time stamp in s).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ObstacleState {
    pub x: f64,
    pub y: f64,
    pub vx: f64,
    pub vy: f64,
    /// Time of the observation.
    pub stamp: f64,
}

/// Constant-velocity centre trajectory at t_j = t0 + j·dt, j = 0..horizon: (xs, ys) in metres,
/// `p_j = p + v (t_j − stamp)`.
pub fn predict_constant_velocity(
    obs: &ObstacleState,
    t0: f64,
    dt: f64,
    horizon: usize,
) -> (Vec<f64>, Vec<f64>) {
    (0..horizon)
        .map(|j| {
            let tj = t0 + j as f64 * dt;
            (
                obs.x + obs.vx * (tj - obs.stamp),
                obs.y + obs.vy * (tj - obs.stamp),
            )
        })
        .unzip()
}

/// A centre trajectory (metres) as a normalised condition [2·L] (rows x, y), f64 math then f32.
pub fn obstacle_condition(xs: &[f64], ys: &[f64], norm: &Normalisation) -> Vec<f32> {
    let (mut cx, mut cy) = (Vec::with_capacity(xs.len()), Vec::with_capacity(ys.len()));
    for (&x, &y) in xs.iter().zip(ys) {
        let (a, b) = norm.normalise(x, y);
        cx.push(a as f32);
        cy.push(b as f32);
    }
    cx.extend(cy);
    cx
}

/// Timings of one sampling call.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Timings {
    /// Time inside ONNX Runtime, ms.
    pub inference_ms: f64,
    /// The whole call, ms.
    pub total_ms: f64,
    pub steps: usize,
    pub onnx_calls: usize,
    /// Model rows evaluated over all steps.
    pub rows: usize,
}

/// The output of one sampling call.
#[derive(Debug, Clone)]
pub struct Candidates {
    /// [B·4·L], normalised (x_n, y_n, cos, sin rows per candidate).
    pub tau_n: Vec<f32>,
    /// B pose sequences of L poses in metres, yaw = atan2(sin, cos).
    pub poses: Vec<Vec<Pose>>,
    /// With `trace`: x after inpainting x_T, then after every step ([B·4·L] each).
    pub trace: Option<Vec<Vec<f32>>>,
    pub timings: Timings,
}

/// DDIM with inpainting over a composition of models.
#[derive(Debug)]
pub struct Sampler {
    models: ModelSet,
    composer: Composer,
    config: DdimConfig,
    steps: Vec<DdimStep>,
    horizon: usize,
    norm: Normalisation,
    dt: f64,
    /// The anchoring ramps `(ws, wg)` of `config.anchor` (None when it is 0).
    ramps: Option<(Vec<f32>, Vec<f32>)>,
    x: Vec<f32>,
    x0: Vec<f32>,
    eps: Vec<f32>,
    time: Vec<i64>,
    /// Checked before every step ([`Sampler::set_deadline`]).
    deadline: Option<Instant>,
    /// Measured cost of one model row in one step (ms, a moving average over the calls that
    /// finished; [`Sampler::estimate_ms`]).
    row_ms: Option<f64>,
}

impl Sampler {
    /// The models must agree on horizon, normalisation and schedule.
    pub fn new(models: ModelSet, config: DdimConfig) -> Result<Self, DdimError> {
        let (horizon, norm, _) = models.common()?;
        let first = models
            .iter()
            .next()
            .map(|(_, m)| m)
            .ok_or_else(|| DdimError::Invalid("no models".into()))?;
        let steps = ddim_steps(first.schedule(), config.steps)?;
        let dt = first.dt();
        if config.candidates == 0 {
            return Err(DdimError::Invalid("candidates must be >= 1".into()));
        }
        if !(config.anchor.is_finite() && config.anchor >= 0.0) {
            return Err(DdimError::Invalid(format!(
                "the anchor ramp must be >= 0 states (0 = off), got {}",
                config.anchor
            )));
        }
        Ok(Self {
            models,
            composer: Composer::new(),
            config,
            steps,
            horizon,
            norm,
            dt,
            ramps: (config.anchor > 0.0).then(|| anchor_weights(horizon, config.anchor)),
            x: vec![],
            x0: vec![],
            eps: vec![],
            time: vec![],
            deadline: None,
            row_ms: None,
        })
    }

    /// Every later sampling call stops before a step that would start after `deadline`, with
    /// [`DdimError::Deadline`] (the planning budget's hard edge: at most one step past it);
    /// `None`: no deadline (the default).
    pub fn set_deadline(&mut self, deadline: Option<Instant>) {
        self.deadline = deadline;
    }

    /// What a batch of `candidates` composed of the base and `terms` obstacle terms will take to
    /// sample (ms), from the cost per model row and step measured on this machine so far (None
    /// before the first finished call). Model calls cost about in proportion to their rows here
    /// (19 ms for 8 rows, 50 ms for 24 on two cores: the estimate errs on the safe side).
    /// `first`: the DDIM step the batch begins at (0 from the noise; a warm start's step,
    /// [`Warm::step`], runs the steps from there).
    pub fn estimate_ms(&self, candidates: usize, terms: usize, first: usize) -> Option<f64> {
        let steps = self.steps.len().saturating_sub(first);
        self.row_ms.map(|r| r * (steps * candidates * (1 + terms)) as f64)
    }

    pub fn models(&self) -> &ModelSet {
        &self.models
    }
    pub fn models_mut(&mut self) -> &mut ModelSet {
        &mut self.models
    }
    pub fn config(&self) -> &DdimConfig {
        &self.config
    }
    pub fn steps(&self) -> &[DdimStep] {
        &self.steps
    }
    pub fn horizon(&self) -> usize {
        self.horizon
    }
    pub fn normalisation(&self) -> &Normalisation {
        &self.norm
    }
    /// The models' time step (s).
    pub fn dt(&self) -> f64 {
        self.dt
    }

    /// The normalised condition of an obstacle state, predicted at constant velocity from `t0`.
    pub fn condition(&self, obs: &ObstacleState, t0: f64) -> Vec<f32> {
        let (xs, ys) = predict_constant_velocity(obs, t0, self.dt, self.horizon);
        obstacle_condition(&xs, &ys, &self.norm)
    }

    /// Samples candidates from `start` to `goal` (metres, radians).
    pub fn sample(
        &mut self,
        comp: &Composition,
        start: &Pose,
        goal: &Pose,
        noise: Noise<'_>,
        trace: bool,
    ) -> Result<Candidates, DdimError> {
        self.sample_guided(comp, start, goal, noise, trace, None)
    }

    /// [`Sampler::sample`] with `guide(step, steps, x0)` called on the x0 prediction ([B, 4, L],
    /// normalised) of every step, after the clamp and the anchoring and before the DDIM update
    /// (`crate::model::guidance`); None is `sample`.
    pub fn sample_guided(
        &mut self,
        comp: &Composition,
        start: &Pose,
        goal: &Pose,
        noise: Noise<'_>,
        trace: bool,
        guide: Option<X0Guide<'_>>,
    ) -> Result<Candidates, DdimError> {
        let (s, g) = self.states(start, goal);
        self.sample_normalised(comp, s, g, noise, trace, guide)
    }

    /// `start` and `goal` as normalised states.
    fn states(&self, start: &Pose, goal: &Pose) -> ([f32; 4], [f32; 4]) {
        (self.norm.state(start.x, start.y, start.yaw), self.norm.state(goal.x, goal.y, goal.yaw))
    }

    /// [`Sampler::sample_guided`] with start / goal given as normalised states [x_n, y_n, cos, sin].
    pub fn sample_normalised(
        &mut self,
        comp: &Composition,
        start: [f32; 4],
        goal: [f32; 4],
        noise: Noise<'_>,
        trace: bool,
        guide: Option<X0Guide<'_>>,
    ) -> Result<Candidates, DdimError> {
        self.sample_from(comp, start, goal, noise, trace, guide, None)
    }

    /// [`Sampler::sample_guided`] warm-started from trajectories `warm` ([`Warm`]: SDEdit): the
    /// sampler noises them to the level of step `warm.step` and runs the steps from there.
    pub fn sample_warm(
        &mut self,
        comp: &Composition,
        start: &Pose,
        goal: &Pose,
        noise: Noise<'_>,
        guide: Option<X0Guide<'_>>,
        warm: Warm<'_>,
    ) -> Result<Candidates, DdimError> {
        let (s, g) = self.states(start, goal);
        self.sample_from(comp, s, g, noise, false, guide, Some(warm))
    }

    #[allow(clippy::too_many_arguments)]
    fn sample_from(
        &mut self,
        comp: &Composition,
        start: [f32; 4],
        goal: [f32; 4],
        noise: Noise<'_>,
        trace: bool,
        mut guide: Option<X0Guide<'_>>,
        warm: Option<Warm<'_>>,
    ) -> Result<Candidates, DdimError> {
        let t_all = Instant::now();
        let l = self.horizon;
        let row = 4 * l;
        match noise {
            Noise::Seed(seed) => self.x = standard_normal(seed, self.config.candidates * row),
            Noise::Given(v) => {
                if v.is_empty() || v.len() % row != 0 {
                    return Err(DdimError::Invalid(format!(
                        "noise has {} values, not a multiple of 4 x {l}",
                        v.len()
                    )));
                }
                self.x.clear();
                self.x.extend_from_slice(v);
            }
        }
        let b = self.x.len() / row;
        if start.iter().chain(goal.iter()).any(|v| !v.is_finite()) {
            return Err(DdimError::Invalid("start and goal must be finite".into()));
        }
        let first = match warm {
            None => 0,
            Some(w) => {
                if w.x0.len() != self.x.len() || w.x0.iter().any(|v| !v.is_finite()) {
                    return Err(DdimError::Invalid(format!(
                        "a warm start needs {} finite values (the noise's), got {}",
                        self.x.len(),
                        w.x0.len()
                    )));
                }
                let Some(st) = self.steps.get(w.step) else {
                    return Err(DdimError::Invalid(format!("a warm start at step {} of {}", w.step, self.steps.len())));
                };
                // x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) eps, c3 = sqrt(alpha_bar_t).
                let a = st.c[2];
                let s = (1.0 - a * a).max(0.0).sqrt();
                for (x, x0) in self.x.iter_mut().zip(w.x0) {
                    *x = a * x0 + s * *x;
                }
                w.step
            }
        };
        comp.validate(&self.models, b)?;
        self.eps.resize(b * row, 0.0);
        self.time.resize(b, 0);
        inpaint(&mut self.x, l, &start, &goal);
        let mut tr = trace.then(|| vec![self.x.clone()]);
        let mut stats = CallStats::default();
        let n_steps = self.steps.len();
        for (i, st) in self.steps.iter().enumerate().skip(first) {
            if self.deadline.is_some_and(|d| Instant::now() >= d) {
                return Err(DdimError::Deadline { steps_done: i, steps: n_steps });
            }
            self.time.fill(st.t);
            let s =
                self.composer
                    .eps(&mut self.models, comp, &self.x, &self.time, &mut self.eps)?;
            stats.onnx_calls += s.onnx_calls;
            stats.rows += s.rows;
            stats.inference += s.inference;
            let [c1, c2, c3, c4, c5, c6] = st.c;
            self.x0.clear();
            self.x0.extend(self.x.iter().zip(&self.eps).map(|(x, e)| {
                let x0 = c1 * *x - c2 * *e;
                if self.config.clip {
                    x0.clamp(-1.0, 1.0)
                } else {
                    x0
                }
            }));
            if let Some((ws, wg)) = &self.ramps {
                anchor_x0(&mut self.x0, l, &start, &goal, ws, wg);
                if self.config.clip {
                    self.x0.iter_mut().for_each(|v| *v = v.clamp(-1.0, 1.0));
                }
            }
            if let Some(g) = guide.as_mut() {
                g(i, n_steps, &mut self.x0);
            }
            for (x, x0) in self.x.iter_mut().zip(&self.x0) {
                let e2 = (*x - c3 * *x0) * c4;
                *x = c5 * *x0 + c6 * e2;
            }
            inpaint(&mut self.x, l, &start, &goal);
            if let Some(tr) = tr.as_mut() {
                tr.push(self.x.clone());
            }
        }
        let poses = self.x.chunks_exact(row).map(|r| row_poses(r, l, &self.norm)).collect();
        if stats.rows > 0 {
            let r = ms(t_all.elapsed()) / stats.rows as f64;
            self.row_ms = Some(self.row_ms.map_or(r, |m| 0.7 * m + 0.3 * r));
        }
        let timings = Timings {
            inference_ms: ms(stats.inference),
            total_ms: ms(t_all.elapsed()),
            steps: self.steps.len() - first,
            onnx_calls: stats.onnx_calls,
            rows: stats.rows,
        };
        tracing::debug!(
            candidates = b,
            terms = comp.terms.len(),
            inference_ms = timings.inference_ms,
            total_ms = timings.total_ms,
            "ddim sample"
        );
        Ok(Candidates {
            tau_n: self.x.clone(),
            poses,
            trace: tr,
            timings,
        })
    }
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

/// One candidate's normalised states [4·L] (rows x_n, y_n, cos, sin) of `poses` (L of them): the
/// inverse of [`row_poses`].
pub fn poses_row(poses: &[Pose], norm: &Normalisation) -> Vec<f32> {
    let l = poses.len();
    let mut row = vec![0f32; 4 * l];
    for (j, p) in poses.iter().enumerate() {
        for (c, v) in norm.state(p.x, p.y, p.yaw).into_iter().enumerate() {
            row[c * l + j] = v;
        }
    }
    row
}

/// The poses (metres, radians) of one candidate's normalised states `row` [4·L] (rows x_n, y_n,
/// cos, sin).
pub fn row_poses(row: &[f32], l: usize, norm: &Normalisation) -> Vec<Pose> {
    (0..l)
        .map(|j| {
            let (x, y) = norm.denormalise(f64::from(row[j]), f64::from(row[l + j]));
            Pose::new(x, y, f64::from(row[3 * l + j]).atan2(f64::from(row[2 * l + j])))
        })
        .collect()
}

/// x[:, :, 0] = start, x[:, :, L-1] = goal for every candidate of x [B·4·L].
pub fn inpaint(x: &mut [f32], l: usize, start: &[f32; 4], goal: &[f32; 4]) {
    for cand in x.chunks_exact_mut(4 * l) {
        for c in 0..4 {
            cand[c * l] = start[c];
            cand[c * l + l - 1] = goal[c];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::compose::{ModelId, Rule, Term};
    use crate::model::energy::tests::{dym_path, fixtures, stm_path};
    use crate::model::energy::{EnergyModel, LoadOptions};
    use serde_json::Value;

    fn sampler() -> (Sampler, ModelId, ModelId) {
        sampler_for(&stm_path(), &dym_path())
    }

    fn sampler_for(stm: &std::path::Path, dym: &std::path::Path) -> (Sampler, ModelId, ModelId) {
        sampler_with(stm, dym, DdimConfig::default())
    }

    fn sampler_with(stm: &std::path::Path, dym: &std::path::Path, config: DdimConfig) -> (Sampler, ModelId, ModelId) {
        let mut set = ModelSet::new();
        let stm = set.add(EnergyModel::load(stm, &LoadOptions::default()).unwrap());
        let dym = set.add(EnergyModel::load(dym, &LoadOptions::default()).unwrap());
        (Sampler::new(set, config).unwrap(), stm, dym)
    }

    #[test]
    fn anchoring_puts_the_second_and_last_but_one_positions_on_start_and_goal() {
        let l = 128;
        let (ws, wg) = anchor_weights(l, 32.0);
        assert_eq!((ws[0], ws[1], ws[33], ws[l - 1]), (1.0, 1.0, 0.0, 0.0));
        assert_eq!((wg[l - 1], wg[l - 2], wg[l - 34], wg[0]), (1.0, 1.0, 0.0, 0.0));
        assert!((ws[17] - 0.5).abs() < 1e-7 && (wg[l - 18] - 0.5).abs() < 1e-7);
        let mut x0: Vec<f32> = (0..2 * 4 * l).map(|i| ((i * 37 % 101) as f32 / 50.0) - 1.0).collect();
        let before = x0.clone();
        let (start, goal) = ([0.1, -0.2, 0.6, 0.8], [0.5, 0.4, 1.0, 0.0]);
        anchor_x0(&mut x0, l, &start, &goal, &ws, &wg);
        for k in 0..2 {
            let c = &x0[k * 4 * l..(k + 1) * 4 * l];
            let b = &before[k * 4 * l..(k + 1) * 4 * l];
            for ch in 0..2 {
                assert!((c[ch * l + 1] - start[ch]).abs() < 1e-6);
                assert!((c[ch * l + l - 2] - goal[ch]).abs() < 1e-6);
                assert_eq!(c[ch * l + 64], b[ch * l + 64], "the middle is left alone");
            }
            assert_eq!(&c[2 * l..], &b[2 * l..], "cos / sin are left alone");
        }
        let bad = DdimConfig { anchor: f64::NAN, ..DdimConfig::default() };
        let mut set = ModelSet::new();
        set.add(EnergyModel::load(stm_path(), &LoadOptions::default()).unwrap());
        assert!(Sampler::new(set, bad).is_err());
    }

    /// The checked-in models (models/stm, models/dym).
    fn checked_in() -> (std::path::PathBuf, std::path::PathBuf) {
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
        (root.join("stm/stm.manifest.json"), root.join("dym/dym.manifest.json"))
    }

    #[test]
    fn ddim_timesteps_match_numpy() {
        assert_eq!(
            ddim_timesteps(100, 8).unwrap(),
            vec![84, 72, 60, 48, 36, 24, 12, 0]
        );
        assert_eq!(ddim_timesteps(100, 1).unwrap(), vec![0]);
        assert_eq!(ddim_timesteps(100, 2).unwrap(), vec![50, 0]);
        // 100 // 3 = 33
        assert_eq!(ddim_timesteps(100, 3).unwrap(), vec![66, 33, 0]);
        assert_eq!(
            ddim_timesteps(100, 100).unwrap(),
            (0..100).rev().collect::<Vec<i64>>()
        );
        assert!(ddim_timesteps(100, 0).is_err() && ddim_timesteps(100, 101).is_err());
    }

    #[test]
    fn ddim_coefficients_match_the_manifest() {
        let (s, _, _) = sampler();
        let m = s.models().iter().next().unwrap().1;
        for (st, c) in s.steps().iter().zip(&m.schedule().ddim.coefficients) {
            assert_eq!((st.t, st.t_prev), (c.t, c.t_prev));
            let want = [c.c1, c.c2, c.c3, c.c4, c.c5, c.c6].map(|v| v as f32);
            assert_eq!(st.c, want);
        }
        assert_eq!(s.steps().len(), 8);
        assert_eq!(s.steps()[7].c[4], 1.0);
    }

    #[test]
    fn ddim_constant_velocity_prediction() {
        let obs = ObstacleState {
            x: 1.0,
            y: 2.0,
            vx: 0.5,
            vy: -0.25,
            stamp: 9.8,
        };
        let (xs, ys) = predict_constant_velocity(&obs, 10.0, 0.1, 128);
        assert_eq!(xs.len(), 128);
        assert!((xs[0] - 1.1).abs() < 1e-12 && (ys[0] - 1.95).abs() < 1e-12);
        assert!((xs[127] - (1.0 + 0.5 * (10.0 + 12.7 - 9.8))).abs() < 1e-9);
        let (s, _, _) = sampler();
        let c = s.condition(&obs, 10.0);
        let n = s.normalisation();
        assert_eq!(c.len(), 256);
        assert_eq!(c[0], n.normalise(xs[0], ys[0]).0 as f32);
        assert_eq!(c[128 + 127], n.normalise(xs[127], ys[127]).1 as f32);
    }

    #[test]
    fn a_warm_start_stays_near_its_route_the_later_it_begins_and_checks_its_input() {
        let (stm_file, dym_file) = checked_in();
        let (mut s, stm, _) = sampler_for(&stm_file, &dym_file);
        let start = Pose::new(0.5, 1.0, 0.3);
        let goal = Pose::new(3.5, 4.0, -2.0);
        let comp = Composition::base(stm);
        let (l, b) = (128, 8);
        // A route the models never drew: a dog-leg through (3.5, 1.0), heading along each leg.
        let corner = Pose::new(3.5, 1.0, 0.0);
        let route: Vec<Pose> = (0..l)
            .map(|j| {
                let u = j as f64 / (l - 1) as f64;
                if u < 0.5 {
                    let v = 2.0 * u;
                    Pose::new(start.x + v * (corner.x - start.x), start.y, 0.0)
                } else {
                    let v = 2.0 * u - 1.0;
                    Pose::new(corner.x, corner.y + v * (goal.y - corner.y), std::f64::consts::FRAC_PI_2)
                }
            })
            .collect();
        let row = poses_row(&route, s.normalisation());
        let back = row_poses(&row, l, s.normalisation());
        assert!(back.iter().zip(&route).all(|(a, b)| a.distance(b) < 1e-5), "poses_row inverts row_poses");
        let x0 = row.repeat(b);
        // Mean distance (m) of the samples' middle states from the route's.
        let off = |c: &Candidates| -> f64 {
            let (mut sum, mut n) = (0.0, 0);
            for poses in &c.poses {
                for j in 8..l - 8 {
                    sum += poses[j].distance(&route[j]);
                    n += 1;
                }
            }
            sum / n as f64
        };
        let cold = off(&s.sample(&comp, &start, &goal, Noise::Seed(5), false).unwrap());
        let warm: Vec<f64> = [2, 5, 7]
            .iter()
            .map(|&step| {
                let c = s.sample_warm(&comp, &start, &goal, Noise::Seed(5), None, Warm { x0: &x0, step }).unwrap();
                assert_eq!(c.timings.steps, 8 - step);
                assert!(c.poses.iter().all(|p| p[0].distance(&start) < 1e-4 && p[l - 1].distance(&goal) < 1e-4), "inpainted");
                off(&c)
            })
            .collect();
        assert!(warm[0] < cold && warm[1] < warm[0] && warm[2] < warm[1], "cold {cold:.3} m, warm {warm:?}");
        assert!(warm[2] < 0.25 && cold > 1.0, "from the last step the samples keep to the route: cold {cold:.3} m, warm {warm:?}");
        // Bad input: a route of the wrong size, a step past the last, a NaN.
        assert!(s.sample_warm(&comp, &start, &goal, Noise::Seed(5), None, Warm { x0: &row, step: 5 }).is_err());
        assert!(s.sample_warm(&comp, &start, &goal, Noise::Seed(5), None, Warm { x0: &x0, step: 8 }).is_err());
        let mut nan = x0.clone();
        nan[3] = f32::NAN;
        assert!(s.sample_warm(&comp, &start, &goal, Noise::Seed(5), None, Warm { x0: &nan, step: 5 }).is_err());
    }

    #[test]
    fn a_guide_sees_every_step_and_moving_x0_moves_the_sample() {
        let (mut s, stm, _) = sampler();
        let start = Pose::new(0.5, 1.0, 0.3);
        let goal = Pose::new(3.5, 4.0, -2.0);
        let comp = Composition::base(stm);
        let plain = s.sample(&comp, &start, &goal, Noise::Seed(3), false).unwrap();
        // A guide that changes nothing: the paper's sampler bit for bit, called once per step.
        let mut seen = Vec::new();
        let mut watch = |i: usize, n: usize, x0: &mut [f32]| seen.push((i, n, x0.len()));
        let same = s.sample_guided(&comp, &start, &goal, Noise::Seed(3), false, Some(&mut watch)).unwrap();
        assert_eq!(same.tau_n, plain.tau_n);
        assert_eq!(seen, (0..8).map(|i| (i, 8, 8 * 4 * 128)).collect::<Vec<_>>());
        // Shifting x0's x row at the last step shifts the sample by as much (x = x0 there), and
        // the inpainted ends stay exact.
        let l = 128;
        let mut shift = |i: usize, n: usize, x0: &mut [f32]| {
            if i + 1 == n {
                x0.chunks_exact_mut(4 * l).for_each(|c| c[..l].iter_mut().for_each(|v| *v += 0.01));
            }
        };
        let moved = s.sample_guided(&comp, &start, &goal, Noise::Seed(3), false, Some(&mut shift)).unwrap();
        for k in 0..8 {
            let (a, b) = (&plain.tau_n[k * 4 * l..], &moved.tau_n[k * 4 * l..]);
            assert_eq!((a[0], a[l - 1]), (b[0], b[l - 1]));
            assert!((b[64] - a[64] - 0.01).abs() < 1e-5, "{} vs {}", b[64], a[64]);
            assert_eq!(a[2 * l + 64], b[2 * l + 64], "headings untouched");
        }
    }

    #[test]
    fn ddim_inpainting_is_exact_and_same_noise_gives_same_output() {
        let (mut s, stm, dym) = sampler();
        let start = Pose::new(0.5, 1.0, 0.3);
        let goal = Pose::new(3.5, 4.0, -2.0);
        let obs = ObstacleState {
            x: 2.0,
            y: 2.5,
            vx: -0.3,
            vy: 0.1,
            stamp: 0.0,
        };
        let comp = Composition::base(stm).with_term(dym, s.condition(&obs, 0.0), 1.0);
        let a = s
            .sample(&comp, &start, &goal, Noise::Seed(7), true)
            .unwrap();
        let b = s
            .sample(&comp, &start, &goal, Noise::Seed(7), false)
            .unwrap();
        assert_eq!(a.tau_n, b.tau_n);
        let c = s
            .sample(&comp, &start, &goal, Noise::Seed(8), false)
            .unwrap();
        assert_ne!(a.tau_n, c.tau_n);
        let noise = standard_normal(7, 8 * 4 * 128);
        let d = s
            .sample(&comp, &start, &goal, Noise::Given(&noise), false)
            .unwrap();
        assert_eq!(a.tau_n, d.tau_n);
        let sn = s.normalisation().state(start.x, start.y, start.yaw);
        let gn = s.normalisation().state(goal.x, goal.y, goal.yaw);
        let l = 128;
        assert_eq!(a.poses.len(), 8);
        for (k, poses) in a.poses.iter().enumerate() {
            let r = &a.tau_n[k * 4 * l..(k + 1) * 4 * l];
            for ch in 0..4 {
                assert_eq!(r[ch * l], sn[ch]);
                assert_eq!(r[ch * l + l - 1], gn[ch]);
            }
            assert_eq!(poses.len(), l);
            assert!((poses[0].x - start.x).abs() < 1e-5 && (poses[0].y - start.y).abs() < 1e-5);
            assert!(poses[0].yaw_error(&start) < 1e-6 && poses[l - 1].yaw_error(&goal) < 1e-6);
            assert!(
                (poses[l - 1].x - goal.x).abs() < 1e-5 && (poses[l - 1].y - goal.y).abs() < 1e-5
            );
        }
        let tr = a.trace.unwrap();
        assert_eq!(tr.len(), 9);
        assert_eq!(tr[8], a.tau_n);
        assert!(tr[0][0] == sn[0] && tr[0][1] == noise[1]);
        assert_eq!(a.timings.onnx_calls, 16);
        assert_eq!(a.timings.rows, 8 * (8 + 8));
        assert!(a.timings.inference_ms > 0.0 && a.timings.total_ms >= a.timings.inference_ms);
    }

    #[test]
    fn ddim_zero_weight_terms_give_the_base_sample_exactly() {
        let (mut s, stm, dym) = sampler();
        let start = Pose::new(0.0, 0.0, 0.0);
        let goal = Pose::new(4.0, 5.0, 1.5);
        let obs = ObstacleState {
            x: 2.0,
            y: 2.5,
            vx: 0.3,
            vy: 0.0,
            stamp: 0.0,
        };
        let cond = s.condition(&obs, 0.0);
        let a = s
            .sample(
                &Composition::base(stm),
                &start,
                &goal,
                Noise::Seed(3),
                false,
            )
            .unwrap();
        let comp = Composition::base(stm)
            .with_term(dym, cond.clone(), 0.0)
            .with_term(dym, cond, 0.0);
        let b = s
            .sample(&comp, &start, &goal, Noise::Seed(3), false)
            .unwrap();
        assert_eq!(a.tau_n, b.tau_n);
    }

    // ---- equivalence with the Python reference sampler ------------------------------------------

    fn f32s(v: &Value) -> Vec<f32> {
        fn walk(v: &Value, out: &mut Vec<f32>) {
            match v {
                Value::Array(a) => a.iter().for_each(|x| walk(x, out)),
                Value::Number(n) => out.push(n.as_f64().unwrap() as f32),
                _ => panic!("not a number: {v}"),
            }
        }
        let mut out = vec![];
        walk(v, &mut out);
        out
    }

    /// Builds the Rust composition of a reference case: base, term model(s), rule, obstacles from
    /// constant-velocity states.
    fn case_composition(s: &Sampler, stm: ModelId, dym: ModelId, case: &Value) -> Composition {
        let id = |name: &str| if name == "stm" { stm } else { dym };
        let rule: Rule = case["rule"].as_str().unwrap().parse().unwrap();
        let base = case["base"].as_str().map(id);
        let t0 = case["t0"].as_f64().unwrap_or(0.0);
        let terms = case["obstacles"]
            .as_array()
            .map(|a| a.as_slice())
            .unwrap_or(&[])
            .iter()
            .zip(
                case["weights"]
                    .as_array()
                    .map(|a| a.as_slice())
                    .unwrap_or(&[]),
            )
            .map(|(o, w)| {
                let obs: ObstacleState = serde_json::from_value(o.clone()).unwrap();
                Term {
                    model: dym,
                    cond: s.condition(&obs, t0),
                    weight: w.as_f64().unwrap() as f32,
                }
            })
            .collect();
        Composition {
            rule,
            base,
            base_weight: case["base_weight"].as_f64().unwrap_or(1.0) as f32,
            terms,
        }
    }

    fn max_abs(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    }

    /// Tolerance in normalised units against the stored fixtures, which another CPU's ONNX Runtime
    /// kernels may not reproduce bit for bit (eps differences of ~1e-6 times c2 ~ 2000 at the first
    /// step). Measured on the machine that wrote them: 0 (bit-identical), see the fixtures' README.
    const TOL: f32 = 1e-3;
    /// The live test runs the same ONNX Runtime library, single-threaded, on the same machine: the
    /// trajectories are bit-identical (measured 0); allow only float noise.
    const TOL_LIVE: f32 = 1e-5;

    fn check_case(
        s: &mut Sampler,
        stm: ModelId,
        dym: ModelId,
        case: &Value,
        result: &Value,
        tol: f32,
    ) -> f32 {
        let comp = case_composition(s, stm, dym, case);
        let pose = |v: &Value| {
            let a: Vec<f64> = v
                .as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap())
                .collect();
            Pose::new(a[0], a[1], a[2])
        };
        let noise = f32s(&result["x_T"]);
        let out = s
            .sample(
                &comp,
                &pose(&case["start"]),
                &pose(&case["goal"]),
                Noise::Given(&noise),
                true,
            )
            .unwrap();
        let want = f32s(&result["tau_n"]);
        let err = max_abs(&out.tau_n, &want);
        if let (Some(tr), Some(wtr)) = (out.trace.as_ref(), result.get("trace_n")) {
            let wtr = f32s(wtr);
            let n = out.tau_n.len();
            let per_step: Vec<f32> = tr
                .iter()
                .enumerate()
                .map(|(k, x)| max_abs(x, &wtr[k * n..(k + 1) * n]))
                .collect();
            eprintln!(
                "case {}: max |rust - python| per step (normalised) {per_step:?}",
                case["name"]
            );
        }
        // metres and yaw
        let tau = f32s(&result["tau"]);
        let yaw = f32s(&result["yaw"]);
        let l = s.horizon();
        let mut em = 0.0f64;
        let mut ey = 0.0f64;
        for (k, p) in out.poses.iter().enumerate() {
            for (j, q) in p.iter().enumerate() {
                em = em
                    .max((q.x - tau[k * 4 * l + j] as f64).abs())
                    .max((q.y - tau[k * 4 * l + l + j] as f64).abs());
                // yaw error relative to what a cos/sin error of tol allows at this point's |(cos, sin)|
                let r = &out.tau_n[k * 4 * l..(k + 1) * 4 * l];
                let norm = (r[2 * l + j] as f64).hypot(r[3 * l + j] as f64).max(1e-6);
                let allowed = 2.0 * tol as f64 / norm + 1e-5;
                ey = ey.max(
                    rstp_proto::pose::wrap_angle(q.yaw - yaw[k * l + j] as f64).abs() / allowed,
                );
            }
        }
        eprintln!(
            "case {}: tau_n max abs error {err:e}, metres {em:e}, yaw error / allowed {ey:e}",
            case["name"]
        );
        assert!(err <= tol, "case {}: {err} > {tol}", case["name"]);
        assert!(
            em <= 4.0 * tol as f64 + 1e-6 && ey <= 1.0,
            "case {}: metres {em}, yaw {ey}",
            case["name"]
        );
        err
    }

    #[test]
    fn ddim_equivalence_with_python_reference_fixtures() {
        let path = fixtures().join("reference/reference.json");
        let refs: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        // The fixtures were written by the paper's sampler (no x0 anchoring); the live tests below
        // compare the default (anchored) samplers.
        let paper = DdimConfig { anchor: 0.0, ..DdimConfig::default() };
        let (mut s, stm, dym) = sampler_with(&stm_path(), &dym_path(), paper);
        let cases = refs["cases"].as_array().unwrap();
        assert!(cases.len() >= 2);
        let mut names = vec![];
        for case in cases {
            check_case(&mut s, stm, dym, &case["problem"], &case["result"], TOL);
            names.push(case["problem"]["name"].as_str().unwrap().to_string());
        }
        assert!(names.iter().any(|n| n == "stm"));
        assert!(names.iter().any(|n| n.starts_with("stm+dym")));
    }

    #[test]
    fn ddim_equivalence_with_python_live() {
        live_equivalence((&stm_path(), &dym_path()), (&stm_path(), &dym_path()), TOL_LIVE);
    }

    /// The same on the trained models the server ships (models/): same noise in, same trajectories
    /// out, StM alone and StM + DyM.
    #[test]
    fn ddim_equivalence_with_python_live_on_the_checked_in_models() {
        let (stm, dym) = checked_in();
        assert!(
            stm.is_file() && dym.is_file(),
            "{} / {} missing: the trained bundles are part of the repository (models/README.md)",
            stm.display(),
            dym.display()
        );
        live_equivalence((&stm, &dym), (&stm, &dym), TOL_LIVE);
    }

    /// The sampler's yardstick (since 2026-12-14, commit 228a709): the Rust sampler on the
    /// checked-in ONNX bundles against the Python reference sampler in eager PyTorch (autograd
    /// energy gradient) on the training checkpoints they were exported from
    /// (models/training/NAME/step_N.pt, N = the manifest's training steps). Float differences of
    /// ONNX Runtime vs PyTorch kernels (about 2e-6 per eps call at export) pass through 8 DDIM
    /// steps: tolerance 1e-3 in the normalised space (about 3 mm).
    #[test]
    fn ddim_matches_eager_pytorch_on_the_checked_in_models() {
        let (stm, dym) = checked_in();
        let checkpoint = |manifest: &std::path::Path| {
            let m: Value = serde_json::from_str(&std::fs::read_to_string(manifest).unwrap()).unwrap();
            let name = m["name"].as_str().unwrap().to_string();
            let steps = m["training"]["steps"].as_u64().unwrap();
            let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join(format!("../models/training/{name}/step_{steps:07}.pt"));
            assert!(p.is_file(), "{}: the checkpoint {} was exported from is not checked in", manifest.display(), p.display());
            p
        };
        let (ck_stm, ck_dym) = (checkpoint(&stm), checkpoint(&dym));
        live_equivalence((&stm, &dym), (&ck_stm, &ck_dym), TOL);
    }

    /// Runs the Python reference sampler on `python` = (base, term) models and the Rust sampler on
    /// `rust` = (StM, DyM) bundles with the same noise, and compares (StM alone, StM + 2 DyM terms,
    /// DyM as its own base with the per-model rule).
    fn live_equivalence(
        rust: (&std::path::Path, &std::path::Path),
        python: (&std::path::Path, &std::path::Path),
        tol: f32,
    ) {
        let (stm_manifest, dym_manifest) = rust;
        let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
        let py = root.join(".venv/bin/python");
        if !py.exists() {
            eprintln!(
                "skipped: {} does not exist (run scripts/install-deps.sh)",
                py.display()
            );
            return;
        }
        let (mut s, stm, dym) = sampler_for(stm_manifest, dym_manifest);
        let dir = tempfile::tempdir().unwrap();
        let l = s.horizon();
        let noise = standard_normal(2024, 4 * 4 * l);
        let x_t: Vec<Vec<Vec<f32>>> = noise
            .chunks(4 * l)
            .map(|c| c.chunks(l).map(|r| r.to_vec()).collect())
            .collect();
        let obs = [
            ObstacleState {
                x: 2.0,
                y: 2.0,
                vx: 0.4,
                vy: 0.1,
                stamp: 0.0,
            },
            ObstacleState {
                x: 1.0,
                y: 4.0,
                vx: 0.0,
                vy: -0.5,
                stamp: -0.3,
            },
        ];
        let start = [0.2, -0.5, 0.4];
        let goal = [4.0, 5.0, 2.5];
        let mut checked = 0;
        for (name, rule, base, n_obs) in [
            ("stm", "shared", "stm", 0usize),
            ("stm+dym live", "shared", "stm", 2),
            ("dym per_model live", "per_model", "dym", 1),
        ] {
            let obstacles: Vec<Vec<Vec<f64>>> = obs[..n_obs]
                .iter()
                .map(|o| {
                    let (xs, ys) = predict_constant_velocity(o, 0.0, s.dt(), l);
                    vec![xs, ys]
                })
                .collect();
            let weights: Vec<f64> = (0..n_obs).map(|i| 1.0 + 0.5 * i as f64).collect();
            let mut problem = serde_json::json!({"x_T": x_t, "start": start, "goal": goal});
            if n_obs > 0 {
                problem["obstacles"] = serde_json::json!(obstacles);
                problem["weights"] = serde_json::json!(weights);
            }
            let input = dir.path().join("problem.json");
            let output = dir.path().join("result.json");
            std::fs::write(&input, problem.to_string()).unwrap();
            let manifest = |n: &str| if n == "stm" { python.0 } else { python.1 };
            let mut cmd = std::process::Command::new(&py);
            cmd.current_dir(&root)
                .args(["-m", "rstp_learn.sample", "--input"])
                .arg(&input)
                .arg("--out")
                .arg(&output)
                .arg("--base")
                .arg(manifest(base))
                .args(["--rule", rule, "--trace"]);
            if n_obs > 0 {
                cmd.arg("--term-model").arg(python.1);
            }
            let st = cmd.output().unwrap();
            if !st.status.success() {
                let err = String::from_utf8_lossy(&st.stderr);
                if err.contains("No module named") {
                    eprintln!("skipped: the venv lacks the Python dependencies: {err}");
                    return;
                }
                panic!("sample.py failed: {err}");
            }
            let result: Value =
                serde_json::from_str(&std::fs::read_to_string(&output).unwrap()).unwrap();
            let case = serde_json::json!({
                "name": name, "rule": rule, "base": base, "t0": 0.0, "start": start, "goal": goal,
                "obstacles": obs[..n_obs], "weights": weights,
            });
            check_case(&mut s, stm, dym, &case, &result, tol);
            checked += 1;
        }
        assert_eq!(checked, 3);
    }

    #[test]
    fn a_passed_deadline_stops_sampling_before_the_next_step() {
        let (mut s, stm, _) = sampler();
        let comp = Composition::base(stm);
        let (a, b) = (Pose::new(0.0, 0.0, 0.0), Pose::new(1.0, 0.0, 0.0));
        s.set_deadline(Some(Instant::now()));
        let e = s.sample(&comp, &a, &b, Noise::Seed(0), false).unwrap_err();
        assert!(matches!(e, DdimError::Deadline { steps_done: 0, steps } if steps == s.steps().len()), "{e}");
        // A deadline far ahead changes nothing, and None clears it.
        s.set_deadline(Some(Instant::now() + Duration::from_secs(3600)));
        let far = s.sample(&comp, &a, &b, Noise::Seed(0), false).unwrap();
        s.set_deadline(None);
        let free = s.sample(&comp, &a, &b, Noise::Seed(0), false).unwrap();
        assert_eq!(far.tau_n, free.tau_n);
    }
}
