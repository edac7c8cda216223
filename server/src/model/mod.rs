//! The learned model (paper §III-A, §III-B): the energy-parameterised noise prediction loaded from
//! the ONNX bundles, its composition over obstacles and the DDIM sampler that draws candidates.
//!
//! * [`energy`]: the bundles (manifest, ONNX Runtime sessions), `eps = grad 0.5 ||f||^2`, eq. (energy);
//! * [`compose`]: eq. (compose), one conditional term per moving obstacle;
//! * [`ddim`]: the 8-step DDIM sampler with start and goal inpainted;
//! * [`guidance`]: the clearance push and slip reduction of the sampler's x0 predictions (ours).
//!
//! May use `rstp_proto` and `crate::pipeline::repair` (the push guidance reuses); nothing of the
//! service, the evaluation or the classical planners.

pub mod energy;
pub mod compose;
pub mod ddim;
pub mod guidance;
