//! TLS to the broker: mosquitto with a TLS listener on 127.0.0.1 whose certificate (subjectAltName
//! IP 127.0.0.1) is signed by a CA the test makes with the `openssl` command; the real
//! `rstp-server serve` and `rstp-onboard run` connect to `mqtts://127.0.0.1:PORT` with
//! `--tls-ca`. A client given another CA is refused with the reason in its log, and a bad CA
//! file stops a binary at start with the file named.

use rstp_tests::{bin, scene, Mosquitto, Proc};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// The certificates of a test: the CA and the broker's (signed by it), and an unrelated CA.
struct Pki {
    dir: tempfile::TempDir,
}

impl Pki {
    fn path(&self, name: &str) -> PathBuf {
        self.dir.path().join(name)
    }
    fn arg(&self, name: &str) -> String {
        self.path(name).display().to_string()
    }
}

fn openssl(dir: &Path, args: &[&str]) {
    let out = Command::new("openssl").args(args).current_dir(dir).output().unwrap_or_else(|e| panic!("cannot run openssl (apt-get install -y openssl): {e}"));
    assert!(out.status.success(), "openssl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
}

fn pki() -> Pki {
    let dir = tempfile::tempdir().expect("tempdir");
    let d = dir.path();
    let ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes"];
    for (ca, cn) in [("ca", "rstp test CA"), ("other-ca", "another CA")] {
        let (key, pem, subj) = (format!("{ca}.key"), format!("{ca}.pem"), format!("/CN={cn}"));
        let mut args = vec!["req", "-x509"];
        args.extend(ec);
        args.extend(["-keyout", &key, "-out", &pem, "-days", "2", "-subj", &subj]);
        openssl(d, &args);
    }
    let mut args = vec!["req"];
    args.extend(ec);
    args.extend(["-keyout", "server.key", "-out", "server.csr", "-subj", "/CN=127.0.0.1"]);
    openssl(d, &args);
    std::fs::write(d.join("server.ext"), "subjectAltName=IP:127.0.0.1\nbasicConstraints=CA:FALSE\nextendedKeyUsage=serverAuth\n").expect("write server.ext");
    openssl(
        d,
        &["x509", "-req", "-in", "server.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out", "server.pem", "-days", "2", "-extfile", "server.ext"],
    );
    // mosquitto started as root reads the certificates after dropping to its own user.
    use std::os::unix::fs::PermissionsExt;
    for e in std::fs::read_dir(d).expect("read the PKI folder").flatten() {
        let _ = std::fs::set_permissions(e.path(), std::fs::Permissions::from_mode(0o644));
    }
    let _ = std::fs::set_permissions(d, std::fs::Permissions::from_mode(0o755));
    Pki { dir }
}

/// mosquitto with only a TLS listener (anonymous).
fn tls_broker(p: &Pki) -> Mosquitto {
    Mosquitto::start_with(&format!(
        "allow_anonymous true\ncafile {}\ncertfile {}\nkeyfile {}\n",
        p.arg("ca.pem"),
        p.arg("server.pem"),
        p.arg("server.key")
    ))
}

fn url(m: &Mosquitto) -> String {
    format!("mqtts://127.0.0.1:{}", m.port)
}

fn server(m: &Mosquitto, ca: &str) -> Proc {
    let ss = scene("ss.toml").display().to_string();
    let args = ["serve", "--broker", &url(m), "--tls-ca", ca, "--scene", &ss, "--planner", "hybrid-astar"];
    Proc::spawn("rstp-server", &bin("rstp-server", "rstp-server"), &args.map(String::from))
}

fn car(m: &Mosquitto, ca: &str, timeout_s: &str) -> Proc {
    let ss = scene("ss.toml").display().to_string();
    let args = ["run", "--broker", &url(m), "--tls-ca", ca, "--vehicle", "car1", "--backend", "sim", "--scene", &ss, "--json", "--timeout", timeout_s];
    Proc::spawn("rstp-onboard", &bin("rstp-onboard", "rstp-onboard"), &args.map(String::from))
}

/// Waits until `p`'s stderr contains `what` (or `timeout` passes) and returns its stderr.
fn log_with(p: &Proc, what: &str, timeout: Duration) -> String {
    let until = Instant::now() + timeout;
    loop {
        let log = p.stderr();
        if log.contains(what) || Instant::now() > until {
            return log;
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

#[test]
fn serve_and_the_car_reach_the_goal_through_a_tls_broker() {
    let p = pki();
    let m = tls_broker(&p);
    let srv = server(&m, &p.arg("ca.pem"));
    let mut c = car(&m, &p.arg("ca.pem"), "40");
    let (code, out) = c.wait_code(Duration::from_secs(50));
    assert_eq!(code, Some(0), "the car did not reach the goal over TLS:\nstdout: {out}\ncar: {}\nserver: {}", c.stderr(), srv.stderr());
    let r: Value = serde_json::from_str(out.trim()).unwrap_or_else(|e| panic!("report is not JSON ({e}): {out}"));
    assert_eq!(r["reached_goal"], Value::Bool(true), "{r}");
    assert!(r["plans"].as_u64().unwrap_or(0) >= 1, "{r}");
    assert!(srv.stderr().contains("connected to the broker"), "{}", srv.stderr());
}

#[test]
fn a_client_trusting_another_ca_is_refused_with_the_reason() {
    let p = pki();
    let m = tls_broker(&p);
    let mut srv = server(&m, &p.arg("other-ca.pem"));
    let mut c = car(&m, &p.arg("other-ca.pem"), "2");
    let (code, _) = c.wait_code(Duration::from_secs(15));
    let log = c.stderr();
    assert_eq!(code, Some(5), "the car should time out held by the failsafe: {log}");
    assert!(log.contains("cannot connect to the broker") && log.contains("invalid peer certificate: UnknownIssuer"), "{log}");
    assert!(!log.contains("connected to the broker"), "{log}");
    let log = log_with(&srv, "UnknownIssuer", Duration::from_secs(5));
    assert!(log.contains("cannot connect to the broker") && log.contains("invalid peer certificate: UnknownIssuer"), "{log}");
    assert!(!log.contains("subscribing"), "{log}");
    srv.kill();
}

#[test]
fn a_bad_ca_file_or_no_ca_stops_the_binaries_at_start() {
    let p = pki();
    std::fs::write(p.path("junk.pem"), "not a certificate\n").expect("write junk.pem");
    let m = tls_broker(&p);
    for (ca, says) in [(p.arg("missing.pem"), "missing.pem"), (p.arg("junk.pem"), "no PEM CERTIFICATE")] {
        let mut c = car(&m, &ca, "5");
        let (code, _) = c.wait_code(Duration::from_secs(10));
        assert_eq!(code, Some(1), "{}", c.stderr());
        assert!(c.stderr().contains(says), "{}", c.stderr());
        let mut s = server(&m, &ca);
        let (code, _) = s.wait_code(Duration::from_secs(10));
        assert!(code.is_some_and(|c| c != 0), "{code:?}: {}", s.stderr());
        assert!(s.stderr().contains(says), "{}", s.stderr());
    }
    // mqtts:// without --tls-ca.
    let ss = scene("ss.toml").display().to_string();
    let args = ["run", "--broker", &url(&m), "--vehicle", "car1", "--backend", "sim", "--scene", &ss, "--timeout", "5"];
    let mut c = Proc::spawn("rstp-onboard", &bin("rstp-onboard", "rstp-onboard"), &args.map(String::from));
    let (code, _) = c.wait_code(Duration::from_secs(10));
    assert_eq!(code, Some(1), "{}", c.stderr());
    assert!(c.stderr().contains("needs --tls-ca"), "{}", c.stderr());
}
