//! Data: the demonstrations the models learn from and the start sets they are evaluated on.
//!
//! * [`datagen`]: `rstp-server datagen`, the MPC's demonstrations (static, dynamic, scene-box);
//! * [`npz`]: the `.npz` writer (float16 arrays numpy reads);
//! * [`navigable`]: the navigable area of a scene (where starts and boxes may be);
//! * [`test_sets`]: D_A, D_C and D_C3;
//! * [`scene_check`]: `rstp-server scene check`;
//! * [`scene_family`]: `rstp-server scene random`, random box layouts and their start sets.
//!
//! May use `rstp_proto`, `crate::mpc`, `crate::classical` and `crate::pipeline::retime` (the
//! time law of the yielding demonstrations).

pub mod datagen;
pub mod npz;
pub mod navigable;
pub mod test_sets;
pub mod scene_check;
pub mod scene_family;
