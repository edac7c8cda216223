//! The ROS 2 backend of `rstp-onboard run` (`--backend ros2`, cargo feature `ros2`, on by
//! default): the car's pose, commands, obstacles and status as ROS 2 topics, spoken natively over
//! DDS/RTPS by the pure-Rust `ros2-client` (RustDDS), so no ROS installation is needed to build or
//! run it. docs/f1tenth.md says how it sits in the F1TENTH stack.
//!
//! * pose in (`--ros-pose-topic`, default `/pf/pose/odom`): `nav_msgs/Odometry` (default),
//!   `geometry_msgs/PoseStamped` or `geometry_msgs/PoseWithCovarianceStamped`
//!   (`--ros-pose-type`), in the frame `--ros-frame` (default `map`; the header's `frame_id` must
//!   name it, empty accepted). The pose is the car's `base_link`, which the F1TENTH stack puts
//!   at the rear axle (the planner's reference point). The speed is Odometry's
//!   `twist.twist.linear.x` with `--ros-speed twist`, else (default `poses`) the difference of
//!   consecutive poses along the heading (the particle filter's Odometry carries no twist).
//! * commands out (`--ros-drive-topic`, default `/drive`): `ackermann_msgs/AckermannDriveStamped`,
//!   every control tick (50 Hz): `drive.speed` (m/s) and `drive.steering_angle` (rad), stamped
//!   with the wall clock, `header.frame_id` `--ros-drive-frame` (default `base_link`). A stop is
//!   speed 0 with the steering held.
//! * obstacles in (optional, `--ros-obstacles-topic`, e.g. `/rstp/obstacles`): `std_msgs/String`
//!   holding one JSON `ObstaclesMsg` (docs/protocol.md, "obstacles": boxes with velocity), the
//!   same message and checks as on the MQTT `obstacles` topic.
//! * status out (`--ros-status-topic`, default `/rstp/status`): `std_msgs/String` holding the JSON
//!   `StatusMsg` of the MQTT `status` topic, sent when the state changes, reliable and
//!   transient-local (a late subscriber gets the last one, like a latched topic).
//!
//! Everything that arrives is untrusted: a pose with non-finite or out-of-range numbers, a
//! quaternion far from unit length, or another frame is dropped with a warning (rate-limited); no
//! valid pose for `pose_timeout` (default 100 ms) makes [`Ros2Link::poll_pose`] return None, and
//! the car's decisions then command speed 0.
//!
//! Discovery: DDS domain `--ros-domain-id` (default `ROS_DOMAIN_ID`, else 0); `--ros-localhost-only`
//! (or `ROS_LOCALHOST_ONLY=1`, or `ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`) keeps multicast and the
//! advertised locators on 127.0.0.1. Pose QoS default best effort (it matches reliable and best
//! effort publishers alike), drive and status reliable (they match either kind of subscriber).

use crate::run::RunError;
use crate::sim::Command;
use rstp_proto::pose::wrap_angle;
use rstp_proto::wire::{self, ObstaclesMsg};
use rstp_proto::{State, Vehicle};
use ros2_client::dds::rustdds::DomainParticipantBuilder;
use ros2_client::qos::{Durability, History, Reliability, WhenFull};
use ros2_client::{Context, MessageTypeName, Name, Node, NodeName, NodeOptions, Publisher, QosProfile, Subscription};
use std::net::{IpAddr, Ipv4Addr};
use std::time::{Duration, Instant};
use tracing::{info, warn};

/// The ROS 2 message types this backend speaks (the CDR layout of their `.msg` definitions, field
/// for field: the serde order is the wire order).
pub mod msg {
    use serde::de::{self, SeqAccess, Visitor};
    use serde::ser::SerializeTuple;
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    /// `builtin_interfaces/Time`.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
    pub struct Time {
        pub sec: i32,
        pub nanosec: u32,
    }

    impl Time {
        /// Seconds since the epoch (`t` finite; clamped to the i32 range).
        pub fn from_secs(t: f64) -> Self {
            let t = t.clamp(0.0, i32::MAX as f64);
            let sec = t.floor();
            Time { sec: sec as i32, nanosec: (((t - sec) * 1e9) as u32).min(999_999_999) }
        }

        pub fn secs(&self) -> f64 {
            self.sec as f64 + self.nanosec as f64 * 1e-9
        }
    }

