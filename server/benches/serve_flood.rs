//! A genuine car's plan latency while a flood of requests spread over many vehicle ids hits the
//! planning service (`cargo bench -p rstp-server --bench serve_flood`).
//!
//! Starts mosquitto on 127.0.0.1 (a free port, `set_tcp_nodelay true`) and the real binary,
//! `rstp-server serve --planner hybrid-astar --scene scenes/ss.toml` (the release build, or
//! `RSTP_SERVER_BIN`; build it first with `cargo build --release -p rstp-server`). One client
//! floods: `RSTP_FLOOD_N` requests (default 2000) evenly over `RSTP_FLOOD_S` seconds (20) from
//! `RSTP_FLOOD_IDS` vehicle ids (200), each from SS's start, stamped when sent (fresh). One
//! second in, the car `car` asks like `rstp-onboard run` does, every 0.2 s, until the flood
//! ends. Extra server flags: `RSTP_FLOOD_ARGS` (split on spaces, e.g. `--queue-limit 256`); the
//! planner: `RSTP_FLOOD_PLANNER` (default hybrid-astar, 10–100 ms a plan; `rstp` plans up to the
//! 250 ms budget with the bundles in models/, an expensive flood).
//!
//! Prints, for the car: the time from its first request to its first plan, and its **plan
//! latency** p50 / p99 / max: for each request, the time until a plan answering it or a later
//! request of the car arrives (what the car waits for a fresh plan; a request superseded by a
//! newer one is answered by the newer one's plan); the car goes on asking for 2 s after the
//! flood, and a request that no plan answered by then counts as infinitely late ("never"). Then the server's statistics line.
//! Everything stops by itself: the flood after its duration, the car with it, the server
//! (SIGTERM, then SIGKILL) and the broker on exit.

use rstp_proto::wire::{self, Channel, PlanMsg, PlanRequest, WirePose};
use rstp_proto::Scene;
use rumqttc::v5::mqttbytes::v5::Packet;
use rumqttc::v5::mqttbytes::QoS;
use rumqttc::v5::{Client, Event};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn env_or<T: std::str::FromStr>(name: &str, default: T) -> T {
    std::env::var(name).ok().and_then(|s| s.parse().ok()).unwrap_or(default)
}

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn free_port() -> anyhow::Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?.local_addr()?.port())
}

fn wait_port(port: u16, what: &str) -> anyhow::Result<()> {
    let until = Instant::now() + Duration::from_secs(5);
    while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
        anyhow::ensure!(Instant::now() < until, "{what} did not start");
        std::thread::sleep(Duration::from_millis(20));
    }
    Ok(())
}

/// The plans a client received, with their arrival times.
type Plans = std::sync::mpsc::Receiver<(Instant, PlanMsg)>;

/// A connected client with its connection drained on a thread (until the flag is set); the
/// plans it receives come out of the receiver.
fn client(id: &str, port: u16, subscribe: Option<String>) -> anyhow::Result<(Client, Plans, Arc<AtomicBool>)> {
    let url = wire::BrokerUrl { host: "127.0.0.1".into(), port, tls: false };
    let o = rstp_onboard::mqtt::client_options(id.to_string(), &url, 60, 5, None);
    let (client, mut conn) = Client::new(o, 1024);
    let (tx, rx) = std::sync::mpsc::channel();
    let (ready_tx, ready_rx) = std::sync::mpsc::channel();
    let stop = Arc::new(AtomicBool::new(false));
    let (c, s) = (client.clone(), stop.clone());
    std::thread::spawn(move || {
        let mut ready = Some(ready_tx);
        while !s.load(Ordering::Relaxed) {
            match conn.recv_timeout(Duration::from_millis(100)) {
                Ok(Ok(Event::Incoming(Packet::ConnAck(_)))) => match &subscribe {
                    Some(t) => {
                        let _ = c.subscribe(t.clone(), QoS::AtLeastOnce);
                    }
                    None => {
                        if let Some(r) = ready.take() {
                            let _ = r.send(());
                        }
                    }
                },
                Ok(Ok(Event::Incoming(Packet::SubAck(_)))) => {
                    if let Some(r) = ready.take() {
                        let _ = r.send(());
                    }
                }
                Ok(Ok(Event::Incoming(Packet::Publish(p)))) => {
                    if let Ok(m) = wire::decode::<PlanMsg>(&p.payload) {
                        let _ = tx.send((Instant::now(), m));
                    }
                }
                Ok(Ok(_)) | Err(_) => {}
                Ok(Err(_)) => std::thread::sleep(Duration::from_millis(50)),
            }
        }
    });
    ready_rx.recv_timeout(Duration::from_secs(5)).map_err(|_| anyhow::anyhow!("client {id} did not connect"))?;
    Ok((client, rx, stop))
}

