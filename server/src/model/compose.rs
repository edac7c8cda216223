//! Diffusion composition (paper eq. (compose)), as data set per request.
//!
//! A [`Composition`] is a base (unconditional) term and any number of conditional terms, each a
//! model, a normalised condition (an obstacle's centre trajectory, [2, L]) and a weight nu_i. The
//! rules are those of `scripts/rstp_learn/compose.py` `composed_eps` (f32, in this order):
//! * [`Rule::Shared`] (the paper, default): `eps = eps_u + Σ ν_i (eps_i(O_i) − eps_u)`, with one
//!   shared unconditional prediction `eps_u` of the base model with mask 0 (StM, or a conditional
//!   model masked);
//! * [`Rule::PerModel`] (the potential-based diffusion code): `eps = eps_u + Σ ν_i (eps_i(O_i) − eps_i(mask 0))`;
//! * [`Rule::Sum`] (naive): `eps = ν_base eps_u + Σ ν_i eps_i(O_i)`.
//!
//! Every evaluation that uses one model is concatenated into ONE ONNX Runtime call per step, in the
//! Python code's row order: the base (cond 0, mask 0), then the terms (cond O_i, mask 1), then for
//! `PerModel` the terms' unconditional rows (cond 0, mask 0); each request is the whole batch of B
//! candidates. So StM base + N obstacles with DyM is one StM call of B rows and one DyM call of B·N
//! rows; DyM as its own base is one call of B·(N+1) rows.

use std::time::{Duration, Instant};

use crate::model::energy::{EnergyError, EnergyModel, Normalisation};

/// Errors of composing eps.
#[derive(Debug, thiserror::Error)]
pub enum ComposeError {
    #[error("composition: {0}")]
    Invalid(String),
    #[error(transparent)]
    Model(#[from] EnergyError),
}

/// How the terms are combined.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Rule {
    /// eps = eps_u + Σ ν_i (eps_i(O_i) − eps_u)  (the paper's eq. (compose)).
    #[default]
    Shared,
    /// eps = eps_u + Σ ν_i (eps_i(O_i) − eps_i(mask 0))  (the potential-based diffusion code).
    #[value(alias = "per_model")]
    PerModel,
    /// eps = ν_base eps_u + Σ ν_i eps_i(O_i).
    Sum,
}

impl From<rstp_proto::wire::CompositionRule> for Rule {
    fn from(r: rstp_proto::wire::CompositionRule) -> Self {
        use rstp_proto::wire::CompositionRule as W;
        match r {
            W::Shared => Rule::Shared,
            W::PerModel => Rule::PerModel,
            W::Sum => Rule::Sum,
        }
    }
}

impl std::str::FromStr for Rule {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "shared" => Ok(Rule::Shared),
            "per_model" | "per-model" => Ok(Rule::PerModel),
            "sum" => Ok(Rule::Sum),
            _ => Err(format!("rule must be shared, per_model or sum, got {s:?}")),
        }
    }
}

/// Index of a model in a [`ModelSet`]; terms with the same id share one ONNX Runtime call.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ModelId(pub usize);

/// The loaded models a composition can refer to.
#[derive(Debug, Default)]
pub struct ModelSet {
    models: Vec<EnergyModel>,
}

impl ModelSet {
    pub fn new() -> Self {
        Self::default()
    }
    /// Adds a model; the same bundle added twice is two models (two calls).
    pub fn add(&mut self, model: EnergyModel) -> ModelId {
        self.models.push(model);
        ModelId(self.models.len() - 1)
    }
    pub fn get(&self, id: ModelId) -> Option<&EnergyModel> {
        self.models.get(id.0)
    }
    pub fn get_mut(&mut self, id: ModelId) -> Option<&mut EnergyModel> {
        self.models.get_mut(id.0)
    }
    /// The first model of that manifest name.
    pub fn find(&self, name: &str) -> Option<ModelId> {
        self.models
            .iter()
            .position(|m| m.name() == name)
            .map(ModelId)
    }
    pub fn len(&self) -> usize {
        self.models.len()
    }
    pub fn is_empty(&self) -> bool {
        self.models.is_empty()
    }
    pub fn iter(&self) -> impl Iterator<Item = (ModelId, &EnergyModel)> {
        self.models.iter().enumerate().map(|(i, m)| (ModelId(i), m))
    }