    /// `std_msgs/Header`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct Header {
        pub stamp: Time,
        pub frame_id: String,
    }

    /// `geometry_msgs/Point` (also the layout of `Vector3`).
    #[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
    pub struct Point {
        pub x: f64,
        pub y: f64,
        pub z: f64,
    }

    /// `geometry_msgs/Vector3`.
    pub type Vector3 = Point;

    /// `geometry_msgs/Quaternion`.
    #[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
    pub struct Quaternion {
        pub x: f64,
        pub y: f64,
        pub z: f64,
        pub w: f64,
    }

    impl Default for Quaternion {
        fn default() -> Self {
            Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 1.0 }
        }
    }

    impl Quaternion {
        /// The rotation about z by `yaw`.
        pub fn from_yaw(yaw: f64) -> Self {
            Quaternion { x: 0.0, y: 0.0, z: (yaw / 2.0).sin(), w: (yaw / 2.0).cos() }
        }

        /// The heading (rotation about z) of the rotation.
        pub fn yaw(&self) -> f64 {
            (2.0 * (self.w * self.z + self.x * self.y)).atan2(1.0 - 2.0 * (self.y * self.y + self.z * self.z))
        }

        pub fn norm(&self) -> f64 {
            (self.x * self.x + self.y * self.y + self.z * self.z + self.w * self.w).sqrt()
        }
    }

    /// `geometry_msgs/Pose`.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
    pub struct Pose {
        pub position: Point,
        pub orientation: Quaternion,
    }

    /// `float64[36]`: a fixed-size CDR array (no length on the wire).
    #[derive(Debug, Clone, Copy, PartialEq)]
    pub struct Covariance(pub [f64; 36]);

    impl Default for Covariance {
        fn default() -> Self {
            Covariance([0.0; 36])
        }
    }

    impl Serialize for Covariance {
        fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
            let mut t = s.serialize_tuple(36)?;
            for v in &self.0 {
                t.serialize_element(v)?;
            }
            t.end()
        }
    }

    impl<'de> Deserialize<'de> for Covariance {
        fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
            struct V;
            impl<'de> Visitor<'de> for V {
                type Value = Covariance;
                fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                    f.write_str("36 float64")
                }
                fn visit_seq<A: SeqAccess<'de>>(self, mut a: A) -> Result<Covariance, A::Error> {
                    let mut c = [0.0; 36];
                    for (i, v) in c.iter_mut().enumerate() {
                        *v = a.next_element()?.ok_or_else(|| de::Error::invalid_length(i, &self))?;
                    }
                    Ok(Covariance(c))
                }
            }
            d.deserialize_tuple(36, V)
        }
    }

    /// `geometry_msgs/PoseWithCovariance`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct PoseWithCovariance {
        pub pose: Pose,
        pub covariance: Covariance,
    }

    /// `geometry_msgs/Twist`.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
    pub struct Twist {
        pub linear: Vector3,
        pub angular: Vector3,
    }

    /// `geometry_msgs/TwistWithCovariance`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct TwistWithCovariance {
        pub twist: Twist,
        pub covariance: Covariance,
    }

    /// `nav_msgs/Odometry`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct Odometry {
        pub header: Header,
        pub child_frame_id: String,
        pub pose: PoseWithCovariance,
        pub twist: TwistWithCovariance,
    }

    /// `geometry_msgs/PoseStamped`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct PoseStamped {
        pub header: Header,
        pub pose: Pose,
    }

    /// `geometry_msgs/PoseWithCovarianceStamped`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct PoseWithCovarianceStamped {
        pub header: Header,
        pub pose: PoseWithCovariance,
    }

    /// `ackermann_msgs/AckermannDrive`.
    #[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
    pub struct AckermannDrive {
        pub steering_angle: f32,
        pub steering_angle_velocity: f32,
        pub speed: f32,
        pub acceleration: f32,
        pub jerk: f32,
    }

    /// `ackermann_msgs/AckermannDriveStamped`.
    #[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
    pub struct AckermannDriveStamped {
        pub header: Header,
        pub drive: AckermannDrive,
    }
}

/// Which message type carries the pose.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum PoseType {
    /// `nav_msgs/Odometry`.
    Odometry,
    /// `geometry_msgs/PoseStamped`.
    PoseStamped,
    /// `geometry_msgs/PoseWithCovarianceStamped`.
    PoseWithCovarianceStamped,
}

/// Where the car's speed comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum SpeedSource {
    /// The difference of consecutive poses along the heading (any pose type).
    Poses,
    /// Odometry's `twist.twist.linear.x` (Odometry only).
    Twist,
}

/// The reliability of a topic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum QosReliability {
    BestEffort,
    Reliable,
}

