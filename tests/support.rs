//! Helpers shared by the integration tests: paths of the repository, and the real binaries
//! (built on first use with the same cargo that runs the tests).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::OnceLock;

/// The repository root.
pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").canonicalize().unwrap_or_else(|_| PathBuf::from(".."))
}

/// A shipped scene file.
pub fn scene(name: &str) -> PathBuf {
    repo().join("scenes").join(name)
}

fn target_dir() -> PathBuf {
    std::env::var_os("CARGO_TARGET_DIR").map(PathBuf::from).unwrap_or_else(|| repo().join("target"))
}

/// Path of a workspace binary, built (debug profile) on first use.
pub fn bin(package: &str, name: &str) -> PathBuf {
    static BUILT: OnceLock<std::sync::Mutex<Vec<String>>> = OnceLock::new();
    let built = BUILT.get_or_init(Default::default);
    let mut guard = built.lock().unwrap_or_else(|e| e.into_inner());
    if !guard.iter().any(|b| b == name) {
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let status = Command::new(cargo)
            .args(["build", "--quiet", "-p", package, "--bin", name])
            .current_dir(repo())
            .status()
            .unwrap_or_else(|e| panic!("cannot run cargo to build {name}: {e}"));
        assert!(status.success(), "building {name} failed");
        guard.push(name.to_string());
    }
    target_dir().join("debug").join(name)
}

/// Run a binary with arguments, returning its output.
pub fn run(package: &str, name: &str, args: &[&str]) -> Output {
    Command::new(bin(package, name))
        .args(args)
        .current_dir(repo())
        .output()
        .unwrap_or_else(|e| panic!("cannot run {name}: {e}"))
}

/// stdout and stderr as text.
pub fn text(out: &Output) -> (String, String) {
    (String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}

// ---- MQTT deployment helpers (tests/mqtt.rs) ----

/// The command line of `rstp-onboard run` on `broker` as `vehicle`, with `backend` in scene file
/// `scene_file`, reporting JSON, then `extra`.
pub fn car_args(broker: &str, vehicle: &str, backend: &str, scene_file: &str, extra: &[&str]) -> Vec<String> {
    let scene = scene(scene_file).display().to_string();
    let base = ["run", "--broker", broker, "--vehicle", vehicle, "--backend", backend, "--scene", &scene, "--json"];
    base.iter().chain(extra).map(|s| s.to_string()).collect()
}

use std::process::{Child, Stdio};
use std::time::{Duration, Instant};

/// A free TCP port on 127.0.0.1.
pub fn free_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").expect("bind 127.0.0.1:0");
    l.local_addr().expect("local addr").port()
}

