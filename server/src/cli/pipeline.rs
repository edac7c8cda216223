//! The pipeline's switches, one set shared by `plan`, `eval`, `serve` and `demo` (`#[command(flatten)]`).
//!
//! One convention for every stage: `--STAGE on|off`, and a stage's number, where it has one, under
//! a flag of its own (`--smoothing-passes`, `--repair-rounds`, ...). Every stage is on by default
//! but the slip reduction; switching every stage off but the filter gives the paper's pipeline
//! (docs/pipeline.md).

use crate::model::compose::Rule;
use crate::model::ddim::{DdimConfig, DEFAULT_ANCHOR};
use crate::model::guidance::{self, GuidanceSettings};
use crate::pipeline::plan::{PlanSettings, Weights, DEFAULT_WEIGHTS};
use crate::pipeline::{compensate, escape, kinematic_fit, repair, retime, route, safety_filter, settle, smoothing, splice, wait};

/// A stage's switch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Switch {
    On,
    Off,
}

impl Switch {
    pub fn on(self) -> bool {
        self == Switch::On
    }
}

/// The slip-reduction rounds per DDIM step measured in `guidance`'s module docs.
pub const SLIP_ROUNDS: usize = 4;

fn batches_in_range(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(n) if (1..=64).contains(&n) => Ok(n),
        _ => Err(format!("{s:?} is not a number of batches in 1 ..= 64")),
    }
}

/// A clearance in metres: a finite number in 0 ..= 1.
fn metres(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() && (0.0..=1.0).contains(&v) => Ok(v),
        Ok(v) => Err(format!("a clearance must be a number of metres in 0 ..= 1, got {v}")),
        Err(e) => Err(format!("not a number of metres: {e}")),
    }
}

