//! Entry points of the fuzz targets (`proto/fuzz`, run with cargo-fuzz) and of the regression test
//! that replays their saved corpus (`proto/tests/fuzz_corpus.rs`). Each takes arbitrary bytes, as
//! they would arrive over the network or in a file. None may panic, hang or allocate without
//! bound on any input; where a parser accepts an input, the invariants its users rely on are
//! asserted (a panic here is a finding):
//!
//! * [`wire`]: the MQTT messages. A decoded message is valid, encodes to JSON that decodes to the
//!   same message, and the values the car and the server derive from it (the plan's trajectory,
//!   an observation's predicted box) are finite. Also the topic parser, the broker address parser
//!   and the plan MAC check.
//! * [`scene`]: scene TOML (with the lab map beside it), validated as `Scene::load` does.
//! * [`tpcap`]: the TPCAP CSV map format.
//! * [`ros_map`]: a map_server YAML and its occupancy image (PGM or PNG).
//!
//! The first byte of a [`wire`] input picks the message kind; for [`ros_map`] the input is the
//! YAML text, a NUL byte, then the image bytes.

use crate::auth::PlanKey;
use crate::map::{ros, tpcap};
use crate::scene::Scene;
use crate::wire::{self, BrokerUrl, ObstaclesMsg, PlanMsg, PlanRequest, PoseMsg, StatusMsg, Validate};
use serde::{de::DeserializeOwned, Serialize};
use std::fmt::Debug;
use std::path::{Path, PathBuf};

/// The message kinds of [`wire`], in the order of their selector byte (`data[0] % 6`).
pub const WIRE_KINDS: [&str; 6] = ["pose", "obstacles", "request", "plan", "status", "topic-url-mac"];

/// Decodes `bytes` as a `T`; if that succeeds, the message must survive an encode / decode round
/// trip unchanged.
fn round_trip<T>(bytes: &[u8]) -> Option<T>
where
    T: DeserializeOwned + Serialize + Validate + PartialEq + Debug,
{
    let msg: T = wire::decode(bytes).ok()?;
    let encoded = wire::encode(&msg);
    let again: T = match wire::decode(&encoded) {
        Ok(m) => m,
        Err(e) => panic!("a decoded message does not decode after encoding: {e}\n{msg:?}"),
    };
    assert_eq!(msg, again, "the encode / decode round trip changed the message");
    Some(msg)
}

/// Fuzz entry point of the wire messages (see the module documentation).
pub fn wire(data: &[u8]) {
    let Some((&kind, body)) = data.split_first() else { return };
    match kind % 6 {
        0 => {
            if let Some(m) = round_trip::<PoseMsg>(body) {
                // What the car's pose stream gives the planner: a pose with wrapped yaw.
                let yaw = crate::pose::wrap_angle(m.yaw);
                assert!(m.x.is_finite() && m.y.is_finite() && yaw.is_finite() && yaw.abs() <= std::f64::consts::PI + 1e-9);
            }
        }
        1 => {
            if let Some(m) = round_trip::<ObstaclesMsg>(body) {
                for o in &m.obstacles {
                    // As the server predicts a box of a request (stamps within the wire range).
                    let b = o.predict(m.stamp, 0.0, 60.0);
                    for t in [0.0, 30.0, 60.0] {
                        let p = b.pose_at(t);
                        assert!(p.x.is_finite() && p.y.is_finite() && p.yaw.is_finite(), "{o:?} at {t}: {p:?}");
                    }
                }
            }
        }
        2 => {
            if let Some(m) = round_trip::<PlanRequest>(body) {
                let _ = m.start();
            }
        }
        3 => {
            if let Some(m) = round_trip::<PlanMsg>(body) {
                let traj = m.trajectory();
                assert!(m.start().is_finite());
                assert!(traj.points.iter().all(|p| p.t.is_finite() && p.x.is_finite() && p.y.is_finite()));
            }
        }
        4 => {
            let _ = round_trip::<StatusMsg>(body);
        }
        _ => {
            let text = String::from_utf8_lossy(body);
            if let Ok((vehicle, channel)) = wire::parse_topic(&text) {
                assert_eq!(wire::topic(&vehicle, channel), text, "a parsed topic does not rebuild");
            }
            if let Ok(url) = BrokerUrl::parse(&text) {
                assert!(!url.host.is_empty());
            }
            // The MAC check on arbitrary values: a fixed key, the body split into MAC and payload.
            if let Ok(key) = PlanKey::from_bytes(b"a fixed test key of at least the minimum length", "fuzz") {
                let (mac, payload) = text.split_once('\n').unwrap_or((&text, ""));
                let signed = key.sign("rstp/v1/car/plan", payload.as_bytes());
                assert!(key.verify("rstp/v1/car/plan", payload.as_bytes(), &[&signed]).is_ok());
                if mac != signed {
                    assert!(key.verify("rstp/v1/car/plan", payload.as_bytes(), &[mac]).is_err());
                }
            }
        }
    }
}

/// Where [`scene`] pretends its input was read from: a scene in the project's `scenes/` folder,
/// so that `map.file = "../maps/map414diffuser.csv"` finds the real lab map.
pub fn scene_path() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/fuzzed.toml")
}

/// Fuzz entry point of the scene parser: TOML text, loaded and validated as `Scene::load` does.
pub fn scene(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(s) = Scene::from_toml(text, &scene_path()) {
        assert!(s.bounds.x_min < s.bounds.x_max && s.bounds.y_min < s.bounds.y_max, "{:?}", s.bounds);
        for b in &s.obstacles {
            let p = b.pose_at(b.t_start);
            assert!(p.x.is_finite() && p.y.is_finite(), "{b:?}");
        }
    }
}

/// Fuzz entry point of the TPCAP CSV map parser.
pub fn tpcap(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else { return };
    if let Ok(m) = tpcap::parse(text, "fuzzed.csv") {
        assert!(m.map.polygons.iter().all(|p| p.iter().all(|v| v[0].is_finite() && v[1].is_finite())));
        let b = m.authors_bounds();
        assert!(b.iter().all(|v| v.is_finite()));
    }
}

/// Fuzz entry point of the map_server loader: YAML text, a NUL byte, the image bytes.
pub fn ros_map(data: &[u8]) {
    let (yaml, image) = match data.iter().position(|&b| b == 0) {
        Some(i) => (&data[..i], &data[i + 1..]),
        None => (data, &[][..]),
    };
    let Ok(yaml) = std::str::from_utf8(yaml) else { return };
    let Ok(meta) = ros::MapMeta::parse(yaml) else { return };
    for unknown_is_obstacle in [true, false] {
        let options = ros::LoadOptions { unknown_is_obstacle };
        if let Ok(m) = ros::from_parts(&meta, image, PathBuf::from("fuzzed.pgm"), &options) {
            assert!(m.width > 0 && m.height > 0);
            assert!(m.extent().iter().all(|v| v.is_finite()));
        }
    }
}
