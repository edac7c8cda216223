//! The deployment: the MQTT planning service and the one-process demo.
//!
//! * [`serve`]: `rstp-server serve`, requests in, plans out (its queue, workers and broker options);
//! * [`confirm`]: the confirmation of a tracked trajectory (the car keeps driving it);
//! * [`demo`]: `rstp-server demo`, broker, service and car in one process.
//!
//! May use everything else of the crate; nothing else uses it.

pub mod serve;
pub mod confirm;
pub mod demo;