/// Waits until something accepts TCP connections on 127.0.0.1:`port`.
pub fn wait_for_port(port: u16, timeout: Duration) -> bool {
    let until = Instant::now() + timeout;
    while Instant::now() < until {
        if std::net::TcpStream::connect_timeout(&([127, 0, 0, 1], port).into(), Duration::from_millis(100)).is_ok() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    false
}

/// A child process killed (SIGKILL) and reaped on drop; stderr goes to a file for assertions.
pub struct Proc {
    pub name: String,
    child: Option<Child>,
    stderr_path: PathBuf,
    stdout_path: PathBuf,
    _dir: tempfile::TempDir,
}

impl Proc {
    pub fn spawn(name: &str, program: &Path, args: &[String]) -> Proc {
        let dir = tempfile::tempdir().expect("tempdir");
        let stderr_path = dir.path().join("stderr.log");
        let stdout_path = dir.path().join("stdout.log");
        let child = Command::new(program)
            .args(args)
            .current_dir(repo())
            .env("RUST_LOG", std::env::var("RSTP_TEST_LOG").unwrap_or_else(|_| "info".into()))
            .env("NO_COLOR", "1")
            .stdin(Stdio::null())
            .stdout(std::fs::File::create(&stdout_path).expect("stdout file"))
            .stderr(std::fs::File::create(&stderr_path).expect("stderr file"))
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name} ({}): {e}", program.display()));
        Proc { name: name.into(), child: Some(child), stderr_path, stdout_path, _dir: dir }
    }

    pub fn pid(&self) -> Option<u32> {
        self.child.as_ref().map(|c| c.id())
    }

    /// Still running?
    pub fn running(&mut self) -> bool {
        matches!(self.child.as_mut().map(|c| c.try_wait()), Some(Ok(None)))
    }

    /// SIGKILL now (a crash, as far as the others can tell).
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM and wait up to `timeout` for the exit; returns the exit status if it exited.
    pub fn terminate(&mut self, timeout: Duration) -> Option<std::process::ExitStatus> {
        let c = self.child.as_mut()?;
        let _ = Command::new("kill").args(["-TERM", &c.id().to_string()]).status();
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if let Ok(Some(s)) = c.try_wait() {
                self.child = None;
                return Some(s);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        None
    }

    /// Waits for the exit (up to `timeout`, then kills); returns (success, stdout).
    pub fn wait(&mut self, timeout: Duration) -> (bool, String) {
        let (code, out) = self.wait_code(timeout);
        (code == Some(0), out)
    }

    /// Waits for the exit (up to `timeout`, then kills); returns (the exit code, None when
    /// killed or timed out, and stdout).
    pub fn wait_code(&mut self, timeout: Duration) -> (Option<i32>, String) {
        let until = Instant::now() + timeout;
        let mut code = None;
        if let Some(c) = self.child.as_mut() {
            loop {
                match c.try_wait() {
                    Ok(Some(s)) => {
                        code = s.code();
                        self.child = None;
                        break;
                    }
                    _ if Instant::now() >= until => {
                        self.kill();
                        break;
                    }
                    _ => std::thread::sleep(Duration::from_millis(50)),
                }
            }
        }
        (code, self.stdout())
    }

    pub fn stdout(&self) -> String {
        std::fs::read_to_string(&self.stdout_path).unwrap_or_default()
    }

    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr_path).unwrap_or_default()
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
    }
}

/// The Debian mosquitto binary.
pub fn mosquitto_path() -> PathBuf {
    for p in ["/usr/sbin/mosquitto", "/usr/bin/mosquitto", "/usr/local/sbin/mosquitto"] {
        if Path::new(p).exists() {
            return PathBuf::from(p);
        }
    }
    panic!("mosquitto is not installed: run scripts/install-deps.sh (apt-get install -y mosquitto)");
}

/// A mosquitto broker on 127.0.0.1:`port` (anonymous, `set_tcp_nodelay true`, no persistence).
pub struct Mosquitto {
    pub port: u16,
    proc: Option<Proc>,
    conf: PathBuf,
    _dir: tempfile::TempDir,
}

impl Mosquitto {
    pub fn start() -> Mosquitto {
        Self::start_with("allow_anonymous true\n")
    }

    /// With extra configuration lines (authentication, ACLs) instead of anonymous access.
    pub fn start_with(auth: &str) -> Mosquitto {
        let dir = tempfile::tempdir().expect("tempdir");
        let port = free_port();
        let conf = dir.path().join("mosquitto.conf");
        std::fs::write(
            &conf,
            format!("per_listener_settings false\nlistener {port} 127.0.0.1\n{auth}set_tcp_nodelay true\npersistence false\nlog_dest stderr\nlog_type error\nlog_type warning\n"),
        )
        .expect("write mosquitto.conf");
        let mut m = Mosquitto { port, proc: None, conf, _dir: dir };
        m.restart();
        m
    }

    pub fn url(&self) -> String {
        format!("mqtt://127.0.0.1:{}", self.port)
    }

    /// Kills the broker (SIGKILL).
    pub fn kill(&mut self) {
        if let Some(mut p) = self.proc.take() {
            p.kill();
        }
    }

    /// (Re)starts the broker on the same port.
    pub fn restart(&mut self) {
        self.kill();
        let args = vec!["-c".to_string(), self.conf.display().to_string()];
        let mut last = String::new();
        for _ in 0..50 {
            let mut p = Proc::spawn("mosquitto", &mosquitto_path(), &args);
            if wait_for_port(self.port, Duration::from_secs(3)) && p.running() {
                self.proc = Some(p);
                return;
            }
            // The port may still be held by the old process for a moment.
            last = p.stderr();
            p.kill();
            std::thread::sleep(Duration::from_millis(100));
        }
        panic!("mosquitto did not start on port {}: {last}", self.port);
    }
}

