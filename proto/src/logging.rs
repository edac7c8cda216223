//! The binaries' log set-up: `tracing` to stderr, filtered by `RUST_LOG` (else `default`), with
//! ANSI colours only when stderr is a terminal (a redirected log stays plain text). While a live
//! status line is drawn on stderr (the demo's), log lines are written through [`set_suspend`]'s
//! hook, which clears the line and redraws it after them.

use std::io::{IsTerminal, Write};
use std::sync::{Arc, Mutex};

/// Runs the write it is given with the status line out of the way.
pub type Suspend = Arc<dyn Fn(&mut dyn FnMut()) + Send + Sync>;

static SUSPEND: Mutex<Option<Suspend>> = Mutex::new(None);

/// Sets (or, with `None`, removes) the hook every log line is written through.
pub fn set_suspend(hook: Option<Suspend>) {
    *SUSPEND.lock().unwrap_or_else(|p| p.into_inner()) = hook;
}

/// stderr, through the hook when one is set (one formatted event is one write).
struct Stderr;

impl Write for Stderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        let hook = SUSPEND.lock().unwrap_or_else(|p| p.into_inner()).clone();
        match hook {
            Some(h) => {
                let mut result = Ok(());
                h(&mut || result = std::io::stderr().write_all(buf));
                result.map(|()| buf.len())
            }
            None => std::io::stderr().write(buf),
        }
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// Installs the global subscriber (once per process; a second call does nothing). With the
/// `record` feature the events also go to the open recording's log channel ([`crate::record::LogLayer`]).
pub fn init(default: &str) {
    use tracing_subscriber::util::SubscriberInitExt as _;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default));
    let subscriber = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(|| Stderr)
        .with_ansi(std::io::stderr().is_terminal())
        .finish();
    #[cfg(feature = "record")]
    let subscriber = tracing_subscriber::layer::SubscriberExt::with(subscriber, crate::record::LogLayer);
    let _ = subscriber.try_init();
}
