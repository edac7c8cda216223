//! The shipped broker configuration (docs/mosquitto: mosquitto.conf and rstp.acl) against the
//! real mosquitto: a temporary copy of the configuration on a free port of 127.0.0.1, with a
//! password file made by `mosquitto_passwd -b` (owned by the `mosquitto` user when the tests
//! run as root, as docs/mosquitto/README.md says) and no persistence; nothing else is changed.
//!
//! What it must hold against a car's own credentials (car1's): no take-over of another car's
//! connection by its client id, no plan published on any plan topic, no plan read from another
//! car's topic, no last will on another car's status; and the legitimate clients (planner
//! accounts in a share group, the car, the monitor) still exchange requests, plans and status,
//! with the real binaries too.
//!
//! `RSTP_TEST_MOSQUITTO_DIR=DIR` runs the same tests against the mosquitto.conf and rstp.acl in
//! DIR instead (an older configuration, to see which assertions it fails).

use rstp_proto::wire::{self, Channel, PlanMsg, StatusMsg, VehicleState};
use rstp_tests::{bin, free_port, mosquitto_path, repo, scene, wait_for_port, Proc};
use rumqttc::v5::mqttbytes::v5::{LastWill, Packet, PubAckReason, SubscribeReasonCode};
use rumqttc::v5::mqttbytes::QoS;
use rumqttc::v5::{Client, Event};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// The accounts of the test password file (each one's password is `pw-<account>`).
const ACCOUNTS: [&str; 5] = ["planner", "planner2", "car1", "car2", "monitor"];

fn password(account: &str) -> String {
    format!("pw-{account}")
}

fn conf_dir() -> PathBuf {
    std::env::var_os("RSTP_TEST_MOSQUITTO_DIR").map(PathBuf::from).unwrap_or_else(|| repo().join("docs").join("mosquitto"))
}

/// mosquitto running the shipped configuration.
struct Broker {
    port: u16,
    _proc: Proc,
    _dir: tempfile::TempDir,
}

impl Broker {
    fn start() -> Broker {
        let src = conf_dir();
        let dir = tempfile::tempdir().expect("tempdir");
        let root = is_root();
        if root {
            // mosquitto started as root drops to the `mosquitto` user before it reads the
            // password and ACL files: that user must reach them.
            set_mode(dir.path(), 0o755);
        }
        let passwd = dir.path().join("rstp.passwd");
        for (i, a) in ACCOUNTS.iter().enumerate() {
            let mut args = vec!["-b"];
            if i == 0 {
                args.insert(0, "-c");
            }
            let pw = password(a);
            let p = passwd.display().to_string();
            args.extend([p.as_str(), a, pw.as_str()]);
            let out = std::process::Command::new("mosquitto_passwd").args(&args).output().expect("run mosquitto_passwd (Debian package mosquitto)");
            assert!(out.status.success(), "mosquitto_passwd {args:?}: {}", String::from_utf8_lossy(&out.stderr));
        }
        set_mode(&passwd, 0o600);
        if root {
            let out = std::process::Command::new("chown").args(["mosquitto:mosquitto", &passwd.display().to_string()]).output().expect("run chown");
            assert!(out.status.success(), "chown mosquitto:mosquitto: {}", String::from_utf8_lossy(&out.stderr));
        }
        let acl = dir.path().join("rstp.acl");
        std::fs::copy(src.join("rstp.acl"), &acl).expect("copy rstp.acl");
        let shipped = std::fs::read_to_string(src.join("mosquitto.conf")).expect("read mosquitto.conf");
        let port = free_port();
        let mut seen = Vec::new();
        let conf: Vec<String> = shipped
            .lines()
            .map(|l| {
                let key = l.split_whitespace().next().unwrap_or("");
                let new = match key {
                    "listener" => format!("listener {port} 127.0.0.1"),
                    "password_file" => format!("password_file {}", passwd.display()),
                    "acl_file" => format!("acl_file {}", acl.display()),
                    "persistence" => "persistence false".to_string(),
                    "persistence_location" => String::new(),
                    _ => return l.to_string(),
                };
                seen.push(key.to_string());
                new
            })
            .collect();
        for key in ["listener", "password_file", "acl_file"] {
            assert!(seen.iter().any(|k| k == key), "the shipped mosquitto.conf has no `{key}` line");
        }
        let conf_path = dir.path().join("mosquitto.conf");
        std::fs::write(&conf_path, conf.join("\n") + "\n").expect("write mosquitto.conf");
        let mut proc = Proc::spawn("mosquitto", &mosquitto_path(), &["-c".to_string(), conf_path.display().to_string()]);
        assert!(wait_for_port(port, Duration::from_secs(5)) && proc.running(), "mosquitto did not start with the shipped configuration: {}", proc.stderr());
        Broker { port, _proc: proc, _dir: dir }
    }

