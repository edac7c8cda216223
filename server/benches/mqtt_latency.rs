//! Latency of the MQTT deployment on loopback (`cargo bench -p rstp-server --bench mqtt_latency`).
//!
//! 1. **Request-to-plan round trip minus planning time**: a client publishes a plan request
//!    (QoS 1) to the planning service (Hybrid A* on SS, in this process) through the broker and
//!    waits for the plan; the overhead is the round trip minus the plan's `planning_ms` — the
//!    broker hops, JSON, the queue and the thread hand-offs. Target p99 <= 5 ms.
//! 2. **Confirmation round trip**: the same with the first plan's trajectory offered back as the
//!    tracked one (`PlanRequest::tracked`): request to confirmation, the check included (the
//!    car's plan freshness while it drives a trajectory that stays safe).
//! 3. **Control-loop jitter**: the onboard loop (`rstp_onboard::run::run_vehicle`, 50 Hz, the
//!    simulated car) driving SS through the same broker; lateness of each tick against its
//!    schedule.
//!
//! The broker is mosquitto (`set_tcp_nodelay true`) when `/usr/sbin/mosquitto` exists, else the
//! embedded rumqttd (which cannot disable Nagle on its side: expect ~40 ms there). Prints p50,
//! p99 and max. Environment: `RSTP_BENCH_N` requests (default 300).

use rstp_onboard::run::{run_vehicle, Backend, RunOptions};
use rstp_onboard::SimConfig;
use rstp_proto::wire::{self, BrokerUrl, Channel, PlanMsg, PlanRequest, WirePose};
use rstp_proto::Scene;
use rstp_server::service::serve::{self, BrokerOptions, PlannerChoice, ServeOptions};
use rumqttc::v5::mqttbytes::v5::Packet;
use rumqttc::v5::mqttbytes::QoS;
use rumqttc::v5::{Client, Event};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

struct KillOnDrop(Child);

impl Drop for KillOnDrop {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    rstp_proto::stats::percentile(v, p)
}

fn start_broker(dir: &std::path::Path) -> anyhow::Result<(u16, Option<KillOnDrop>, &'static str)> {
    let port = serve::broker::free_port()?;
    let mosquitto = ["/usr/sbin/mosquitto", "/usr/bin/mosquitto"].into_iter().find(|p| std::path::Path::new(p).exists());
    if let Some(m) = mosquitto {
        let conf = dir.join("mosquitto.conf");
        std::fs::write(&conf, format!("listener {port} 127.0.0.1\nallow_anonymous true\nset_tcp_nodelay true\npersistence false\n"))?;
        let child = KillOnDrop(Command::new(m).arg("-c").arg(&conf).stdout(Stdio::null()).stderr(Stdio::null()).spawn()?);
        let until = Instant::now() + Duration::from_secs(5);
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            anyhow::ensure!(Instant::now() < until, "mosquitto did not start");
            std::thread::sleep(Duration::from_millis(20));
        }
        Ok((port, Some(child), "mosquitto"))
    } else {
        serve::broker::start(port)?;
        Ok((port, None, "rumqttd (embedded; Nagle on its side)"))
    }
}

/// Publishes `req` and waits for its answer; returns it and the round trip (ms).
fn round_trip(client: &Client, conn: &mut rumqttc::v5::Connection, req: &PlanRequest) -> anyhow::Result<(PlanMsg, f64)> {
    let sent = Instant::now();
    client.publish(wire::topic(&req.vehicle, Channel::Request), QoS::AtLeastOnce, false, wire::encode(req))?;
    loop {
        match conn.recv_timeout(Duration::from_secs(10)) {
            Ok(Ok(Event::Incoming(Packet::Publish(p)))) => {
                let m: PlanMsg = wire::decode(&p.payload)?;
                if m.request_id == req.request_id {
                    return Ok((m, sent.elapsed().as_secs_f64() * 1e3));
                }
            }
            Ok(Ok(_)) => {}
            other => anyhow::bail!("waiting for plan {}: {other:?}", req.request_id),
        }
    }
}