/// Settings of the ROS 2 link.
#[derive(Debug, Clone)]
pub struct Ros2Config {
    pub domain_id: u16,
    pub localhost_only: bool,
    pub node_name: String,
    pub pose_topic: String,
    pub pose_type: PoseType,
    /// The frame the pose must be in (empty: any).
    pub frame: String,
    pub speed: SpeedSource,
    pub pose_qos: QosReliability,
    pub drive_topic: String,
    pub drive_frame: String,
    pub drive_qos: QosReliability,
    pub obstacles_topic: Option<String>,
    pub status_topic: String,
    /// No valid pose for this long: none (the car stops).
    pub pose_timeout: Duration,
}

impl Ros2Config {
    /// The defaults of the F1TENTH stack (the vehicle id names the node).
    pub fn new(vehicle: &str) -> Self {
        Ros2Config {
            domain_id: 0,
            localhost_only: false,
            node_name: format!("rstp_onboard_{}", vehicle.replace('-', "_")),
            pose_topic: "/pf/pose/odom".into(),
            pose_type: PoseType::Odometry,
            frame: "map".into(),
            speed: SpeedSource::Poses,
            pose_qos: QosReliability::BestEffort,
            drive_topic: "/drive".into(),
            drive_frame: "base_link".into(),
            drive_qos: QosReliability::Reliable,
            obstacles_topic: None,
            status_topic: "/rstp/status".into(),
            pose_timeout: Duration::from_millis(100),
        }
    }

    /// The domain id and the localhost-only switch from ROS 2's environment variables
    /// (`ROS_DOMAIN_ID`, `ROS_LOCALHOST_ONLY`, `ROS_AUTOMATIC_DISCOVERY_RANGE`), given as
    /// (name, value) pairs; Err: an unusable domain id.
    pub fn discovery_from_env(vars: &[(&str, Option<String>)]) -> Result<(Option<u16>, bool), RunError> {
        let get = |k: &str| vars.iter().find(|(n, _)| *n == k).and_then(|(_, v)| v.clone());
        let domain = match get("ROS_DOMAIN_ID").filter(|s| !s.trim().is_empty()) {
            Some(s) => Some(parse_domain_id(s.trim()).map_err(|e| RunError::Config(format!("ROS_DOMAIN_ID: {e}")))?),
            None => None,
        };
        let localhost = get("ROS_LOCALHOST_ONLY").is_some_and(|v| v.trim() == "1")
            || get("ROS_AUTOMATIC_DISCOVERY_RANGE").is_some_and(|v| v.trim().eq_ignore_ascii_case("LOCALHOST"));
        Ok((domain, localhost))
    }

    fn check(&self) -> Result<(), RunError> {
        if self.domain_id > MAX_DOMAIN_ID {
            return Err(RunError::Config(format!("ROS domain id {} is above {MAX_DOMAIN_ID}", self.domain_id)));
        }
        if self.speed == SpeedSource::Twist && self.pose_type != PoseType::Odometry {
            return Err(RunError::Config("--ros-speed twist needs --ros-pose-type odometry (the other types carry no twist)".into()));
        }
        if self.pose_timeout.is_zero() {
            return Err(RunError::Config("the pose timeout must be positive".into()));
        }
        Ok(())
    }
}

/// The largest DDS domain id whose RTPS ports (7400 + 250 id + ...) fit in 16 bits.
pub const MAX_DOMAIN_ID: u16 = 232;

/// A domain id: 0 ..= [`MAX_DOMAIN_ID`].
pub fn parse_domain_id(s: &str) -> Result<u16, String> {
    let id: u16 = s.parse().map_err(|_| format!("'{s}' is not a DDS domain id (0 to {MAX_DOMAIN_ID})"))?;
    if id > MAX_DOMAIN_ID {
        return Err(format!("domain id {id} is above {MAX_DOMAIN_ID}"));
    }
    Ok(id)
}