/// Messages seen by a test MQTT client: (topic, payload, when).
pub type Seen = std::sync::Arc<std::sync::Mutex<Vec<(String, Vec<u8>, Instant)>>>;

/// A v5 client on 127.0.0.1:`port` subscribed to `filters`, recording every message; it can
/// also publish.
pub struct MqttProbe {
    pub client: rumqttc::v5::Client,
    pub seen: Seen,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<()>>,
}

impl MqttProbe {
    pub fn connect(port: u16, filters: &[&str]) -> MqttProbe {
        Self::connect_as(port, filters, None)
    }

    /// With a username and password.
    pub fn connect_as(port: u16, filters: &[&str], login: Option<(&str, &str)>) -> MqttProbe {
        use rumqttc::v5::mqttbytes::v5::Packet;
        use rumqttc::v5::mqttbytes::QoS;
        use rumqttc::v5::{Client, Event};
        // The shared client options: 5 s keep-alive, rumqttc's default 5 s connection timeout.
        let broker = rstp_proto::wire::BrokerUrl { host: "127.0.0.1".into(), port, tls: false };
        let id = format!("probe-{}-{port}-{:?}", std::process::id(), Instant::now());
        let o = rstp_onboard::mqtt::client_options(id, &broker, 5, 5, login);
        let (client, mut conn) = Client::new(o, 256);
        let seen: Seen = Default::default();
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (ready_tx, ready_rx) = std::sync::mpsc::channel();
        let filters: Vec<String> = filters.iter().map(|s| s.to_string()).collect();
        let (c, s, st) = (client.clone(), seen.clone(), stop.clone());
        let thread = std::thread::spawn(move || {
            let mut subscribed = 0usize;
            while !st.load(std::sync::atomic::Ordering::Relaxed) {
                match conn.recv_timeout(Duration::from_millis(50)) {
                    Ok(Ok(Event::Incoming(Packet::ConnAck(_)))) => {
                        for f in &filters {
                            let _ = c.try_subscribe(f.clone(), QoS::AtLeastOnce);
                        }
                        if filters.is_empty() {
                            let _ = ready_tx.send(());
                        }
                    }
                    Ok(Ok(Event::Incoming(Packet::SubAck(_)))) => {
                        subscribed += 1;
                        if subscribed == filters.len() {
                            let _ = ready_tx.send(());
                        }
                    }
                    Ok(Ok(Event::Incoming(Packet::Publish(p)))) => {
                        let topic = String::from_utf8_lossy(&p.topic).into_owned();
                        s.lock().unwrap_or_else(|e| e.into_inner()).push((topic, p.payload.to_vec(), Instant::now()));
                    }
                    Ok(Err(_)) => std::thread::sleep(Duration::from_millis(50)),
                    Err(rumqttc::v5::RecvTimeoutError::Disconnected) => break,
                    _ => {}
                }
            }
        });
        ready_rx.recv_timeout(Duration::from_secs(10)).expect("probe did not connect and subscribe within 10 s");
        MqttProbe { client, seen, stop, thread: Some(thread) }
    }

    pub fn publish(&self, topic: &str, payload: &[u8]) {
        use rumqttc::v5::mqttbytes::QoS;
        self.client.publish(topic.to_string(), QoS::AtLeastOnce, false, payload.to_vec()).expect("probe publish");
    }

    /// Messages on `topic` so far.
    pub fn on(&self, topic: &str) -> Vec<(Vec<u8>, Instant)> {
        self.seen.lock().unwrap_or_else(|e| e.into_inner()).iter().filter(|(t, _, _)| t == topic).map(|(_, p, at)| (p.clone(), *at)).collect()
    }

    /// Waits until `pred` holds for some message on `topic`.
    pub fn wait_for(&self, topic: &str, timeout: Duration, pred: impl Fn(&[u8]) -> bool) -> Option<Instant> {
        let until = Instant::now() + timeout;
        while Instant::now() < until {
            if let Some((_, at)) = self.on(topic).into_iter().find(|(p, _)| pred(p)) {
                return Some(at);
            }
            std::thread::sleep(Duration::from_millis(10));
        }
        None
    }
}

impl Drop for MqttProbe {
    fn drop(&mut self) {
        self.stop.store(true, std::sync::atomic::Ordering::Relaxed);
        let _ = self.client.try_disconnect();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