    /// All models must share horizon, normalisation and schedule (T, alpha_bar); returns them.
    pub fn common(&self) -> Result<(usize, Normalisation, Vec<f64>), ComposeError> {
        let first = self
            .models
            .first()
            .ok_or_else(|| ComposeError::Invalid("no models".into()))?;
        for m in &self.models[1..] {
            if m.horizon() != first.horizon()
                || m.normalisation() != first.normalisation()
                || m.schedule().t != first.schedule().t
                || m.schedule().alpha_bar != first.schedule().alpha_bar
            {
                return Err(ComposeError::Invalid(format!(
                    "{}: horizon / normalisation / schedule differ from {}",
                    m.manifest_path().display(),
                    first.manifest_path().display()
                )));
            }
        }
        Ok((
            first.horizon(),
            *first.normalisation(),
            first.schedule().alpha_bar.clone(),
        ))
    }
}

/// One conditional term: model i with its condition O_i (normalised) and weight nu_i.
#[derive(Debug, Clone, PartialEq)]
pub struct Term {
    pub model: ModelId,
    /// [2·L] (rows x, y; the same for every candidate) or [B·2·L] (one per candidate).
    pub cond: Vec<f32>,
    pub weight: f32,
}

/// The composition of one request.
#[derive(Debug, Clone, PartialEq)]
pub struct Composition {
    pub rule: Rule,
    /// The unconditional term (evaluated with mask 0); needed except for `Sum`.
    pub base: Option<ModelId>,
    /// ν_base, used by `Sum` only.
    pub base_weight: f32,
    pub terms: Vec<Term>,
}

impl Composition {
    /// The base model alone.
    pub fn base(model: ModelId) -> Self {
        Self {
            rule: Rule::Shared,
            base: Some(model),
            base_weight: 1.0,
            terms: Vec::new(),
        }
    }
    pub fn with_rule(mut self, rule: Rule) -> Self {
        self.rule = rule;
        self
    }
    pub fn with_term(mut self, model: ModelId, cond: Vec<f32>, weight: f32) -> Self {
        self.terms.push(Term {
            model,
            cond,
            weight,
        });
        self
    }

    /// Checks the composition against the models for a batch of `batch` candidates.
    pub fn validate(&self, models: &ModelSet, batch: usize) -> Result<(), ComposeError> {
        let bad = |s: String| Err(ComposeError::Invalid(s));
        if self.base.is_none() && self.rule != Rule::Sum {
            return bad(format!(
                "rule {:?} needs a base (unconditional) model",
                self.rule
            ));
        }
        if self.base.is_none() && self.terms.is_empty() {
            return bad("neither a base nor a term".into());
        }
        let mut horizon = None;
        if let Some(b) = self.base {
            let m = models.get(b).ok_or_else(|| {
                ComposeError::Invalid(format!("base model {} does not exist", b.0))
            })?;
            horizon = Some(m.horizon());
        }
        for (i, t) in self.terms.iter().enumerate() {
            let m = models.get(t.model).ok_or_else(|| {
                ComposeError::Invalid(format!("term {i}: model {} does not exist", t.model.0))
            })?;
            if !m.is_conditional() {
                return bad(format!(
                    "term {i}: {} is not an obstacle-conditioned model",
                    m.name()
                ));
            }
            let l = *horizon.get_or_insert(m.horizon());
            if m.horizon() != l {
                return bad(format!(
                    "term {i}: horizon {} differs from {l}",
                    m.horizon()
                ));
            }
            if t.cond.len() != 2 * l && t.cond.len() != batch * 2 * l {
                return bad(format!(
                    "term {i}: condition has {} values, expected {} ([2, {l}]) or {} ([{batch}, 2, {l}])",
                    t.cond.len(),
                    2 * l,
                    batch * 2 * l
                ));
            }
            if !t.weight.is_finite() || t.cond.iter().any(|v| !v.is_finite()) {
                return bad(format!("term {i}: weight and condition must be finite"));
            }
        }
        if !self.base_weight.is_finite() {
            return bad("base weight must be finite".into());
        }
        Ok(())
    }
}