fn main() -> anyhow::Result<()> {
    // `cargo bench` passes --bench; nothing to parse.
    let n: usize = std::env::var("RSTP_BENCH_N").ok().and_then(|s| s.parse().ok()).unwrap_or(300);
    let dir = tempfile::tempdir()?;
    let (port, _broker, broker_name) = start_broker(dir.path())?;
    let url = BrokerUrl { host: "127.0.0.1".into(), port, tls: false };
    let scene = Scene::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/ss.toml"))?;
    let start = scene.start.ok_or_else(|| anyhow::anyhow!("SS has no start"))?;

    // The service, with no per-vehicle rate limit.
    let mut sopts = ServeOptions::new(BrokerOptions::new(url.clone(), "bench-server".into()), scene.clone(), PlannerChoice::hybrid_astar());
    sopts.replan_hz = 1.0e6;
    sopts.deadline_ms = 10_000.0;
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    let server = std::thread::spawn(move || {
        let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(1).enable_all().build().expect("runtime");
        rt.block_on(serve::serve(sopts, async {
            let _ = rx.await;
        }))
        .map(|_| ())
        .map_err(|e| e.to_string())
    });

    // The client.
    // The shared client options, with rumqttc's default keep-alive (60 s) and timeout (5 s).
    let o = rstp_onboard::mqtt::client_options("bench-client", &url, 60, 5, None);
    let (client, mut conn) = Client::new(o, 64);
    let plan_topic = wire::topic("bench", Channel::Plan);
    let mut subscribed = false;
    while !subscribed {
        match conn.recv_timeout(Duration::from_secs(5)) {
            Ok(Ok(Event::Incoming(Packet::ConnAck(_)))) => client.subscribe(plan_topic.clone(), QoS::AtLeastOnce)?,
            Ok(Ok(Event::Incoming(Packet::SubAck(_)))) => subscribed = true,
            Ok(Ok(_)) => {}
            other => anyhow::bail!("bench client: {other:?}"),
        }
    }
    std::thread::sleep(Duration::from_millis(500)); // the service subscribes
    // Request `id` from the SS start, stamped now.
    let request = |id: u64, tracked: Option<wire::TrackedPlan>| PlanRequest {
        v: 1,
        vehicle: "bench".into(),
        request_id: id,
        stamp: wire::now_stamp(),
        scene: scene.name.clone(),
        pose: WirePose { x: start.x, y: start.y, yaw: start.yaw, speed: 0.0 },
        start_stamp: None,
        goal: None,
        obstacles: vec![],
        composition: None,
        tracked,
    };
    let (mut overhead, mut round_trips, mut planning) = (vec![], vec![], vec![]);
    let mut last: Option<PlanMsg> = None;
    for i in 0..(n + 20) {
        let req = request(i as u64 + 1, None);
        let (plan, rt_ms) = round_trip(&client, &mut conn, &req)?;
        if i >= 20 {
            // The first 20 warm up (connections, caches).
            round_trips.push(rt_ms);
            planning.push(plan.planning_ms);
            overhead.push(rt_ms - plan.planning_ms);
        }
        last = Some(plan);
    }
    println!("broker: {broker_name} on 127.0.0.1:{port}, {n} requests (Hybrid A* on SS from its start)");
    println!(
        "request -> plan round trip minus planning: p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms  (target p99 <= 5 ms)",
        pct(&mut overhead.clone(), 50.0),
        pct(&mut overhead.clone(), 99.0),
        pct(&mut overhead, 100.0)
    );
    println!(
        "  round trip p50 {:.3} ms, p99 {:.3} ms; planning p50 {:.3} ms, p99 {:.3} ms",
        pct(&mut round_trips.clone(), 50.0),
        pct(&mut round_trips, 99.0),
        pct(&mut planning.clone(), 50.0),
        pct(&mut planning, 99.0)
    );

    // Confirmations of the last plan's trajectory.
    let first = last.ok_or_else(|| anyhow::anyhow!("no plan"))?;
    anyhow::ensure!(first.status == wire::PlanStatus::Ok, "the plan to confirm is a stop: {:?}", first.reason);
    let tracked = wire::TrackedPlan { plan_id: first.plan_id.clone(), trajectory: first.trajectory.clone() };
    let (mut confirm_rt, mut check) = (vec![], vec![]);
    for i in 0..(n + 20) {
        let req = request((n + 20 + i) as u64 + 1, Some(tracked.clone()));
        let (m, rt_ms) = round_trip(&client, &mut conn, &req)?;
        anyhow::ensure!(m.confirms.as_deref() == Some(first.plan_id.as_str()), "not a confirmation: {m:?}");
        if i >= 20 {
            confirm_rt.push(rt_ms);
            check.push(m.planning_ms);
        }
    }
    println!(
        "request -> confirmation round trip ({} points): p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms; the check p50 {:.3} ms, p99 {:.3} ms",
        tracked.trajectory.len(),
        pct(&mut confirm_rt.clone(), 50.0),
        pct(&mut confirm_rt.clone(), 99.0),
        pct(&mut confirm_rt, 100.0),
        pct(&mut check.clone(), 50.0),
        pct(&mut check, 99.0)
    );
    drop(client);

    // The control loop, driving through the same broker and service.
    let mut ropts = RunOptions::new(url, "bench-car", &scene.name, scene.goal);
    ropts.timeout_s = Some(8.0);
    let report = run_vehicle(&ropts, Backend::sim(&scene, start, SimConfig::default())?, Arc::new(AtomicBool::new(false)))?;
    let j = &report.jitter;
    println!(
        "control loop (50 Hz, {} ticks): lateness p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms; {} plans received",
        j.ticks, j.p50_ms, j.p99_ms, j.max_ms, report.decisions.plans
    );
    let _ = tx.send(());
    match server.join() {
        Ok(Ok(())) => Ok(()),
        Ok(Err(e)) => anyhow::bail!("service: {e}"),
        Err(_) => anyhow::bail!("service thread panicked"),
    }
}