/// The ROS 2 flags of `rstp-onboard run` (`--backend ros2`).
#[derive(Debug, Clone, clap::Args)]
pub struct Ros2Args {
    /// ROS 2: the DDS domain id (default: ROS_DOMAIN_ID, else 0).
    #[arg(long, value_parser = parse_domain_id)]
    pub ros_domain_id: Option<u16>,
    /// ROS 2: discover and talk on 127.0.0.1 only (also set by ROS_LOCALHOST_ONLY=1 or
    /// ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST).
    #[arg(long)]
    pub ros_localhost_only: bool,
    /// ROS 2: the pose topic.
    #[arg(long, default_value = "/pf/pose/odom")]
    pub ros_pose_topic: String,
    /// ROS 2: the pose topic's message type.
    #[arg(long, value_enum, default_value_t = PoseType::Odometry)]
    pub ros_pose_type: PoseType,
    /// ROS 2: the frame the pose must be in ('' accepts any).
    #[arg(long, default_value = "map")]
    pub ros_frame: String,
    /// ROS 2: the car's speed from the difference of consecutive poses, or from Odometry's twist.
    #[arg(long, value_enum, default_value_t = SpeedSource::Poses)]
    pub ros_speed: SpeedSource,
    /// ROS 2: the pose subscription's reliability (best-effort matches either kind of publisher).
    #[arg(long, value_enum, default_value_t = QosReliability::BestEffort)]
    pub ros_pose_qos: QosReliability,
    /// ROS 2: the command topic (ackermann_msgs/AckermannDriveStamped).
    #[arg(long, default_value = "/drive")]
    pub ros_drive_topic: String,
    /// ROS 2: the commands' header.frame_id.
    #[arg(long, default_value = "base_link")]
    pub ros_drive_frame: String,
    /// ROS 2: the command publisher's reliability (reliable matches either kind of subscriber).
    #[arg(long, value_enum, default_value_t = QosReliability::Reliable)]
    pub ros_drive_qos: QosReliability,
    /// ROS 2: a std_msgs/String topic of JSON obstacle messages (docs/f1tenth.md), e.g.
    /// /rstp/obstacles; without it the obstacles come over MQTT.
    #[arg(long)]
    pub ros_obstacles_topic: Option<String>,
    /// ROS 2: where the car's status goes (std_msgs/String, JSON, transient local).
    #[arg(long, default_value = "/rstp/status")]
    pub ros_status_topic: String,
}

impl Ros2Args {
    /// The link's settings: these flags, ROS 2's environment for what they leave out.
    pub fn config(&self, vehicle: &str, pose_timeout: Duration) -> Result<Ros2Config, RunError> {
        let vars: Vec<(&str, Option<String>)> = ["ROS_DOMAIN_ID", "ROS_LOCALHOST_ONLY", "ROS_AUTOMATIC_DISCOVERY_RANGE"]
            .into_iter()
            .map(|k| (k, std::env::var(k).ok()))
            .collect();
        let (env_domain, env_localhost) = Ros2Config::discovery_from_env(&vars)?;
        Ok(Ros2Config {
            domain_id: self.ros_domain_id.or(env_domain).unwrap_or(0),
            localhost_only: self.ros_localhost_only || env_localhost,
            pose_topic: self.ros_pose_topic.clone(),
            pose_type: self.ros_pose_type,
            frame: self.ros_frame.clone(),
            speed: self.ros_speed,
            pose_qos: self.ros_pose_qos,
            drive_topic: self.ros_drive_topic.clone(),
            drive_frame: self.ros_drive_frame.clone(),
            drive_qos: self.ros_drive_qos,
            obstacles_topic: self.ros_obstacles_topic.clone(),
            status_topic: self.ros_status_topic.clone(),
            pose_timeout,
            ..Ros2Config::new(vehicle)
        })
    }
}

enum PoseSub {
    Odometry(Subscription<msg::Odometry>),
    PoseStamped(Subscription<msg::PoseStamped>),
    PoseWithCovarianceStamped(Subscription<msg::PoseWithCovarianceStamped>),
}

/// A pose as received: header, pose, twist speed (Odometry).
type Received = (msg::Header, msg::Pose, Option<f64>);

impl PoseSub {
    /// The next waiting message; Err: one that did not decode (dropped).
    fn take(&self) -> Result<Option<Received>, String> {
        let e = |e: ros2_client::ReadError| e.to_string();
        Ok(match self {
            PoseSub::Odometry(s) => s.take().map_err(e)?.map(|(m, _)| (m.header, m.pose.pose, Some(m.twist.twist.linear.x))),
            PoseSub::PoseStamped(s) => s.take().map_err(e)?.map(|(m, _)| (m.header, m.pose, None)),
            PoseSub::PoseWithCovarianceStamped(s) => s.take().map_err(e)?.map(|(m, _)| (m.header, m.pose.pose, None)),
        })
    }
}

/// At most this many messages are read from one topic per control tick.
const MAX_TAKE_PER_TICK: usize = 256;

/// How often a kind of dropped message is logged at most.
const WARN_EVERY: Duration = Duration::from_secs(1);

/// The final zero command is sent this many times, [`FINAL_REPEAT_GAP`] apart (a best-effort
/// subscriber may lose one).
const FINAL_REPEATS: usize = 3;
const FINAL_REPEAT_GAP: Duration = Duration::from_millis(20);

