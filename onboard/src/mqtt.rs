//! The MQTT client options every client of ours starts from (the car, the planning service,
//! the latency bench, the integration tests' probes): MQTT v5 (rumqttc), `tcp_nodelay`, a
//! keep-alive, a clean start, packets up to 1 MiB, a connection timeout and the credentials.
//! Each caller adds its own part on top: the transport ([`set_transport`]: TLS for `mqtts://`),
//! the car its last will.
//!
//! TLS is rustls with its `ring` crypto provider (no aws-lc-sys, whose cmake build is slow): the
//! broker's certificate must chain to the CA of `--tls-ca` (PEM) and name the URL's host (a DNS
//! name or an IP address in its subjectAltName); a client certificate and key are optional.

use rstp_proto::wire::BrokerUrl;
use rumqttc::v5::MqttOptions;
use rustls::pki_types::pem::PemObject;
use rustls::pki_types::{CertificateDer, PrivateKeyDer};
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

/// The largest packet a client of ours accepts (bytes): a plan is far smaller.
pub const MAX_PACKET_BYTES: u32 = 1 << 20;

/// The shortest keep-alive rumqttc accepts (s; a shorter one panics there).
pub const MIN_KEEP_ALIVE_S: u64 = 5;

/// The options of an MQTT v5 client `client_id` of `broker` (host and port; TLS is the
/// caller's): `tcp_nodelay`, keep-alive `keep_alive_s` (at least [`MIN_KEEP_ALIVE_S`]), clean
/// start, packets up to [`MAX_PACKET_BYTES`], `connection_timeout_s` for both the TCP connect
/// and the MQTT handshake, and the `(username, password)` when given.
pub fn client_options(
    client_id: impl Into<String>,
    broker: &BrokerUrl,
    keep_alive_s: u64,
    connection_timeout_s: u64,
    credentials: Option<(&str, &str)>,
) -> MqttOptions {
    let mut o = MqttOptions::new(client_id, broker.host.clone(), broker.port);
    o.set_keep_alive(Duration::from_secs(keep_alive_s.max(MIN_KEEP_ALIVE_S)));
    o.set_clean_start(true);
    o.set_max_packet_size(Some(MAX_PACKET_BYTES));
    o.set_connection_timeout(connection_timeout_s);
    let mut net = rumqttc::NetworkOptions::new();
    net.set_tcp_nodelay(true);
    net.set_connection_timeout(connection_timeout_s);
    o.set_network_options(net);
    if let Some((user, password)) = credentials {
        o.set_credentials(user, password);
    }
    o
}

/// The PEM files of TLS to the broker: the CA that signed its certificate (`--tls-ca`) and, for a
/// broker that asks for client certificates, ours and its key (`--tls-cert`, `--tls-key`).
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct TlsFiles {
    pub ca: Option<PathBuf>,
    pub client_cert: Option<PathBuf>,
    pub client_key: Option<PathBuf>,
}

impl TlsFiles {
    fn any(&self) -> bool {
        self.ca.is_some() || self.client_cert.is_some() || self.client_key.is_some()
    }
}

/// Why TLS to the broker cannot be set up.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    #[error("{url} needs --tls-ca FILE (the CA certificate of the broker, PEM)")]
    NoCa { url: String },
    #[error("--tls-ca, --tls-cert and --tls-key are for mqtts://HOST:PORT, not the plain {url}")]
    NotTls { url: String },
    #[error("--tls-cert and --tls-key go together")]
    HalfClientAuth,
    #[error("{}: {why}", path.display())]
    File { path: PathBuf, why: String },
    #[error("TLS set-up: {0}")]
    Rustls(#[from] rustls::Error),
}

fn read(path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|e| TlsError::File { path: path.into(), why: e.to_string() })
}

fn certificates(path: &Path, what: &str) -> Result<Vec<CertificateDer<'static>>, TlsError> {
    let bad = |why: String| TlsError::File { path: path.into(), why };
    let certs = CertificateDer::pem_slice_iter(&read(path)?)
        .collect::<Result<Vec<_>, _>>()
        .map_err(|e| bad(format!("not a PEM {what}: {e}")))?;
    if certs.is_empty() {
        return Err(bad(format!("no PEM CERTIFICATE in it (expected the {what})")));
    }
    Ok(certs)
}