/// What one composed eps evaluation cost.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CallStats {
    /// ONNX Runtime calls (one per distinct model).
    pub onnx_calls: usize,
    /// Rows evaluated over all calls.
    pub rows: usize,
    /// Time inside ONNX Runtime.
    pub inference: Duration,
}

#[derive(Debug, Clone, Copy)]
enum CondSrc {
    Zero,
    Term(usize),
}

#[derive(Debug, Clone, Copy)]
struct Request {
    model: ModelId,
    cond: CondSrc,
    mask: f32,
    group: usize,
    slot: usize,
}

#[derive(Debug, Default)]
struct Group {
    model: Option<ModelId>,
    n: usize,
    x: Vec<f32>,
    time: Vec<i64>,
    cond: Vec<f32>,
    mask: Vec<f32>,
    out: Vec<f32>,
}

/// Evaluates compositions, reusing its batch buffers across calls.
#[derive(Debug, Default)]
pub struct Composer {
    groups: Vec<Group>,
    requests: Vec<Request>,
}

impl Composer {
    pub fn new() -> Self {
        Self::default()
    }

    /// The composed eps at `x` [B·4·L], `time` [B] into `out` [B·4·L].
    pub fn eps(
        &mut self,
        models: &mut ModelSet,
        comp: &Composition,
        x: &[f32],
        time: &[i64],
        out: &mut [f32],
    ) -> Result<CallStats, ComposeError> {
        let b = time.len();
        comp.validate(models, b)?;
        let l = comp
            .base
            .or_else(|| comp.terms.first().map(|t| t.model))
            .and_then(|id| models.get(id))
            .map(|m| m.horizon())
            .ok_or_else(|| ComposeError::Invalid("no model".into()))?;
        let row = 4 * l;
        if b == 0 || x.len() != b * row || out.len() != b * row {
            return Err(ComposeError::Invalid(format!(
                "x has {} and out {} values; {} expected for {b} candidates",
                x.len(),
                out.len(),
                b * row
            )));
        }
        // requests in the Python order
        self.requests.clear();
        if let Some(base) = comp.base {
            self.requests.push(Request {
                model: base,
                cond: CondSrc::Zero,
                mask: 0.0,
                group: 0,
                slot: 0,
            });
        }
        for (i, t) in comp.terms.iter().enumerate() {
            self.requests.push(Request {
                model: t.model,
                cond: CondSrc::Term(i),
                mask: 1.0,
                group: 0,
                slot: 0,
            });
        }
        if comp.rule == Rule::PerModel {
            for t in &comp.terms {
                self.requests.push(Request {
                    model: t.model,
                    cond: CondSrc::Zero,
                    mask: 0.0,
                    group: 0,
                    slot: 0,
                });
            }
        }
        // groups in order of first appearance
        let mut n_groups = 0;
        for k in 0..self.requests.len() {
            let model = self.requests[k].model;
            let g = match self.groups[..n_groups]
                .iter()
                .position(|g| g.model == Some(model))
            {
                Some(g) => g,
                None => {
                    if self.groups.len() == n_groups {
                        self.groups.push(Group::default());
                    }
                    let g = &mut self.groups[n_groups];
                    g.model = Some(model);
                    g.n = 0;
                    n_groups += 1;
                    n_groups - 1
                }
            };
            self.requests[k].group = g;
            self.requests[k].slot = self.groups[g].n;
            self.groups[g].n += 1;
        }
        // fill the batches and run one call per group
        let mut stats = CallStats::default();
        for g in 0..n_groups {
            let grp = &mut self.groups[g];
            let rows = grp.n * b;
            grp.x.resize(rows * row, 0.0);
            grp.time.resize(rows, 0);
            grp.cond.resize(rows * 2 * l, 0.0);
            grp.mask.resize(rows, 0.0);
            grp.out.resize(rows * row, 0.0);
            for req in self.requests.iter().filter(|r| r.group == g) {
                let s = req.slot;
                grp.x[s * b * row..(s + 1) * b * row].copy_from_slice(x);
                grp.time[s * b..(s + 1) * b].copy_from_slice(time);
                grp.mask[s * b..(s + 1) * b].fill(req.mask);
                let dst = &mut grp.cond[s * b * 2 * l..(s + 1) * b * 2 * l];
                match req.cond {
                    CondSrc::Zero => dst.fill(0.0),
                    CondSrc::Term(i) => {
                        let c = &comp.terms[i].cond;
                        if c.len() == 2 * l {
                            for chunk in dst.chunks_exact_mut(2 * l) {
                                chunk.copy_from_slice(c);
                            }
                        } else {
                            dst.copy_from_slice(c);
                        }
                    }
                }
            }
            let id = grp
                .model
                .ok_or_else(|| ComposeError::Invalid("internal: group without model".into()))?;
            let model = models
                .get_mut(id)
                .ok_or_else(|| ComposeError::Invalid(format!("model {} does not exist", id.0)))?;
            let t0 = Instant::now();
            model.eps(&grp.x, &grp.time, &grp.cond, &grp.mask, &mut grp.out)?;
            stats.inference += t0.elapsed();
            stats.onnx_calls += 1;
            stats.rows += rows;
        }
        // combine, f32, in the Python order
        let n = b * row;
        let groups = &self.groups;
        let res = |k: usize| -> &[f32] {
            let r = &self.requests[k];
            &groups[r.group].out[r.slot * n..(r.slot + 1) * n]
        };
        let nb = usize::from(comp.base.is_some());
        let nt = comp.terms.len();
        match comp.rule {
            Rule::Sum => {
                out.fill(0.0);
                if comp.base.is_some() {
                    let bw = comp.base_weight;
                    for (o, e) in out.iter_mut().zip(res(0)) {
                        *o += bw * *e;
                    }
                }
                for (i, t) in comp.terms.iter().enumerate() {
                    let w = t.weight;
                    for (o, e) in out.iter_mut().zip(res(nb + i)) {
                        *o += w * *e;
                    }
                }
            }
            Rule::Shared => {
                let u = res(0);
                out.copy_from_slice(u);
                for (i, t) in comp.terms.iter().enumerate() {
                    let w = t.weight;
                    for ((o, e), u) in out.iter_mut().zip(res(nb + i)).zip(u) {
                        *o += w * (*e - *u);
                    }
                }
            }
            Rule::PerModel => {
                out.copy_from_slice(res(0));
                for (i, t) in comp.terms.iter().enumerate() {
                    let w = t.weight;
                    for ((o, e), u) in out.iter_mut().zip(res(nb + i)).zip(res(nb + nt + i)) {
                        *o += w * (*e - *u);
                    }
                }
            }
        }
        Ok(stats)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::energy::tests::{dym_path, stm_path};
    use crate::model::energy::LoadOptions;

    fn models() -> (ModelSet, ModelId, ModelId, usize) {
        let mut set = ModelSet::new();
        let stm = set.add(EnergyModel::load(stm_path(), &LoadOptions::default()).unwrap());
        let dym = set.add(EnergyModel::load(dym_path(), &LoadOptions::default()).unwrap());
        let l = set.get(stm).unwrap().horizon();
        (set, stm, dym, l)
    }

    fn inputs(b: usize, l: usize) -> (Vec<f32>, Vec<i64>, Vec<f32>, Vec<f32>) {
        let x: Vec<f32> = (0..b * 4 * l)
            .map(|i| (((i * 7919) % 1000) as f32 / 500.0) - 1.0)
            .collect();
        let time = vec![57i64; b];
        let c1: Vec<f32> = (0..2 * l)
            .map(|j| 0.5 * ((j as f32) * 0.05).sin())
            .collect();
        let c2: Vec<f32> = (0..2 * l).map(|j| -0.3 + 0.002 * j as f32).collect();
        (x, time, c1, c2)
    }

    fn model_eps(
        set: &mut ModelSet,
        id: ModelId,
        x: &[f32],
        time: &[i64],
        cond: &[f32],
        mask: f32,
    ) -> Vec<f32> {
        let b = time.len();
        let l = set.get(id).unwrap().horizon();
        let c: Vec<f32> = (0..b).flat_map(|_| cond.iter().copied()).collect();
        let mut out = vec![0.0; b * 4 * l];
        set.get_mut(id)
            .unwrap()
            .eps(x, time, &c, &vec![mask; b], &mut out)
            .unwrap();
        out
    }

    #[test]
    fn compose_zero_weights_reduce_to_the_base_exactly() {
        let (mut set, stm, dym, l) = models();
        let b = 4;
        let (x, time, c1, c2) = inputs(b, l);
        let mut composer = Composer::new();
        let mut base = vec![0.0; b * 4 * l];
        composer
            .eps(&mut set, &Composition::base(stm), &x, &time, &mut base)
            .unwrap();
        let direct = model_eps(&mut set, stm, &x, &time, &vec![0.0; 2 * l], 0.0);
        assert_eq!(base, direct);
        for rule in [Rule::Shared, Rule::PerModel] {
            let comp = Composition::base(stm)
                .with_rule(rule)
                .with_term(dym, c1.clone(), 0.0)
                .with_term(dym, c2.clone(), 0.0);
            let mut out = vec![0.0; b * 4 * l];
            let st = composer.eps(&mut set, &comp, &x, &time, &mut out).unwrap();
            assert_eq!(out, base, "{rule:?}");
            assert_eq!(st.onnx_calls, 2);
            assert_eq!(
                st.rows,
                b + if rule == Rule::PerModel { 4 * b } else { 2 * b }
            );
        }
        // Sum: nu_base 1 and term weights 0
        let comp = Composition::base(stm)
            .with_rule(Rule::Sum)
            .with_term(dym, c1.clone(), 0.0);
        let mut out = vec![0.0; b * 4 * l];
        composer.eps(&mut set, &comp, &x, &time, &mut out).unwrap();
        assert_eq!(out, base);
        // and a non-zero weight changes it
        let comp = Composition::base(stm).with_term(dym, c1, 1.0);
        composer.eps(&mut set, &comp, &x, &time, &mut out).unwrap();
        assert_ne!(out, base);
    }

    #[test]
    fn compose_rules_match_their_formulas() {
        let (mut set, stm, dym, l) = models();
        let b = 2;
        let (x, time, c1, c2) = inputs(b, l);
        let (w1, w2) = (0.7f32, 1.3f32);
        let u = model_eps(&mut set, stm, &x, &time, &vec![0.0; 2 * l], 0.0);
        let e1 = model_eps(&mut set, dym, &x, &time, &c1, 1.0);
        let e2 = model_eps(&mut set, dym, &x, &time, &c2, 1.0);
        let d0 = model_eps(&mut set, dym, &x, &time, &vec![0.0; 2 * l], 0.0);
        let mut composer = Composer::new();
        let mut out = vec![0.0; b * 4 * l];
        let close = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .map(|(x, y)| (x - y).abs())
                .fold(0.0f32, f32::max)
        };
        for rule in [Rule::Shared, Rule::PerModel, Rule::Sum] {
            let mut comp = Composition::base(stm)
                .with_rule(rule)
                .with_term(dym, c1.clone(), w1)
                .with_term(dym, c2.clone(), w2);
            comp.base_weight = 0.5;
            let st = composer.eps(&mut set, &comp, &x, &time, &mut out).unwrap();
            assert_eq!(st.onnx_calls, 2, "one StM call and one DyM call");
            let want: Vec<f32> = (0..out.len())
                .map(|i| match rule {
                    Rule::Shared => u[i] + w1 * (e1[i] - u[i]) + w2 * (e2[i] - u[i]),
                    Rule::PerModel => u[i] + w1 * (e1[i] - d0[i]) + w2 * (e2[i] - d0[i]),
                    Rule::Sum => 0.5 * u[i] + w1 * e1[i] + w2 * e2[i],
                })
                .collect();
            // batching B rows vs 2B/4B rows may change the last bits inside ONNX Runtime
            assert!(
                close(&out, &want) < 1e-4,
                "{rule:?}: {}",
                close(&out, &want)
            );
        }
        // DyM as its own base: one call of B * 3 rows
        let comp = Composition::base(dym)
            .with_term(dym, c1.clone(), 1.0)
            .with_term(dym, c2.clone(), 1.0);
        let st = composer.eps(&mut set, &comp, &x, &time, &mut out).unwrap();
        assert_eq!((st.onnx_calls, st.rows), (1, 3 * b));
        // a per-candidate condition equals the broadcast one
        let percand: Vec<f32> = (0..b).flat_map(|_| c1.iter().copied()).collect();
        let mut a = vec![0.0; b * 4 * l];
        let mut c = vec![0.0; b * 4 * l];
        composer
            .eps(
                &mut set,
                &Composition::base(stm).with_term(dym, c1.clone(), 1.0),
                &x,
                &time,
                &mut a,
            )
            .unwrap();
        composer
            .eps(
                &mut set,
                &Composition::base(stm).with_term(dym, percand, 1.0),
                &x,
                &time,
                &mut c,
            )
            .unwrap();
        assert_eq!(a, c);
    }

