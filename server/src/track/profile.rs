//! The profiles of `track new`: how many starts, demonstrations and training steps.
//!
//! * `quick`: tiny counts, a tiny network and a few dozen steps: checks the whole chain in a few
//!   minutes (the test suite runs it); its models are not meant to plan well.
//! * `full`: sized for a 2-core CPU without a GPU (under an hour when the machine is idle): the
//!   shipped network, a few thousand demonstrations, 1,500 and 1,200 steps.
//! * `paper`: the paper's sizes (10,000 demonstrations per kind, 100,000 / 60,000 steps): for a
//!   GPU (`--device cuda`); on a CPU it takes days.

use serde::Serialize;

/// A profile's name.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum ProfileName {
    Quick,
    Full,
    Paper,
}

/// One model's network and training run.
#[derive(Debug, Clone, Serialize)]
pub struct TrainSizes {
    pub channels: [usize; 3],
    pub time_emb_dim: usize,
    pub batch_size: usize,
    pub steps: usize,
    /// The last steps in which the lr decays linearly to a tenth (0: none).
    pub cooldown: usize,
    pub checkpoint_every: usize,
}

impl TrainSizes {
    /// The shipped models' network and batch (channels 16/64/128, batch 64).
    fn shipped(steps: usize, cooldown: usize, checkpoint_every: usize) -> Self {
        Self { channels: [16, 64, 128], time_emb_dim: 64, batch_size: 64, steps, cooldown, checkpoint_every }
    }
}

/// Every count of a profile.
#[derive(Debug, Clone, Serialize)]
pub struct Profile {
    pub name: ProfileName,
    /// Starts of D_A (the start set).
    pub starts: usize,
    /// Random box layouts (the DyM's check) and fair starts per layout.
    pub box_scenes: usize,
    pub box_starts: usize,
    /// Starts whose routes place the boxes.
    pub box_pool: usize,
    pub static_demos: usize,
    pub dynamic_demos: usize,
    pub stm: TrainSizes,
    pub dym: TrainSizes,
    /// The DyM's 1D ViT: width, depth, heads.
    pub vit: [usize; 3],
    /// Quality gate: starts of D_A (subset) and samples per start.
    pub gate_starts: usize,
    pub gate_per_start: usize,
    /// Eval: starts of D_A (None: all) and per box layout.
    pub eval_starts: Option<usize>,
    pub eval_box_starts: usize,
}

impl Profile {
    pub fn new(name: ProfileName) -> Self {
        match name {
            ProfileName::Quick => {
                let tiny = TrainSizes { channels: [8, 16, 32], time_emb_dim: 32, batch_size: 16, steps: 20, cooldown: 0, checkpoint_every: 10 };
                Self {
                    name,
                    starts: 12,
                    box_scenes: 1,
                    box_starts: 3,
                    box_pool: 40,
                    static_demos: 40,
                    dynamic_demos: 16,
                    stm: tiny.clone(),
                    dym: tiny,
                    vit: [32, 1, 2],
                    gate_starts: 4,
                    gate_per_start: 4,
                    eval_starts: Some(4),
                    eval_box_starts: 2,
                }
            }
            ProfileName::Full => {
                let shipped = |steps| TrainSizes::shipped(steps, 500, 250);
                Self {
                    name,
                    starts: 200,
                    box_scenes: 6,
                    box_starts: 5,
                    box_pool: 200,
                    static_demos: 3000,
                    dynamic_demos: 1500,
                    stm: shipped(1500),
                    dym: shipped(1200),
                    vit: [64, 2, 4],
                    gate_starts: 100,
                    gate_per_start: 8,
                    eval_starts: None,
                    eval_box_starts: 5,
                }
            }
            ProfileName::Paper => {
                let shipped = |steps| TrainSizes::shipped(steps, 10_000, 1000);
                Self {
                    name,
                    starts: 1045,
                    box_scenes: 20,
                    box_starts: 10,
                    box_pool: 300,
                    static_demos: 10_000,
                    dynamic_demos: 10_000,
                    stm: shipped(100_000),
                    dym: shipped(60_000),
                    vit: [64, 2, 4],
                    gate_starts: 300,
                    gate_per_start: 8,
                    eval_starts: None,
                    eval_box_starts: 10,
                }
            }
        }
    }

    pub fn label(&self) -> &'static str {
        match self.name {
            ProfileName::Quick => "quick",
            ProfileName::Full => "full",
            ProfileName::Paper => "paper",
        }
    }
}