/// The rustls client configuration of `files` (ring provider, TLS 1.2 and 1.3): the CA
/// certificates of `files.ca` as the only roots, and the client certificate when given.
pub fn tls_config(files: &TlsFiles, url: &BrokerUrl) -> Result<Arc<rustls::ClientConfig>, TlsError> {
    if files.client_cert.is_some() != files.client_key.is_some() {
        return Err(TlsError::HalfClientAuth);
    }
    let ca = files.ca.as_deref().ok_or_else(|| TlsError::NoCa { url: url.to_string() })?;
    let mut roots = rustls::RootCertStore::empty();
    for cert in certificates(ca, "CA certificate")? {
        roots.add(cert).map_err(|e| TlsError::File { path: ca.into(), why: format!("not a usable CA certificate: {e}") })?;
    }
    // Deprecated in rustls 0.23.48 only because ring has no post-quantum key exchange
    // (X25519MLKEM768 is aws-lc-rs'): the price of a build without aws-lc-sys.
    #[allow(deprecated)]
    let provider = rustls::crypto::ring::default_provider();
    let builder = rustls::ClientConfig::builder_with_provider(Arc::new(provider))
        .with_safe_default_protocol_versions()?
        .with_root_certificates(roots);
    let config = match (&files.client_cert, &files.client_key) {
        (None, None) => builder.with_no_client_auth(),
        (Some(cert), Some(key)) => {
            let chain = certificates(cert, "client certificate")?;
            let key = PrivateKeyDer::from_pem_slice(&read(key)?)
                .map_err(|e| TlsError::File { path: key.clone(), why: format!("no PEM private key in it: {e}") })?;
            builder.with_client_auth_cert(chain, key)?
        }
        _ => return Err(TlsError::HalfClientAuth),
    };
    Ok(Arc::new(config))
}

/// Sets the transport of `o` for `url`: TLS ([`tls_config`]) for `mqtts://`, plain TCP for
/// `mqtt://` (where TLS files are an error rather than ignored).
pub fn set_transport(o: &mut MqttOptions, url: &BrokerUrl, files: &TlsFiles) -> Result<(), TlsError> {
    if url.tls {
        let config = tls_config(files, url)?;
        o.set_transport(rumqttc::Transport::tls_with_config(rumqttc::TlsConfiguration::Rustls(config)));
    } else if files.any() {
        return Err(TlsError::NotTls { url: url.to_string() });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shared_part_is_set() {
        let url = BrokerUrl::parse("mqtt://broker.local:1884").unwrap();
        let o = client_options("car1", &url, 7, 2, Some(("user", "secret")));
        assert_eq!(o.client_id(), "car1");
        assert_eq!(o.broker_address(), ("broker.local".to_string(), 1884));
        assert_eq!(o.keep_alive(), Duration::from_secs(7));
        assert!(o.clean_start());
        assert_eq!(o.max_packet_size(), Some(MAX_PACKET_BYTES));
        assert_eq!(o.connection_timeout(), 2);
        assert_eq!(o.network_options().connection_timeout(), 2);
        assert_eq!(o.credentials().map(|l| (l.username, l.password)), Some(("user".to_string(), "secret".to_string())));
        assert!(o.last_will().is_none());
    }

    #[test]
    fn a_short_keep_alive_is_raised_to_the_minimum() {
        let url = BrokerUrl::parse("127.0.0.1:1883").unwrap();
        let o = client_options("s", &url, 0, 3, None);
        assert_eq!(o.keep_alive(), Duration::from_secs(MIN_KEEP_ALIVE_S));
        assert!(o.credentials().is_none());
    }

    #[test]
    fn tls_needs_a_ca_and_plain_refuses_tls_files() {
        let tls = BrokerUrl::parse("mqtts://broker.local").unwrap();
        let plain = BrokerUrl::parse("mqtt://broker.local").unwrap();
        let mut o = client_options("c", &tls, 5, 2, None);
        let e = set_transport(&mut o, &tls, &TlsFiles::default()).unwrap_err();
        assert!(e.to_string().contains("needs --tls-ca"), "{e}");
        let files = TlsFiles { ca: Some("ca.pem".into()), ..Default::default() };
        let e = set_transport(&mut o, &plain, &files).unwrap_err();
        assert!(matches!(e, TlsError::NotTls { .. }), "{e}");
        assert!(set_transport(&mut o, &plain, &TlsFiles::default()).is_ok());
    }

    #[test]
    fn a_bad_ca_file_is_a_clear_error() {
        let dir = tempfile::tempdir().unwrap();
        let url = BrokerUrl::parse("mqtts://127.0.0.1:8883").unwrap();
        let missing = TlsFiles { ca: Some(dir.path().join("none.pem")), ..Default::default() };
        let e = tls_config(&missing, &url).unwrap_err().to_string();
        assert!(e.contains("none.pem") && e.contains("No such file"), "{e}");
        let junk = dir.path().join("junk.pem");
        std::fs::write(&junk, "not a certificate\n").unwrap();
        let e = tls_config(&TlsFiles { ca: Some(junk), ..Default::default() }, &url).unwrap_err().to_string();
        assert!(e.contains("junk.pem") && e.contains("no PEM CERTIFICATE"), "{e}");
        let half = TlsFiles { ca: Some(dir.path().join("ca.pem")), client_cert: Some("c.pem".into()), client_key: None };
        assert!(matches!(tls_config(&half, &url), Err(TlsError::HalfClientAuth)));
    }
}
