//! The embedded MQTT broker of the demo (rumqttd, MQTT v5 listener on loopback).
//!
//! rumqttd cannot bind port 0 and report the port, and has no stop: [`free_port`] picks a port
//! first, and the broker thread lives until the process exits.

use std::collections::HashMap;
use std::net::{Ipv4Addr, SocketAddr, TcpListener, TcpStream};
use std::time::{Duration, Instant};

#[derive(Debug, thiserror::Error)]
pub enum BrokerError {
    #[error("no free port on 127.0.0.1: {0}")]
    Port(std::io::Error),
    #[error("cannot start the broker thread: {0}")]
    Thread(std::io::Error),
    #[error("the embedded broker did not accept connections on {0} within 5 s")]
    NotListening(SocketAddr),
}

/// A free TCP port on 127.0.0.1 (bound, read, released).
pub fn free_port() -> Result<u16, BrokerError> {
    let l = TcpListener::bind((Ipv4Addr::LOCALHOST, 0)).map_err(BrokerError::Port)?;
    l.local_addr().map(|a| a.port()).map_err(BrokerError::Port)
}

/// The rumqttd configuration: one v5 listener on `addr`, no auth, small segments.
pub fn config(addr: SocketAddr) -> rumqttd::Config {
    let connections = rumqttd::ConnectionSettings {
        connection_timeout_ms: 5000,
        max_payload_size: 1 << 20,
        max_inflight_count: 100,
        auth: None,
        external_auth: None,
        dynamic_filters: true,
    };
    let mut v5 = HashMap::new();
    v5.insert(
        "v5-1".to_string(),
        rumqttd::ServerSettings { name: "v5-1".into(), listen: addr, tls: None, next_connection_delay_ms: 1, connections },
    );
    rumqttd::Config {
        id: 0,
        router: rumqttd::RouterConfig {
            // Its default 0 refuses every client.
            max_connections: 64,
            max_outgoing_packet_count: 200,
            max_segment_size: 1 << 20,
            max_segment_count: 10,
            custom_segment: None,
            initialized_filters: None,
            shared_subscriptions_strategy: Default::default(),
        },
        v5: Some(v5),
        ..Default::default()
    }
}

/// Starts the broker on 127.0.0.1:`port` and waits until it accepts connections.
pub fn start(port: u16) -> Result<SocketAddr, BrokerError> {
    let addr = SocketAddr::from((Ipv4Addr::LOCALHOST, port));
    let cfg = config(addr);
    std::thread::Builder::new()
        .name("rumqttd".into())
        .spawn(move || {
            let mut broker = rumqttd::Broker::new(cfg);
            if let Err(e) = broker.start() {
                tracing::error!(error = %e, "embedded broker stopped");
            }
        })
        .map_err(BrokerError::Thread)?;
    let until = Instant::now() + Duration::from_secs(5);
    while Instant::now() < until {
        if TcpStream::connect_timeout(&addr, Duration::from_millis(100)).is_ok() {
            return Ok(addr);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    Err(BrokerError::NotListening(addr))
}
