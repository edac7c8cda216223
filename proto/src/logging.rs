//! The binaries' log set-up: `tracing` to stderr, filtered by `RUST_LOG` (else `default`), with
//! ANSI colours only when stderr is a terminal (a redirected log stays plain text).

use std::io::IsTerminal;

/// Installs the global subscriber (once per process; a second call does nothing).
pub fn init(default: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .try_init();
}