    fn url(&self) -> String {
        format!("mqtt://127.0.0.1:{}", self.port)
    }
}

/// Is this process root? (A file it creates is owned by uid 0.)
fn is_root() -> bool {
    use std::os::unix::fs::MetadataExt;
    let f = tempfile::NamedTempFile::new().expect("temp file");
    f.as_file().metadata().map(|m| m.uid() == 0).unwrap_or(false)
}

fn set_mode(p: &Path, mode: u32) {
    use std::os::unix::fs::PermissionsExt;
    std::fs::set_permissions(p, std::fs::Permissions::from_mode(mode)).expect("chmod");
}

/// What a test client saw.
#[derive(Default)]
struct Log {
    connacks: usize,
    /// Connection errors (a broker-side disconnect, a refused connection), as text.
    errors: Vec<String>,
    /// DISCONNECT packets from the broker (MQTT v5 reason codes).
    disconnects: Vec<String>,
    subacks: Vec<Vec<SubscribeReasonCode>>,
    pubacks: Vec<PubAckReason>,
    messages: Vec<(String, Vec<u8>)>,
}

/// An MQTT v5 client with its own event-loop thread. Dropped, it stops its loop without a
/// DISCONNECT: the broker sees the connection die (and publishes its will, if any).
struct Peer {
    client: Client,
    log: Arc<Mutex<Log>>,
    stop: Arc<AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl Log {
    /// Was `payload` received on `topic`?
    fn got(&self, topic: &str, payload: &[u8]) -> bool {
        self.messages.iter().any(|(t, p)| t == topic && p == payload)
    }
}

impl Peer {
    /// Connects as `account` with client id `id` and waits for the first CONNACK.
    fn connect(b: &Broker, id: &str, account: &str, will: Option<LastWill>) -> Peer {
        let p = Self::start(b, id, account, will);
        assert!(p.wait(Duration::from_secs(10), |l| l.connacks > 0), "{account} ({id}) did not connect: {:?}", p.log().errors);
        p
    }

    /// Starts connecting as `account` with client id `id` (and `will`), without waiting.
    fn start(b: &Broker, id: &str, account: &str, will: Option<LastWill>) -> Peer {
        let broker = wire::BrokerUrl { host: "127.0.0.1".into(), port: b.port, tls: false };
        let pw = password(account);
        let mut o = rstp_onboard::mqtt::client_options(id, &broker, 5, 5, Some((account, pw.as_str())));
        if let Some(w) = will {
            o.set_last_will(w);
        }
        let (client, mut conn) = Client::new(o, 64);
        let log: Arc<Mutex<Log>> = Default::default();
        let stop = Arc::new(AtomicBool::new(false));
        let (l, st) = (log.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            while !st.load(Ordering::Relaxed) {
                let ev = conn.recv_timeout(Duration::from_millis(20));
                let mut g = l.lock().unwrap_or_else(|e| e.into_inner());
                match ev {
                    Ok(Ok(Event::Incoming(Packet::ConnAck(_)))) => g.connacks += 1,
                    Ok(Ok(Event::Incoming(Packet::Disconnect(d)))) => g.disconnects.push(format!("{:?}", d.reason_code)),
                    Ok(Ok(Event::Incoming(Packet::SubAck(s)))) => g.subacks.push(s.return_codes),
                    Ok(Ok(Event::Incoming(Packet::PubAck(a)))) => g.pubacks.push(a.reason),
                    Ok(Ok(Event::Incoming(Packet::Publish(p)))) => g.messages.push((String::from_utf8_lossy(&p.topic).into_owned(), p.payload.to_vec())),
                    Ok(Ok(_)) => {}
                    Ok(Err(e)) => {
                        g.errors.push(e.to_string());
                        drop(g);
                        // rumqttc reconnects on the next poll.
                        std::thread::sleep(Duration::from_millis(50));
                    }
                    Err(rumqttc::v5::RecvTimeoutError::Timeout) => {}
                    Err(rumqttc::v5::RecvTimeoutError::Disconnected) => break,
                }
            }
        });
        Peer { client, log, stop, thread: Some(thread) }
    }