/// The planning pipeline's flags (see the module docs and `--help`).
#[derive(Debug, Clone, clap::Args)]
pub struct PipelineArgs {
    /// The safety filter (off: RSTP-NSF, the first candidate as sampled and refined).
    #[arg(long, value_enum, default_value_t = Switch::On, help_heading = "Pipeline")]
    pub filter: Switch,
    /// Composition rule: shared (the paper's eq. compose), per-model or sum.
    #[arg(long, value_enum, default_value_t = Rule::Shared, help_heading = "Pipeline")]
    pub rule: Rule,
    /// W_BASE,W_OBS composition weights (the base weight enters the sum rule only).
    #[arg(long, default_value = DEFAULT_WEIGHTS, allow_hyphen_values = true, help_heading = "Pipeline")]
    pub weights: Weights,
    /// The obstacle-conditioned (DyM) terms of the composition, one per box (off: the base model
    /// alone samples; the boxes enter through the guidance, the later stages and the filter).
    #[arg(long, value_enum, default_value_t = Switch::On, help_heading = "Pipeline")]
    pub dym: Switch,
    /// At most N DyM terms: those of the N boxes nearest the straight way from the start to the
    /// goal (default: one per box, the paper's composition).
    #[arg(long, value_parser = clap::value_parser!(u16).range(0..=64), help_heading = "Pipeline")]
    pub dym_terms: Option<u16>,
    /// Candidates per batch.
    #[arg(long, default_value_t = 8, value_parser = clap::value_parser!(u16).range(1..=64), help_heading = "Pipeline")]
    pub candidates: u16,
    /// N_retry: batches drawn at most before the plan is empty.
    #[arg(long, default_value_t = safety_filter::DEFAULT_N_RETRY, value_parser = batches_in_range, help_heading = "Pipeline")]
    pub batches: usize,
    /// x0 anchoring ramp of the sampler, in states (0: the paper's sampler, inpainting only).
    #[arg(long, default_value_t = DEFAULT_ANCHOR, help_heading = "Pipeline")]
    pub anchor: f64,
    /// Clearance guidance of the sampler's x0 predictions.
    #[arg(long, value_enum, default_value_t = Switch::On, help_heading = "Pipeline")]
    pub guidance: Switch,
    /// Its rounds per DDIM step.
    #[arg(long, default_value_t = guidance::DEFAULT_ROUNDS, help_heading = "Pipeline")]
    pub guidance_rounds: usize,
    /// Barrier energy of the boxes and the map composed at every DDIM step (`guidance::barrier_push`).
    #[arg(long, value_enum, default_value_t = Switch::Off, help_heading = "Pipeline")]
    pub barrier: Switch,
    /// Its largest push per obstacle and state at the first step (m).
    #[arg(long, default_value_t = guidance::BarrierSettings::default().weight, help_heading = "Pipeline")]
    pub barrier_weight: f64,
    /// Its margin (m): closer than this, the push is at least half the weight.
    #[arg(long, default_value_t = guidance::BarrierSettings::default().margin, help_heading = "Pipeline")]
    pub barrier_margin: f64,
    /// Its share on the map's pieces (the boxes' is 1).
    #[arg(long, default_value_t = guidance::BarrierSettings::default().map_share, help_heading = "Pipeline")]
    pub barrier_map: f64,
    /// Side energy: each candidate of a batch passes each standing box on its own side
    /// (`guidance::side_push`).
    #[arg(long, value_enum, default_value_t = Switch::Off, help_heading = "Pipeline")]
    pub sides: Switch,
    /// Its largest push per state at the first step (m).
    #[arg(long, default_value_t = guidance::SideSettings::default().weight, help_heading = "Pipeline")]
    pub sides_weight: f64,
    /// Slip reduction of the sampler's x0 predictions (off by default, see `guidance`).
    #[arg(long, value_enum, default_value_t = Switch::Off, help_heading = "Pipeline")]
    pub slip: Switch,
    /// Its rounds per DDIM step.
    #[arg(long, default_value_t = SLIP_ROUNDS, help_heading = "Pipeline")]
    pub slip_rounds: usize,
    /// Smoothing of each sample.
    #[arg(long, value_enum, default_value_t = Switch::On, help_heading = "Pipeline")]
    pub smoothing: Switch,
    /// Its passes.
    #[arg(long, default_value_t = smoothing::DEFAULT_PASSES, help_heading = "Pipeline")]
    pub smoothing_passes: usize,
    /// Clearance repair of each sample.
    #[arg(long, value_enum, default_value_t = Switch::On, help_heading = "Pipeline")]
    pub repair: Switch,
    /// Its rounds.
    #[arg(long, default_value_t = repair::DEFAULT_ITERATIONS, help_heading = "Pipeline")]
    pub repair_rounds: usize,
    /// The clearance it aims for (m).
    #[arg(long, default_value_t = repair::RepairSettings::default().margin, value_parser = metres, help_heading = "Pipeline")]
    pub repair_margin: f64,
    /// Goal settling of each sample's tail.
    #[arg(long, value_enum, default_value_t = Switch::On, help_heading = "Pipeline")]
    pub settle: Switch,
    /// Its radius around the goal (m).
    #[arg(long, default_value_t = settle::DEFAULT_RADIUS, help_heading = "Pipeline")]
    pub settle_radius: f64,
    /// Kinematic fit beside each sample: the nearest trajectory the car can drive.
    #[arg(long, value_enum, default_value_t = Switch::On, help_heading = "Pipeline")]
    pub fit: Switch,
    /// Retiming of the candidates of a rejected batch that meet a moving box.
    #[arg(long, value_enum, default_value_t = Switch::On, help_heading = "Pipeline")]
    pub retime: Switch,
    /// Start splices of the candidates of a rejected batch (a Hybrid A* start manoeuvre).
    #[arg(long, value_enum, default_value_t = Switch::On, help_heading = "Pipeline")]
    pub splice: Switch,
    /// Bend splices too (with the start splices): a gentler manoeuvre for a bend the car cannot make.
    #[arg(long, value_enum, default_value_t = Switch::On, help_heading = "Pipeline")]
    pub bend: Switch,
    /// Escape of a car standing in a moving box's way, where every batch was rejected.
    #[arg(long, value_enum, default_value_t = Switch::On, help_heading = "Pipeline")]
    pub escape: Switch,
    /// Waiting at the start where every batch was rejected and no box reaches the standing car.
    #[arg(long, value_enum, default_value_t = Switch::On, help_heading = "Pipeline")]
    pub wait: Switch,
    /// Route warm start: samples drawn from a Hybrid A* route around the standing boxes, noised
    /// and denoised by the composed models (SDEdit); auto: for requests with a planning budget.
    #[arg(long, value_enum, default_value_t = route::RouteSwitch::Auto, help_heading = "Pipeline")]
    pub route: route::RouteSwitch,
    /// How its samples join a request: beside a rejected batch's samples, or in place of a batch's;
    /// auto: in place under a planning budget, beside without one.
    #[arg(long, value_enum, default_value_t = route::RouteMode::Auto, help_heading = "Pipeline")]
    pub route_mode: route::RouteMode,
    /// The batch they join or replace (0 = the first).
    #[arg(long, default_value_t = route::RouteSettings::default().batch, help_heading = "Pipeline")]
    pub route_batch: usize,
    /// The DDIM step it starts at (0 = the noisiest).
    #[arg(long, default_value_t = route::DEFAULT_STEP, help_heading = "Pipeline")]
    pub route_step: usize,
    /// The route's distance from the map and the standing boxes (m).
    #[arg(long, default_value_t = route::RouteSettings::default().margin, value_parser = metres, help_heading = "Pipeline")]
    pub route_margin: f64,
    /// Tracking compensation: a rejected batch's samples, fits and retimings moved against the car's
    /// own tracking error (driven in the simulated car), beside them.
    #[arg(long, value_enum, default_value_t = Switch::Off, help_heading = "Pipeline")]
    pub compensate: Switch,
    /// The tracking check's runs under localization noise, after its clean run: none may collide.
    #[arg(
        long,
        default_value_t = safety_filter::RSTP_TRACKING_NOISY_RUNS as u16,
        value_parser = clap::value_parser!(u16).range(0..=safety_filter::MAX_TRACKING_NOISY_RUNS as i64),
        help_heading = "Pipeline"
    )]
    pub noisy_runs: u16,
}

