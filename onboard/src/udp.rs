//! The UDP backend of `rstp-onboard run`: JSON datagrams between the onboard binary and the real
//! car's drivers (a ROS 2 bridge, a VESC driver), documented in docs/protocol.md.
//!
//! * pose in (to `--udp-listen`, default 127.0.0.1:9870): `{"x": m, "y": m, "yaw": rad, "speed": m/s}`
//!   (optional `"stamp"`, s since the epoch) — the localised rear-axle pose, at any rate (≥ 10 Hz);
//! * command out (to `--udp-send`, default 127.0.0.1:9871), every control tick (50 Hz):
//!   `{"seq": n, "stamp": s, "speed": m/s, "steer": rad, "stop": bool, "reason": str|null}` — an
//!   Ackermann command; `stop: true` means the failsafe holds the car (speed 0, steering held).
//!
//! A pose datagram that does not parse or has non-finite / out-of-range numbers is dropped with a
//! warning; no pose for `pose_timeout` makes [`UdpLink::poll_pose`] return None (the car stops).

use crate::run::RunError;
use crate::sim::Command;
use rstp_proto::wire;
use rstp_proto::{State, Vehicle};
use serde::{Deserialize, Serialize};
use std::net::UdpSocket;
use std::time::{Duration, Instant};
use tracing::warn;

/// A pose datagram.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UdpPose {
    pub x: f64,
    pub y: f64,
    pub yaw: f64,
    #[serde(default)]
    pub speed: f64,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stamp: Option<f64>,
}

/// A command datagram.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct UdpCommand {
    pub seq: u64,
    pub stamp: f64,
    pub speed: f64,
    pub steer: f64,
    pub stop: bool,
    pub reason: Option<String>,
}

/// Parses and checks a pose datagram.
pub fn parse_pose(bytes: &[u8]) -> Result<UdpPose, String> {
    let p: UdpPose = serde_json::from_slice(bytes).map_err(|e| format!("malformed pose datagram: {e}"))?;
    for (name, v, lim) in [("x", p.x, wire::MAX_COORD), ("y", p.y, wire::MAX_COORD), ("yaw", p.yaw, 100.0), ("speed", p.speed, wire::MAX_SPEED)] {
        if !v.is_finite() || v.abs() > lim {
            return Err(format!("pose datagram: {name} = {v} is not a finite number within ±{lim}"));
        }
    }
    Ok(p)
}

pub struct UdpLink {
    socket: UdpSocket,
    send_to: String,
    pose_timeout: Duration,
    latest: Option<(State, Instant)>,
    last_steer: f64,
    seq: u64,
    vehicle: Vehicle,
}

impl UdpLink {
    pub fn bind(listen: &str, send_to: &str, pose_timeout: Duration, vehicle: Vehicle) -> Result<Self, RunError> {
        let socket = UdpSocket::bind(listen).map_err(|e| RunError::Udp(format!("cannot bind {listen}: {e}")))?;
        socket.set_nonblocking(true).map_err(|e| RunError::Udp(e.to_string()))?;
        Ok(Self { socket, send_to: send_to.into(), pose_timeout, latest: None, last_steer: 0.0, seq: 0, vehicle })
    }

    pub fn local_addr(&self) -> Option<std::net::SocketAddr> {
        self.socket.local_addr().ok()
    }

    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    /// Reads every waiting datagram; the newest valid pose, if fresh.
    pub fn poll_pose(&mut self) -> Option<State> {
        let mut buf = [0u8; 2048];
        loop {
            match self.socket.recv_from(&mut buf) {
                Ok((n, from)) => match parse_pose(&buf[..n]) {
                    Ok(p) => self.latest = Some((State::new(p.x, p.y, p.yaw, p.speed), Instant::now())),
                    Err(e) => warn!(%from, reason = %e, "pose datagram dropped"),
                },
                Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => break,
                Err(e) => {
                    warn!(error = %e, "udp receive");
                    break;
                }
            }
        }
        self.latest.filter(|(_, at)| at.elapsed() <= self.pose_timeout).map(|(s, _)| s)
    }

    pub fn last_steer(&self) -> f64 {
        self.last_steer
    }

    pub fn send_command(&mut self, cmd: Command, stop: Option<&str>) {
        self.seq += 1;
        let steer = if cmd.steer.is_finite() { cmd.steer } else { self.last_steer };
        self.last_steer = steer;
        let msg = UdpCommand {
            seq: self.seq,
            stamp: wire::now_stamp(),
            speed: if stop.is_some() || !cmd.speed.is_finite() { 0.0 } else { cmd.speed },
            steer,
            stop: stop.is_some(),
            reason: stop.map(str::to_string),
        };
        if let Ok(bytes) = serde_json::to_vec(&msg) {
            if let Err(e) = self.socket.send_to(&bytes, &self.send_to) {
                warn!(to = %self.send_to, error = %e, "cannot send the command datagram");
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn poses_in_commands_out() {
        let out = UdpSocket::bind("127.0.0.1:0").unwrap();
        out.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
        let mut link = UdpLink::bind("127.0.0.1:0", &out.local_addr().unwrap().to_string(), Duration::from_millis(200), Vehicle::f1tenth()).unwrap();
        let car = UdpSocket::bind("127.0.0.1:0").unwrap();
        let to = link.local_addr().unwrap();
        assert!(link.poll_pose().is_none());
        car.send_to(br#"{"x": 1.0, "y": 2.0, "yaw": 0.5, "speed": 0.3}"#, to).unwrap();
        car.send_to(br#"{"x": NaN}"#, to).unwrap();
        car.send_to(br#"{"x": 1e9, "y": 0, "yaw": 0}"#, to).unwrap();
        std::thread::sleep(Duration::from_millis(50));
        assert_eq!(link.poll_pose(), Some(State::new(1.0, 2.0, 0.5, 0.3)));
        link.send_command(Command { speed: 0.8, steer: 0.1 }, None);
        link.send_command(Command { speed: 0.8, steer: 0.2 }, Some("plan older than 500 ms"));
        let mut buf = [0u8; 1024];
        let n = out.recv(&mut buf).unwrap();
        let c: UdpCommand = serde_json::from_slice(&buf[..n]).unwrap();
        assert_eq!((c.speed, c.steer, c.stop), (0.8, 0.1, false));
        let n = out.recv(&mut buf).unwrap();
        let c: UdpCommand = serde_json::from_slice(&buf[..n]).unwrap();
        assert_eq!((c.speed, c.stop, c.reason.as_deref()), (0.0, true, Some("plan older than 500 ms")));
        // The pose goes stale.
        std::thread::sleep(Duration::from_millis(250));
        assert!(link.poll_pose().is_none());
        assert!(parse_pose(b"{}").is_err());
    }
}