/// The car's ROS 2 node: pose and obstacles in, commands and status out.
pub struct Ros2Link {
    cfg: Ros2Config,
    vehicle: Vehicle,
    vehicle_id: String,
    pose_sub: PoseSub,
    drive_pub: Publisher<msg::AckermannDriveStamped>,
    obstacles_sub: Option<Subscription<String>>,
    status_pub: Publisher<String>,
    /// The newest valid pose, when it arrived, and its header stamp (s).
    latest: Option<(State, Instant, f64)>,
    last_steer: f64,
    warned_at: Option<Instant>,
    dropped: u64,
    // Declared last: dropped after the endpoints (RustDDS tells its peers it leaves).
    _node: Node,
    _context: Context,
}

fn qos(r: QosReliability) -> QosProfile {
    let base = QosProfile::subscription_default().history(History::KeepLast { depth: 10 });
    match r {
        QosReliability::BestEffort => base.reliability(Reliability::BestEffort),
        QosReliability::Reliable => base.reliability(Reliability::Reliable { when_full: WhenFull::DEFAULT }),
    }
}

fn name(topic: &str) -> Result<Name, RunError> {
    let n = Name::parse(topic).map_err(|e| RunError::Ros2(format!("topic name '{topic}': {e:?}")))?;
    if !topic.starts_with('/') {
        return Err(RunError::Ros2(format!("topic name '{topic}' must be absolute (start with /)")));
    }
    Ok(n)
}

impl Ros2Link {
    /// Joins the DDS domain and creates the node's endpoints.
    pub fn open(cfg: Ros2Config, vehicle: Vehicle, vehicle_id: &str) -> Result<Self, RunError> {
        cfg.check()?;
        let err = |what: &str| {
            let what = what.to_string();
            move |e: ros2_client::CreateError| RunError::Ros2(format!("{what}: {e}"))
        };
        let mut builder = DomainParticipantBuilder::new(cfg.domain_id);
        if cfg.localhost_only {
            builder = builder.with_only_networks([IpAddr::V4(Ipv4Addr::LOCALHOST)]);
        }
        let participant = builder.build().map_err(|e| RunError::Ros2(format!("cannot join DDS domain {}: {e}", cfg.domain_id)))?;
        let context = Context::from_domain_participant(participant).map_err(err("ROS 2 context"))?;
        let node_name = NodeName::new("/", &cfg.node_name).map_err(|e| RunError::Ros2(format!("node name '{}': {e:?}", cfg.node_name)))?;
        let mut node = context.new_node(node_name, NodeOptions::new()).map_err(|e| RunError::Ros2(format!("ROS 2 node: {e:?}")))?;
        let pose_qos = qos(cfg.pose_qos);
        let pose_name = name(&cfg.pose_topic)?;
        let topic = |node: &mut Node, n: &Name, pkg: &str, ty: &str, q: &QosProfile| {
            node.create_topic(n, MessageTypeName::new(pkg, ty), q).map_err(err(&format!("topic {}", n)))
        };
        let pose_sub = match cfg.pose_type {
            PoseType::Odometry => {
                let t = topic(&mut node, &pose_name, "nav_msgs", "Odometry", &pose_qos)?;
                PoseSub::Odometry(node.create_subscription(&t, Some(pose_qos)).map_err(err("pose subscription"))?)
            }
            PoseType::PoseStamped => {
                let t = topic(&mut node, &pose_name, "geometry_msgs", "PoseStamped", &pose_qos)?;
                PoseSub::PoseStamped(node.create_subscription(&t, Some(pose_qos)).map_err(err("pose subscription"))?)
            }
            PoseType::PoseWithCovarianceStamped => {
                let t = topic(&mut node, &pose_name, "geometry_msgs", "PoseWithCovarianceStamped", &pose_qos)?;
                PoseSub::PoseWithCovarianceStamped(node.create_subscription(&t, Some(pose_qos)).map_err(err("pose subscription"))?)
            }
        };
        let drive_qos = qos(cfg.drive_qos);
        let t = topic(&mut node, &name(&cfg.drive_topic)?, "ackermann_msgs", "AckermannDriveStamped", &drive_qos)?;
        let drive_pub = node.create_publisher(&t, Some(drive_qos)).map_err(err("drive publisher"))?;
        let obstacles_sub = match &cfg.obstacles_topic {
            Some(o) => {
                let q = qos(QosReliability::BestEffort);
                let t = topic(&mut node, &name(o)?, "std_msgs", "String", &q)?;
                Some(node.create_subscription(&t, Some(q)).map_err(err("obstacles subscription"))?)
            }
            None => None,
        };
        let status_qos = qos(QosReliability::Reliable).durability(Durability::TransientLocal).history(History::KeepLast { depth: 1 });
        let t = topic(&mut node, &name(&cfg.status_topic)?, "std_msgs", "String", &status_qos)?;
        let status_pub = node.create_publisher(&t, Some(status_qos)).map_err(err("status publisher"))?;
        info!(
            domain_id = cfg.domain_id,
            localhost_only = cfg.localhost_only,
            pose = %cfg.pose_topic,
            pose_type = ?cfg.pose_type,
            drive = %cfg.drive_topic,
            obstacles = cfg.obstacles_topic.as_deref().unwrap_or("-"),
            status = %cfg.status_topic,
            "ROS 2 node up"
        );
        Ok(Ros2Link {
            cfg,
            vehicle,
            vehicle_id: vehicle_id.into(),
            pose_sub,
            drive_pub,
            obstacles_sub,
            status_pub,
            latest: None,
            last_steer: 0.0,
            warned_at: None,
            dropped: 0,
            _node: node,
            _context: context,
        })
    }