    fn log(&self) -> std::sync::MutexGuard<'_, Log> {
        self.log.lock().unwrap_or_else(|e| e.into_inner())
    }

    fn wait(&self, timeout: Duration, pred: impl Fn(&Log) -> bool) -> bool {
        let until = Instant::now() + timeout;
        loop {
            if pred(&self.log()) {
                return true;
            }
            if Instant::now() >= until {
                return false;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Subscribes (QoS 1) and returns the broker's reason code.
    fn subscribe(&self, filter: &str) -> SubscribeReasonCode {
        let n = self.log().subacks.len();
        self.client.subscribe(filter, QoS::AtLeastOnce).expect("subscribe");
        assert!(self.wait(Duration::from_secs(5), |l| l.subacks.len() > n), "no SUBACK for {filter}");
        self.log().subacks[n][0]
    }

    /// Publishes (QoS 1) and returns the broker's PUBACK reason.
    fn publish(&self, topic: &str, payload: &[u8]) -> PubAckReason {
        let n = self.log().pubacks.len();
        self.client.publish(topic, QoS::AtLeastOnce, false, payload.to_vec()).expect("publish");
        assert!(self.wait(Duration::from_secs(5), |l| l.pubacks.len() > n), "no PUBACK for {topic}");
        self.log().pubacks[n]
    }

    /// Payloads received on `topic`.
    fn on(&self, topic: &str) -> Vec<Vec<u8>> {
        self.log().messages.iter().filter(|(t, _)| t == topic).map(|(_, p)| p.clone()).collect()
    }

    fn got(&self, topic: &str, payload: &[u8]) -> bool {
        self.log().got(topic, payload)
    }

    /// The connection's history, for a failure message (one lock: `log()` is not reentrant).
    fn why(&self) -> String {
        let l = self.log();
        format!("{} CONNACK(s), errors {:?}, DISCONNECTs {:?}", l.connacks, l.errors, l.disconnects)
    }

    /// Connection lost or taken over, or a reconnection since the first connect.
    fn dropped(&self) -> bool {
        let l = self.log();
        !l.errors.is_empty() || !l.disconnects.is_empty() || l.connacks > 1
    }
}

impl Drop for Peer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn plan_topic(car: &str) -> String {
    wire::topic(car, Channel::Plan)
}

#[test]
fn another_account_cannot_take_over_a_cars_connection() {
    let b = Broker::start();
    // car2 as the car binary connects: its own account, a client id of its choosing.
    let car2_id = "rstp-onboard-car2-4242";
    let car2 = Peer::connect(&b, car2_id, "car2", None);
    car2.subscribe(&plan_topic("car2"));
    // car1's credentials, with car2's client id (the one car2 sent, and its account name).
    for id in [car2_id, "car2"] {
        let rogue = Peer::start(&b, id, "car1", None);
        let connected = rogue.wait(Duration::from_secs(5), |l| l.connacks > 0);
        std::thread::sleep(Duration::from_millis(500));
        assert!(
            !car2.dropped(),
            "car1's account connecting with client id {id:?} (connected: {connected}) disconnected car2: {}",
            car2.why()
        );
        drop(rogue);
    }
    // car2's connection still carries its plans.
    let planner = Peer::connect(&b, "rstp-server-a", "planner", None);
    assert_eq!(planner.publish(&plan_topic("car2"), b"plan for car2"), PubAckReason::Success);
    assert!(car2.wait(Duration::from_secs(5), |l| l.got(&plan_topic("car2"), b"plan for car2")), "car2 no longer receives its plans");
    assert!(!car2.dropped(), "car2 was disconnected: {}", car2.why());
}

#[test]
fn a_car_cannot_publish_plans() {
    let b = Broker::start();
    let monitor = Peer::connect(&b, "dashboard", "monitor", None);
    assert!(matches!(monitor.subscribe("rstp/v1/+/plan"), SubscribeReasonCode::Success(_)));
    let car2 = Peer::connect(&b, "rstp-onboard-car2", "car2", None);
    car2.subscribe(&plan_topic("car2"));
    let car1 = Peer::connect(&b, "rstp-onboard-car1", "car1", None);
    car1.subscribe(&plan_topic("car1"));
    // Under MQTT v5, mosquitto answers a refused QoS 1 publish with PUBACK "not authorized".
    let own = car1.publish(&plan_topic("car1"), b"rogue plan");
    let other = car1.publish(&plan_topic("car2"), b"rogue plan");
    // A genuine plan after them: once it is there, the rogue ones would have been too.
    let planner = Peer::connect(&b, "rstp-server-a", "planner", None);
    assert_eq!(planner.publish(&plan_topic("car2"), b"genuine plan"), PubAckReason::Success);
    assert!(monitor.wait(Duration::from_secs(5), |l| l.got(&plan_topic("car2"), b"genuine plan")), "the monitor saw no plan");
    assert!(car2.wait(Duration::from_secs(5), |l| l.got(&plan_topic("car2"), b"genuine plan")), "car2 saw no plan");
    let rogue: Vec<String> = monitor.log().messages.iter().filter(|(_, p)| p == b"rogue plan").map(|(t, _)| t.clone()).collect();
    assert!(rogue.is_empty(), "car1's account published plans on {rogue:?} (PUBACK {own:?}, {other:?})");
    assert!(car1.on(&plan_topic("car1")).is_empty() && !car2.got(&plan_topic("car2"), b"rogue plan"), "a car received car1's rogue plan");
    assert_eq!((own, other), (PubAckReason::NotAuthorized, PubAckReason::NotAuthorized));
}

#[test]
fn a_car_cannot_read_another_cars_plans_and_its_subscription_is_acknowledged() {
    let b = Broker::start();
    let car1 = Peer::connect(&b, "rstp-onboard-car1", "car1", None);
    // mosquitto 2.0 grants these subscriptions (SUBACK success, QoS 1) and then delivers
    // nothing the account may not read: the read check is per message, at delivery.
    let direct = car1.subscribe(&plan_topic("car2"));
    let wildcard = car1.subscribe("rstp/v1/+/plan");
    let car2 = Peer::connect(&b, "rstp-onboard-car2", "car2", None);
    car2.subscribe(&plan_topic("car2"));
    let planner = Peer::connect(&b, "rstp-server-a", "planner", None);
    assert_eq!(planner.publish(&plan_topic("car2"), b"plan for car2"), PubAckReason::Success);
    assert_eq!(planner.publish(&plan_topic("car1"), b"plan for car1"), PubAckReason::Success);
    assert!(car2.wait(Duration::from_secs(5), |l| l.got(&plan_topic("car2"), b"plan for car2")), "car2 saw no plan");
    assert!(car1.wait(Duration::from_secs(5), |l| l.got(&plan_topic("car1"), b"plan for car1")), "car1 saw not even its own plan");
    assert!(car1.on(&plan_topic("car2")).is_empty(), "car1 read car2's plan");
    assert_eq!(
        (direct, wildcard),
        (SubscribeReasonCode::Success(QoS::AtLeastOnce), SubscribeReasonCode::Success(QoS::AtLeastOnce)),
        "mosquitto's answer to a foreign subscription changed: update docs/mosquitto/README.md"
    );
    // Nor may a car subscribe to another car's requests or poses and read them.
    car1.subscribe("rstp/v1/car2/#");
    let car2_request = wire::topic("car2", Channel::Request);
    assert_eq!(car2.publish(&car2_request, b"request of car2"), PubAckReason::Success);
    assert_eq!(planner.publish(&plan_topic("car2"), b"second plan for car2"), PubAckReason::Success);
    assert!(car2.wait(Duration::from_secs(5), |l| l.got(&plan_topic("car2"), b"second plan for car2")), "car2 saw no second plan");
    assert!(car1.log().messages.iter().all(|(t, _)| !t.starts_with("rstp/v1/car2/")), "car1 read car2's topics");
}

#[test]
fn a_cars_last_will_works_on_its_own_status_only() {
    let b = Broker::start();
    let monitor = Peer::connect(&b, "dashboard", "monitor", None);
    monitor.subscribe("rstp/v1/+/status");
    let will = |car: &str| LastWill::new(wire::topic(car, Channel::Status), format!("{car} offline").into_bytes(), QoS::AtLeastOnce, true, None);
    // car1 with its own will, as the car binary: its connection dies, the broker publishes it.
    let car1 = Peer::connect(&b, "rstp-onboard-car1", "car1", Some(will("car1")));
    assert_eq!(car1.publish(&wire::topic("car1", Channel::Status), b"car1 online"), PubAckReason::Success);
    drop(car1);
    let status1 = wire::topic("car1", Channel::Status);
    assert!(monitor.wait(Duration::from_secs(5), |l| l.got(&status1, b"car1 offline")), "car1's last will was not published: {:?}", monitor.on(&status1));
    // The retained will is there for a late subscriber.
    let late = Peer::connect(&b, "rstp-server-a", "planner", None);
    late.subscribe(&status1);
    assert!(late.wait(Duration::from_secs(5), |l| l.got(&status1, b"car1 offline")), "car1's retained status is not retained");
    // car1's account with a will on car2's status: mosquitto 2.0.11 accepts the connection, and
    // when it dies the will is checked against the ACL like any publish and dropped.
    let rogue = Peer::start(&b, "rstp-onboard-car1", "car1", Some(will("car2")));
    let connected = rogue.wait(Duration::from_secs(5), |l| l.connacks > 0 || !l.errors.is_empty());
    assert!(connected, "no answer to a connection with a will on another car's status");
    eprintln!("a will on car2's status: {}", rogue.why());
    drop(rogue);
    // The marker: a status car2 itself publishes after the rogue connection died.
    let car2 = Peer::connect(&b, "rstp-onboard-car2", "car2", None);
    assert_eq!(car2.publish(&wire::topic("car2", Channel::Status), b"car2 online"), PubAckReason::Success);
    let status2 = wire::topic("car2", Channel::Status);
    assert!(monitor.wait(Duration::from_secs(5), |l| l.got(&status2, b"car2 online")), "car2's own status did not arrive");
    assert!(!monitor.got(&status2, b"car2 offline"), "car1's account published car2's status as its will: {:?}", monitor.on(&status2));
}

#[test]
fn two_planner_accounts_share_the_requests_and_answer_the_car() {
    let b = Broker::start();
    let filter = wire::shared("planners", &wire::all_vehicles(Channel::Request));
    let a = Peer::connect(&b, "rstp-server-a", "planner", None);
    let c = Peer::connect(&b, "rstp-server-b", "planner2", None);
    assert!(matches!(a.subscribe(&filter), SubscribeReasonCode::Success(_)));
    assert!(matches!(c.subscribe(&filter), SubscribeReasonCode::Success(_)));
    let car2 = Peer::connect(&b, "rstp-onboard-car2", "car2", None);
    car2.subscribe(&plan_topic("car2"));
    let request = wire::topic("car2", Channel::Request);
    for i in 0..6 {
        assert_eq!(car2.publish(&request, format!("request {i}").as_bytes()), PubAckReason::Success);
    }
    let total = |p: &Peer| p.on(&request).len();
    let until = Instant::now() + Duration::from_secs(5);
    while total(&a) + total(&c) < 6 && Instant::now() < until {
        std::thread::sleep(Duration::from_millis(10));
    }
    assert!(total(&a) + total(&c) == 6, "the requests did not all arrive: {} + {}", total(&a), total(&c));
    assert!(total(&a) > 0 && total(&c) > 0, "one instance got every request: {} and {}", total(&a), total(&c));
    assert_eq!(c.publish(&plan_topic("car2"), b"plan from b"), PubAckReason::Success);
    assert!(car2.wait(Duration::from_secs(5), |l| l.got(&plan_topic("car2"), b"plan from b")), "car2 saw no plan");
    assert!(!a.dropped() && !c.dropped() && !car2.dropped(), "a connection was dropped");
}

/// The real binaries on the shipped configuration: two `rstp-server serve` instances of a share
/// group, each with its own account, and `rstp-onboard run` with car2's account drive the car to
/// the goal; a monitor sees both instances' plans and the car's retained status.
#[test]
fn the_binaries_drive_a_car_through_the_shipped_configuration() {
    let b = Broker::start();
    let monitor = Peer::connect(&b, "dashboard", "monitor", None);
    monitor.subscribe("rstp/v1/+/plan");
    monitor.subscribe("rstp/v1/+/status");
    // Built first (cargo may take minutes when the sources changed).
    let (server_bin, car_bin) = (bin("rstp-server", "rstp-server"), bin("rstp-onboard", "rstp-onboard"));
    let server = |account: &str, id: &str| {
        let args: Vec<String> = [
            "serve",
            "--broker",
            &b.url(),
            "--scene",
            &scene("ss.toml").display().to_string(),
            "--planner",
            "hybrid-astar",
            "--share-group",
            "planners",
            "--client-id",
            id,
            "--username",
            account,
            "--password",
            &password(account),
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        Proc::spawn(id, &server_bin, &args)
    };
    let _s1 = server("planner", "srv-a");
    let _s2 = server("planner2", "srv-b");
    std::thread::sleep(Duration::from_millis(500));
    let args: Vec<String> = [
        "run",
        "--broker",
        &b.url(),
        "--vehicle",
        "car2",
        "--username",
        "car2",
        "--password",
        &password("car2"),
        "--backend",
        "sim",
        "--scene",
        &scene("ss.toml").display().to_string(),
        "--timeout",
        "40",
        "--json",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let started = Instant::now();
    let mut car = Proc::spawn("rstp-onboard", &car_bin, &args);
    let (code, out) = car.wait_code(Duration::from_secs(50));
    eprintln!("the car's run took {:.1} s", started.elapsed().as_secs_f64());
    assert_eq!(code, Some(0), "the car did not reach the goal:\nstdout: {out}\nstderr: {}", car.stderr());
    let report: serde_json::Value = serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("report is not JSON ({e}): {out}"));
    assert_eq!(report["reached_goal"], serde_json::Value::Bool(true), "{report}");
    let servers: Vec<String> = monitor.on(&plan_topic("car2")).iter().filter_map(|p| wire::decode::<PlanMsg>(p).ok().map(|m| m.server)).collect();
    assert!(servers.iter().any(|s| s == "srv-a") && servers.iter().any(|s| s == "srv-b"), "both instances should have planned: {servers:?}");
    let states: Vec<VehicleState> =
        monitor.on(&wire::topic("car2", Channel::Status)).iter().filter_map(|p| wire::decode::<StatusMsg>(p).ok().map(|m| m.state)).collect();
    assert!(states.contains(&VehicleState::Driving) && states.contains(&VehicleState::Goal), "car2's status: {states:?}");
}