    #[test]
    fn compose_refuses_invalid_compositions() {
        let (mut set, stm, dym, l) = models();
        let b = 2;
        let (x, time, c1, _) = inputs(b, l);
        let mut composer = Composer::new();
        let mut out = vec![0.0; b * 4 * l];
        let mut run = |comp: &Composition| {
            composer
                .eps(&mut set, comp, &x, &time, &mut out)
                .map(|_| ())
                .unwrap_err()
                .to_string()
        };
        let e = run(&Composition {
            rule: Rule::Shared,
            base: None,
            base_weight: 1.0,
            terms: vec![Term {
                model: dym,
                cond: c1.clone(),
                weight: 1.0,
            }],
        });
        assert!(e.contains("needs a base"), "{e}");
        let e = run(&Composition::base(stm).with_term(stm, c1.clone(), 1.0));
        assert!(e.contains("not an obstacle-conditioned"), "{e}");
        let e = run(&Composition::base(stm).with_term(dym, c1[..10].to_vec(), 1.0));
        assert!(e.contains("condition has 10 values"), "{e}");
        let e = run(&Composition::base(ModelId(7)));
        assert!(e.contains("does not exist"), "{e}");
        // Sum without a base is allowed
        let comp = Composition {
            rule: Rule::Sum,
            base: None,
            base_weight: 1.0,
            terms: vec![Term {
                model: dym,
                cond: c1,
                weight: 1.0,
            }],
        };
        assert!(composer.eps(&mut set, &comp, &x, &time, &mut out).is_ok());
    }
}
