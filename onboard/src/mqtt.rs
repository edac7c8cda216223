//! The MQTT client options every client of ours starts from (the car, the planning service,
//! the latency bench, the integration tests' probes): MQTT v5 (rumqttc), `tcp_nodelay`, a
//! keep-alive, a clean start, packets up to 1 MiB, a connection timeout and the credentials.
//! Each caller adds its own part on top: the service its TLS transport, the car its last will.

use rstp_proto::wire::BrokerUrl;
use rumqttc::v5::MqttOptions;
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
}