fn fmt_ms(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.0} ms")
    } else {
        "never".into()
    }
}

/// Nearest-rank percentile (infinite values sort last).
fn pct(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let k = ((p / 100.0 * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
    sorted[k - 1]
}

fn main() -> anyhow::Result<()> {
    let ids: usize = env_or("RSTP_FLOOD_IDS", 200).max(1);
    let n: usize = env_or("RSTP_FLOOD_N", 2000).min(1_000_000);
    let secs: f64 = env_or("RSTP_FLOOD_S", 20.0_f64).clamp(1.0, 600.0);
    let target = std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| repo().join("target"));
    let server_bin = std::env::var_os("RSTP_SERVER_BIN").map(PathBuf::from).unwrap_or_else(|| target.join("release").join("rstp-server"));
    anyhow::ensure!(server_bin.exists(), "{} not found: cargo build --release -p rstp-server (or set RSTP_SERVER_BIN)", server_bin.display());
    let extra: Vec<String> = std::env::var("RSTP_FLOOD_ARGS").unwrap_or_default().split_whitespace().map(String::from).collect();
    let scene_path = repo().join("scenes").join("ss.toml");
    let scene = Scene::load(&scene_path)?;
    let start = scene.start.ok_or_else(|| anyhow::anyhow!("SS has no start"))?;

    let dir = tempfile::tempdir()?;
    let port = free_port()?;
    let conf = dir.path().join("mosquitto.conf");
    std::fs::write(&conf, format!("listener {port} 127.0.0.1\nallow_anonymous true\nset_tcp_nodelay true\npersistence false\nmax_queued_messages 100000\n"))?;
    let mosquitto = ["/usr/sbin/mosquitto", "/usr/bin/mosquitto"].into_iter().find(|p| Path::new(p).exists()).ok_or_else(|| anyhow::anyhow!("mosquitto is not installed"))?;
    let _broker = KillOnDrop(Command::new(mosquitto).arg("-c").arg(&conf).stdout(Stdio::null()).stderr(Stdio::null()).spawn()?);
    wait_port(port, "mosquitto")?;

    let log_path = dir.path().join("server.log");
    let planner = std::env::var("RSTP_FLOOD_PLANNER").unwrap_or_else(|_| "hybrid-astar".into());
    let mut args: Vec<String> = ["serve", "--broker", &format!("mqtt://127.0.0.1:{port}"), "--planner", &planner, "--client-id", "flood-bench-server"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    args.push("--scene".into());
    args.push(scene_path.display().to_string());
    args.extend(extra.iter().cloned());
    let mut server = KillOnDrop(
        Command::new(&server_bin)
            .args(&args)
            .current_dir(repo())
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(std::fs::File::create(&log_path)?)
            .spawn()?,
    );

    // A request of `vehicle` from SS's start, stamped now.
    let scene_name = scene.name.clone();
    let request = move |vehicle: &str, id: u64| PlanRequest {
        v: 1,
        vehicle: vehicle.into(),
        request_id: id,
        stamp: wire::now_stamp(),
        scene: scene_name.clone(),
        pose: WirePose { x: start.x, y: start.y, yaw: start.yaw, speed: 0.0 },
        start_stamp: None,
        goal: None,
        obstacles: vec![],
        composition: None,
        tracked: None,
    };

    let (car, plans, car_stop) = client("flood-bench-car", port, Some(wire::topic("car", Channel::Plan)))?;
    // The server is up when it answers the car (ids from 1_000_000 on: not counted).
    let until = Instant::now() + Duration::from_secs(30);
    let mut probe = 1_000_000;
    'up: loop {
        anyhow::ensure!(Instant::now() < until, "the server did not answer within 30 s (log: {})", std::fs::read_to_string(&log_path).unwrap_or_default());
        probe += 1;
        car.publish(wire::topic("car", Channel::Request), QoS::AtLeastOnce, false, wire::encode(&request("car", probe)))?;
        let t = Instant::now();
        while t.elapsed() < Duration::from_millis(300) {
            if plans.recv_timeout(Duration::from_millis(50)).is_ok() {
                break 'up;
            }
        }
    }
    std::thread::sleep(Duration::from_millis(500)); // the car's last answers, and the per-vehicle interval
    while plans.try_recv().is_ok() {}

    // The flood, on its own client and thread.
    let (flood, _, flood_stop) = client("flood-bench-flood", port, None)?;
    let t0 = Instant::now();
    let flood_req = request.clone();
    let flooder = std::thread::spawn(move || -> anyhow::Result<usize> {
        let mut sent = 0;
        for k in 0..n {
            let at = t0 + Duration::from_secs_f64(secs * k as f64 / n as f64);
            if let Some(d) = at.checked_duration_since(Instant::now()) {
                std::thread::sleep(d);
            }
            let v = format!("flood{:03}", k % ids);
            if flood.try_publish(wire::topic(&v, Channel::Request), QoS::AtMostOnce, false, wire::encode(&flood_req(&v, k as u64 + 1))).is_ok() {
                sent += 1;
            }
        }
        Ok(sent)
    });

    // The car: every 0.2 s from 1 s into the flood; the requests until the flood's end are
    // measured, those of the 2 s after it only answer them (a last request has no successor).
    let mut sent: Vec<(u64, Instant)> = vec![];
    let mut answers: Vec<(Instant, PlanMsg)> = vec![];
    let car_start = t0 + Duration::from_secs(1);
    let car_end = t0 + Duration::from_secs_f64(secs);
    let mut next = car_start;
    let mut id = 0;
    while Instant::now() < car_end + Duration::from_secs(2) {
        let now = Instant::now();
        if now >= next {
            id += 1;
            car.publish(wire::topic("car", Channel::Request), QoS::AtLeastOnce, false, wire::encode(&request("car", id)))?;
            if now < car_end {
                sent.push((id, Instant::now()));
            }
            next += Duration::from_millis(200);
        }
        let wait = next.max(now).saturating_duration_since(Instant::now()).clamp(Duration::from_millis(1), Duration::from_millis(50));
        if let Ok(a) = plans.recv_timeout(wait) {
            if a.1.request_id < 1_000_000 {
                answers.push(a);
            }
        }
    }
    let flood_sent = flooder.join().map_err(|_| anyhow::anyhow!("the flood thread panicked"))??;

    // Stop the server (SIGTERM: it logs its statistics), then the clients.
    let _ = Command::new("kill").arg("-TERM").arg(server.0.id().to_string()).status();
    let until = Instant::now() + Duration::from_secs(3);
    while Instant::now() < until && matches!(server.0.try_wait(), Ok(None)) {
        std::thread::sleep(Duration::from_millis(50));
    }
    car_stop.store(true, Ordering::Relaxed);
    flood_stop.store(true, Ordering::Relaxed);

    // Per request: until the first plan for it or a later request.
    let mut latency: Vec<f64> = sent
        .iter()
        .map(|(rid, at)| {
            answers
                .iter()
                .filter(|(t, m)| m.request_id >= *rid && t >= at)
                .map(|(t, _)| t.duration_since(*at).as_secs_f64() * 1e3)
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    let first = latency.first().copied().unwrap_or(f64::INFINITY);
    latency.sort_by(|a, b| a.total_cmp(b));
    let unanswered = latency.iter().filter(|x| !x.is_finite()).count();
    let last = sent.last().map_or(0, |(rid, _)| *rid);
    let answers: Vec<_> = answers.into_iter().filter(|(_, m)| m.request_id <= last).collect();
    let ok = answers.iter().filter(|(_, m)| m.status == wire::PlanStatus::Ok).count();
    let log = std::fs::read_to_string(&log_path).unwrap_or_default();
    println!(
        "flood: {flood_sent} requests in {secs:.0} s over {ids} vehicle ids (server: {} {})",
        server_bin.display(),
        args.join(" ")
    );
    println!(
        "car: {} requests at 5 Hz, {} plans for them ({ok} ok); first plan after {}; plan latency p50 {}, p99 {}, max {}; {unanswered} requests never answered",
        sent.len(),
        answers.len(),
        fmt_ms(first),
        fmt_ms(pct(&latency, 50.0)),
        fmt_ms(pct(&latency, 99.0)),
        fmt_ms(pct(&latency, 100.0)),
    );
    let warnings = log.lines().filter(|l| l.contains("WARN")).count();
    println!("server log: {} lines, {warnings} at WARN", log.lines().count());
    if let Some(l) = log.lines().find(|l| l.contains("service statistics")) {
        println!("server: {}", l.trim());
    }
    Ok(())
}