impl PipelineArgs {
    /// The request settings these flags give (`t0`, `seed` and the budget at their defaults).
    pub fn settings(&self) -> PlanSettings {
        let rounds = |s: Switch, n: usize| if s.on() { n } else { 0 };
        PlanSettings {
            rule: self.rule,
            weights: self.weights,
            no_filter: !self.filter.on(),
            smoothing: rounds(self.smoothing, self.smoothing_passes),
            repair: repair::RepairSettings { margin: self.repair_margin, ..repair::RepairSettings::with_iterations(rounds(self.repair, self.repair_rounds)) },
            guidance: GuidanceSettings::with_rounds(rounds(self.guidance, self.guidance_rounds))
                .with_slip(rounds(self.slip, self.slip_rounds))
                .with_barrier(if self.barrier.on() {
                    guidance::BarrierSettings { weight: self.barrier_weight, margin: self.barrier_margin, map_share: self.barrier_map, ..Default::default() }
                } else {
                    guidance::BarrierSettings::off()
                })
                .with_sides(if self.sides.on() {
                    guidance::SideSettings { weight: self.sides_weight, max_step: (2.0 * self.sides_weight).max(0.3), ..Default::default() }
                } else {
                    guidance::SideSettings::off()
                }),
            settle: if self.settle.on() { self.settle_radius } else { 0.0 },
            fit: kinematic_fit::FitSettings::switched(self.fit.on()),
            retime: retime::RetimeSettings::switched(self.retime.on()),
            splice: splice::SpliceSettings { bend: self.bend.on(), ..splice::SpliceSettings::switched(self.splice.on()) },
            escape: escape::EscapeSettings::switched(self.escape.on()),
            wait: wait::WaitSettings::switched(self.wait.on()),
            ddim: DdimConfig { anchor: self.anchor, candidates: usize::from(self.candidates), ..DdimConfig::default() },
            obstacle_terms: self.dym.on(),
            max_obstacle_terms: self.dym_terms.map(usize::from),
            batches: Some(self.batches),
            noisy_runs: Some(usize::from(self.noisy_runs)),
            route: route::RouteSettings {
                switch: self.route,
                mode: self.route_mode,
                batch: self.route_batch,
                step: self.route_step,
                margin: self.route_margin,
                ..route::RouteSettings::default()
            },
            compensate: compensate::CompensateSettings::switched(self.compensate.on()),
            ..PlanSettings::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        pipeline: PipelineArgs,
    }

    fn parse(args: &[&str]) -> Result<PlanSettings, clap::Error> {
        Cli::try_parse_from(std::iter::once("t").chain(args.iter().copied())).map(|c| c.pipeline.settings())
    }

    #[test]
    fn the_default_flags_give_the_planners_default_settings() {
        let s = parse(&[]).unwrap();
        assert_eq!(
            s,
            PlanSettings {
                batches: Some(safety_filter::DEFAULT_N_RETRY),
                noisy_runs: Some(safety_filter::RSTP_TRACKING_NOISY_RUNS),
                ..PlanSettings::default()
            }
        );
    }

    #[test]
    fn every_stage_switches_off_and_its_number_is_kept_apart() {
        let off = parse(&[
            "--filter", "off", "--guidance", "off", "--smoothing", "off", "--repair", "off", "--settle", "off", "--fit", "off",
            "--retime", "off", "--splice", "off", "--bend", "off", "--escape", "off", "--wait", "off", "--anchor", "0",
        ])
        .unwrap();
        assert!(off.no_filter);
        assert_eq!((off.smoothing, off.repair.iterations, off.settle, off.guidance.push.iterations), (0, 0, 0.0, 0));
        assert!(!off.fit.enabled && !off.retime.enabled && !off.splice.enabled && !off.splice.bend);
        assert!(!off.escape.enabled && !off.wait.enabled);
        assert_eq!(off.ddim.anchor, 0.0);
        let tuned = parse(&["--smoothing-passes", "3", "--repair-rounds", "7", "--settle-radius", "0.2", "--slip", "on", "--rule", "per-model", "--weights", "1,0.8"]).unwrap();
        assert_eq!((tuned.smoothing, tuned.repair.iterations, tuned.settle, tuned.guidance.slip.rounds), (3, 7, 0.2, SLIP_ROUNDS));
        assert_eq!((tuned.rule, tuned.weights.obstacle), (Rule::PerModel, 0.8));
        let margins = parse(&["--repair-margin", "0.1", "--route-margin", "0.15"]).unwrap();
        assert_eq!((margins.repair.margin, margins.route.margin), (0.1, 0.15));
        // A number of a stage that is off does not switch it on.
        assert_eq!(parse(&["--smoothing", "off", "--smoothing-passes", "3"]).unwrap().smoothing, 0);
    }

    #[test]
    fn bad_switches_and_numbers_are_refused_with_the_flag_named() {
        for args in [&["--fit", "maybe"][..], &["--batches", "0"], &["--batches", "65"], &["--weights", "1"], &["--rule", "mean"], &["--noisy-runs", "17"], &["--repair-margin", "NaN"], &["--route-margin=-0.1"]] {
            let e = parse(args).unwrap_err().to_string();
            let flag = args[0].split('=').next().unwrap_or_default();
            assert!(e.contains(flag), "{args:?}: {e}");
        }
    }
}