    pub fn vehicle(&self) -> &Vehicle {
        &self.vehicle
    }

    pub fn last_steer(&self) -> f64 {
        self.last_steer
    }

    pub fn has_obstacle_topic(&self) -> bool {
        self.obstacles_sub.is_some()
    }

    /// Logs a dropped message, at most once per [`WARN_EVERY`].
    fn dropped(&mut self, what: &str, reason: &str) {
        self.dropped += 1;
        if self.warned_at.is_none_or(|t| t.elapsed() >= WARN_EVERY) {
            self.warned_at = Some(Instant::now());
            warn!(topic = what, reason, dropped = self.dropped, "ROS 2 message dropped");
        }
    }

    /// Reads every waiting pose message; the newest valid pose, if it is fresher than the pose
    /// timeout.
    pub fn poll_pose(&mut self) -> Option<State> {
        for _ in 0..MAX_TAKE_PER_TICK {
            match self.pose_sub.take() {
                Ok(Some((header, pose, twist))) => {
                    let prev = self.latest;
                    match check_pose(&self.cfg, &header, &pose, twist, prev, Instant::now()) {
                        Ok(s) => self.latest = Some((s, Instant::now(), header.stamp.secs())),
                        Err(e) => {
                            let topic = self.cfg.pose_topic.clone();
                            self.dropped(&topic, &e);
                        }
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    let topic = self.cfg.pose_topic.clone();
                    self.dropped(&topic, &e);
                    break;
                }
            }
        }
        self.latest.filter(|(_, at, _)| at.elapsed() <= self.cfg.pose_timeout).map(|(s, _, _)| s)
    }

    /// Reads every waiting obstacle message; the valid ones for this vehicle, oldest first.
    pub fn poll_obstacles(&mut self) -> Vec<ObstaclesMsg> {
        let mut out = vec![];
        let Some(sub) = &self.obstacles_sub else { return out };
        let mut bad = vec![];
        for _ in 0..MAX_TAKE_PER_TICK {
            match sub.take() {
                Ok(Some((text, _))) => match wire::decode::<ObstaclesMsg>(text.as_bytes())
                    .and_then(|m| wire::check_same_vehicle(&self.vehicle_id, &m.vehicle).map(|_| m))
                {
                    Ok(m) => out.push(m),
                    Err(e) => bad.push(e.to_string()),
                },
                Ok(None) => break,
                Err(e) => {
                    bad.push(e.to_string());
                    break;
                }
            }
        }
        let topic = self.cfg.obstacles_topic.clone().unwrap_or_default();
        for b in bad {
            self.dropped(&topic, &b);
        }
        out
    }

    /// Publishes the command (speed 0 with `stop`; steering held when it is not finite).
    pub fn send_command(&mut self, cmd: Command, stop: Option<&str>) {
        let steer = if cmd.steer.is_finite() { cmd.steer } else { self.last_steer };
        self.last_steer = steer;
        let speed = if stop.is_some() || !cmd.speed.is_finite() { 0.0 } else { cmd.speed };
        let m = drive_msg(&self.cfg.drive_frame, speed, steer, wire::now_stamp());
        if let Err(e) = self.drive_pub.publish(m) {
            let topic = self.cfg.drive_topic.clone();
            self.dropped(&topic, &format!("cannot publish the command: {e}"));
        }
    }

    /// The last command of a run: speed 0, steering held, sent [`FINAL_REPEATS`] times.
    pub fn send_final(&mut self, steer: f64, reason: &str) {
        for i in 0..FINAL_REPEATS {
            if i > 0 {
                std::thread::sleep(FINAL_REPEAT_GAP);
            }
            self.send_command(Command { speed: 0.0, steer }, Some(reason));
        }
    }

    /// Publishes the car's status (the JSON `StatusMsg`).
    pub fn send_status(&mut self, json: &[u8]) {
        let text = String::from_utf8_lossy(json).into_owned();
        if let Err(e) = self.status_pub.publish(text) {
            let topic = self.cfg.status_topic.clone();
            self.dropped(&topic, &format!("cannot publish the status: {e}"));
        }
    }
}

/// The command message.
pub fn drive_msg(frame: &str, speed: f64, steer: f64, stamp: f64) -> msg::AckermannDriveStamped {
    msg::AckermannDriveStamped {
        header: msg::Header { stamp: msg::Time::from_secs(stamp), frame_id: frame.into() },
        drive: msg::AckermannDrive { steering_angle: steer as f32, speed: speed as f32, ..Default::default() },
    }
}

/// Checks a received pose and makes the car's state of it: the frame, finite numbers within the
/// wire's limits, a quaternion of about unit length; the speed from the twist or from `prev`
/// (the last valid pose, when it arrived, its header stamp). Err: why it is dropped.
pub fn check_pose(
    cfg: &Ros2Config,
    header: &msg::Header,
    pose: &msg::Pose,
    twist: Option<f64>,
    prev: Option<(State, Instant, f64)>,
    now: Instant,
) -> Result<State, String> {
    if !cfg.frame.is_empty() && !header.frame_id.is_empty() && header.frame_id.trim_start_matches('/') != cfg.frame.trim_start_matches('/') {
        return Err(format!("pose in frame '{}', expected '{}'", header.frame_id, cfg.frame));
    }
    let p = pose.position;
    for (n, v) in [("x", p.x), ("y", p.y), ("z", p.z)] {
        if !v.is_finite() || v.abs() > wire::MAX_COORD {
            return Err(format!("position {n} = {v} is not a finite number within ±{}", wire::MAX_COORD));
        }
    }
    let q = pose.orientation;
    let norm = q.norm();
    if !norm.is_finite() || (norm - 1.0).abs() > 0.1 {
        return Err(format!("orientation quaternion of length {norm}, not about 1"));
    }
    let yaw = wrap_angle(q.yaw());
    let speed = match (cfg.speed, twist) {
        (SpeedSource::Twist, Some(v)) => v,
        (SpeedSource::Twist, None) => return Err("no twist in the pose message".into()),
        (SpeedSource::Poses, _) => match prev {
            Some((s, at, stamp)) => {
                // The header stamps' difference where they advance plausibly, else the arrival times'.
                let dt_stamp = header.stamp.secs() - stamp;
                let dt = if dt_stamp > 1e-4 && dt_stamp < 1.0 { dt_stamp } else { now.saturating_duration_since(at).as_secs_f64() };
                if dt > 1e-4 && dt < 1.0 {
                    let along = (p.x - s.x) * yaw.cos() + (p.y - s.y) * yaw.sin();
                    // A light low-pass: half the new difference, half the last estimate.
                    0.5 * along / dt + 0.5 * s.v
                } else {
                    s.v
                }
            }
            None => 0.0,
        },
    };
    if !speed.is_finite() || speed.abs() > wire::MAX_SPEED {
        return Err(format!("speed {speed} is not a finite number within ±{}", wire::MAX_SPEED));
    }
    Ok(State::new(p.x, p.y, yaw, speed))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(frame: &str, t: f64) -> msg::Header {
        msg::Header { stamp: msg::Time::from_secs(t), frame_id: frame.into() }
    }

    fn pose(x: f64, y: f64, yaw: f64) -> msg::Pose {
        msg::Pose { position: msg::Point { x, y, z: 0.0 }, orientation: msg::Quaternion::from_yaw(yaw) }
    }

    #[test]
    fn a_pose_is_checked_and_its_speed_comes_from_the_poses_or_the_twist() {
        let cfg = Ros2Config::new("car1");
        let now = Instant::now();
        let s = check_pose(&cfg, &header("map", 100.0), &pose(1.0, 2.0, 3.0), None, None, now).unwrap();
        assert_eq!((s.x, s.y, s.v), (1.0, 2.0, 0.0));
        assert!((s.yaw - 3.0).abs() < 1e-12);
        // 0.1 m ahead along the heading in 0.05 s (header stamps): 2 m/s, low-passed with 0.
        let s0 = State::new(0.0, 0.0, 0.0, 0.0);
        let s = check_pose(&cfg, &header("map", 100.05), &pose(0.1, 0.0, 0.0), None, Some((s0, now, 100.0)), now).unwrap();
        assert!((s.v - 1.0).abs() < 1e-6, "{}", s.v);
        // Backwards: negative.
        let s = check_pose(&cfg, &header("/map", 100.05), &pose(-0.1, 0.0, 0.0), None, Some((s0, now, 100.0)), now).unwrap();
        assert!(s.v < 0.0);
        let twist = Ros2Config { speed: SpeedSource::Twist, ..cfg.clone() };
        assert_eq!(check_pose(&twist, &header("", 0.0), &pose(0.0, 0.0, 0.0), Some(0.7), None, now).unwrap().v, 0.7);
        assert!(check_pose(&twist, &header("", 0.0), &pose(0.0, 0.0, 0.0), None, None, now).is_err());
        // Dropped: another frame, NaN, far off, a zero quaternion, an absurd twist.
        assert!(check_pose(&cfg, &header("odom", 0.0), &pose(0.0, 0.0, 0.0), None, None, now).unwrap_err().contains("frame"));
        assert!(check_pose(&cfg, &header("map", 0.0), &pose(f64::NAN, 0.0, 0.0), None, None, now).is_err());
        assert!(check_pose(&cfg, &header("map", 0.0), &pose(1e9, 0.0, 0.0), None, None, now).is_err());
        let mut p = pose(0.0, 0.0, 0.0);
        p.orientation = msg::Quaternion { x: 0.0, y: 0.0, z: 0.0, w: 0.0 };
        assert!(check_pose(&cfg, &header("map", 0.0), &p, None, None, now).unwrap_err().contains("quaternion"));
        assert!(check_pose(&twist, &header("map", 0.0), &pose(0.0, 0.0, 0.0), Some(f64::INFINITY), None, now).is_err());
        assert!(check_pose(&twist, &header("map", 0.0), &pose(0.0, 0.0, 0.0), Some(1e6), None, now).is_err());
    }

    #[test]
    fn discovery_settings_come_from_the_ros_environment() {
        let env = |d: Option<&str>, l: Option<&str>, r: Option<&str>| {
            Ros2Config::discovery_from_env(&[
                ("ROS_DOMAIN_ID", d.map(String::from)),
                ("ROS_LOCALHOST_ONLY", l.map(String::from)),
                ("ROS_AUTOMATIC_DISCOVERY_RANGE", r.map(String::from)),
            ])
        };
        assert_eq!(env(None, None, None).unwrap(), (None, false));
        assert_eq!(env(Some("42"), Some("1"), None).unwrap(), (Some(42), true));
        assert_eq!(env(Some(""), Some("0"), Some("localhost")).unwrap(), (None, true));
        assert!(env(Some("233"), None, None).is_err());
        assert!(env(Some("x"), None, None).is_err());
        assert!(Ros2Config { domain_id: 233, ..Ros2Config::new("c") }.check().is_err());
        assert!(Ros2Config { speed: SpeedSource::Twist, pose_type: PoseType::PoseStamped, ..Ros2Config::new("c") }.check().is_err());
    }

    #[test]
    fn the_messages_have_the_cdr_layout_of_their_ros_definitions() {
        // AckermannDriveStamped: header (sec i32, nanosec u32, frame_id string) then five f32.
        let m = drive_msg("base_link", 1.5, -0.25, 12.5);
        let bytes = ros2_client::dds::rustdds::cdr_encoding::to_vec::<_, byteorder::LittleEndian>(&m).unwrap();
        // 4 + 4 + (4 + 10 incl. NUL) + 2 padding + 5 * 4.
        assert_eq!(bytes.len(), 4 + 4 + 4 + 10 + 2 + 20);
        assert_eq!(&bytes[0..4], &12i32.to_le_bytes());
        assert_eq!(&bytes[4..8], &500_000_000u32.to_le_bytes());
        assert_eq!(&bytes[12..21], b"base_link");
        assert_eq!(&bytes[32..36], &1.5f32.to_le_bytes());
        assert_eq!(&bytes[24..28], &(-0.25f32).to_le_bytes());
        let back: msg::AckermannDriveStamped = ros2_client::dds::rustdds::cdr_encoding::from_bytes::<_, byteorder::LittleEndian>(&bytes).unwrap().0;
        assert_eq!(back, m);
        // Odometry: the covariances are fixed arrays of 36 (no length prefix).
        let o = msg::Odometry::default();
        let bytes = ros2_client::dds::rustdds::cdr_encoding::to_vec::<_, byteorder::LittleEndian>(&o).unwrap();
        // header 4+4+4+1 (+3 pad) + child 4+1 (+3 pad to 8) + pose 7*8 + 36*8 + twist 6*8 + 36*8.
        assert_eq!(bytes.len(), 16 + 8 + 56 + 288 + 48 + 288);
        let back: msg::Odometry = ros2_client::dds::rustdds::cdr_encoding::from_bytes::<_, byteorder::LittleEndian>(&bytes).unwrap().0;
        assert_eq!(back, o);
    }
}
