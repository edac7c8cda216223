//! End-to-end authentication of plans (docs/protocol.md, "Plan authentication"): with a key
//! shared by the planning service and the car (`--plan-key FILE`, or the environment variable
//! [`PLAN_KEY_ENV`]), the service signs every plan it publishes and the car drives only plans
//! whose signature checks, whoever else may publish on its plan topic.
//!
//! The MAC is HMAC-SHA256 over the exact bytes that travel, never over a re-serialisation:
//!
//! ```text
//! "rstp-plan-mac-v1" 0x00 topic 0x00 payload
//! ```
//!
//! `topic` is the plan topic as published (`rstp/v1/{vehicle}/plan`, UTF-8; MQTT forbids NUL in
//! topics, so the separators are unambiguous) and `payload` the plan message's JSON bytes exactly
//! as published. It travels beside the payload, as the MQTT v5 user property [`MAC_PROPERTY`]
//! with the value `hmac-sha256:` followed by the 64 lowercase hex digits of the tag; the payload
//! itself is unchanged, so every decoder of version 1 still reads signed plans. The receiver
//! checks the tag in constant time ([`hmac::Mac::verify_slice`]) *before* it parses the payload.

use hmac::{Hmac, Mac};
use sha2::Sha256;
use std::fmt;
use std::path::Path;

/// The MQTT v5 user property that carries a plan's MAC.
pub const MAC_PROPERTY: &str = "rstp-mac";
/// The scheme prefix of the property's value.
pub const MAC_SCHEME: &str = "hmac-sha256";
/// What the MAC input starts with (it binds the tag to this use and version of the scheme).
pub const MAC_DOMAIN: &[u8] = b"rstp-plan-mac-v1";
/// The environment variable that may hold the key itself (instead of `--plan-key FILE`).
pub const PLAN_KEY_ENV: &str = "RSTP_PLAN_KEY";
/// Shortest accepted key (bytes, after trimming): 16, i.e. 128 bits if random.
pub const MIN_KEY_BYTES: usize = 16;
/// Longest accepted key file (bytes).
pub const MAX_KEY_BYTES: usize = 4096;

/// Why a key could not be loaded, or a plan's MAC was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    #[error("plan key {source_name}: {why}")]
    Key { source_name: String, why: String },
    #[error("unsigned plan: no `{MAC_PROPERTY}` user property, and this car requires signed plans (--plan-key)")]
    Missing,
    #[error("malformed plan MAC {0:?}: expected `{MAC_SCHEME}:` and 64 hex digits")]
    Malformed(String),
    #[error("more than one `{MAC_PROPERTY}` property on one plan")]
    Several,
    #[error("wrong plan MAC: not signed with this car's plan key, or altered on the way")]
    Mismatch,
}

/// A shared plan key (its bytes are never printed).
#[derive(Clone)]
pub struct PlanKey {
    keyed: Hmac<Sha256>,
}

impl fmt::Debug for PlanKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("PlanKey(<redacted>)")
    }
}

impl PlanKey {
    /// The key from its text: the bytes with leading and trailing ASCII whitespace removed
    /// (a trailing newline of the file is not part of the key), used as they are (a hex string
    /// is used as its ASCII characters, not decoded). At least [`MIN_KEY_BYTES`].
    pub fn from_bytes(bytes: &[u8], source_name: &str) -> Result<Self, AuthError> {
        let bad = |why: String| AuthError::Key { source_name: source_name.into(), why };
        let key = bytes.trim_ascii();
        if key.len() < MIN_KEY_BYTES {
            return Err(bad(format!(
                "{} bytes, at least {MIN_KEY_BYTES} are needed (e.g. `openssl rand -hex 32 > plan.key`)",
                key.len()
            )));
        }
        if key.len() > MAX_KEY_BYTES {
            return Err(bad(format!("{} bytes, at most {MAX_KEY_BYTES}", key.len())));
        }
        let keyed = <Hmac<Sha256> as Mac>::new_from_slice(key).map_err(|e| bad(e.to_string()))?;
        Ok(Self { keyed })
    }

    /// The key in file `path` (see [`PlanKey::from_bytes`]).
    pub fn load(path: &Path) -> Result<Self, AuthError> {
        let name = path.display().to_string();
        let meta = std::fs::metadata(path).map_err(|e| AuthError::Key { source_name: name.clone(), why: e.to_string() })?;
        if !meta.is_file() {
            return Err(AuthError::Key { source_name: name, why: "not a regular file".into() });
        }
        if meta.len() > MAX_KEY_BYTES as u64 + 64 {
            return Err(AuthError::Key { source_name: name, why: format!("{} bytes, at most {MAX_KEY_BYTES}", meta.len()) });
        }
        let bytes = std::fs::read(path).map_err(|e| AuthError::Key { source_name: name.clone(), why: e.to_string() })?;
        Self::from_bytes(&bytes, &name)
    }

    /// The key of a command line: the file `path` when given, else the value of the
    /// environment variable [`PLAN_KEY_ENV`] (`env`, the key itself) when set and not empty,
    /// else none (plans are neither signed nor checked).
    pub fn resolve(path: Option<&Path>, env: Option<String>) -> Result<Option<Self>, AuthError> {
        match (path, env) {
            (Some(p), _) => Self::load(p).map(Some),
            (None, Some(v)) if !v.is_empty() => Self::from_bytes(v.as_bytes(), PLAN_KEY_ENV).map(Some),
            _ => Ok(None),
        }
    }

    fn tag(&self, topic: &str, payload: &[u8]) -> Hmac<Sha256> {
        let mut m = self.keyed.clone();
        m.update(MAC_DOMAIN);
        m.update(&[0]);
        m.update(topic.as_bytes());
        m.update(&[0]);
        m.update(payload);
        m
    }

    /// The [`MAC_PROPERTY`] value for `payload` published on `topic`:
    /// `hmac-sha256:<64 hex digits>`.
    pub fn sign(&self, topic: &str, payload: &[u8]) -> String {
        format!("{MAC_SCHEME}:{}", hex::encode(self.tag(topic, payload).finalize().into_bytes()))
    }

    /// Checks the [`MAC_PROPERTY`] values that came with `payload` on `topic` (exactly one is
    /// accepted), in constant time.
    pub fn verify(&self, topic: &str, payload: &[u8], macs: &[&str]) -> Result<(), AuthError> {
        let value = match macs {
            [] => return Err(AuthError::Missing),
            [one] => *one,
            _ => return Err(AuthError::Several),
        };
        let shown = || AuthError::Malformed(value.chars().take(80).collect());
        let digits = value.strip_prefix(MAC_SCHEME).and_then(|r| r.strip_prefix(':')).ok_or_else(shown)?;
        if digits.len() != 64 {
            return Err(shown());
        }
        let tag = hex::decode(digits).map_err(|_| shown())?;
        self.tag(topic, payload).verify_slice(&tag).map_err(|_| AuthError::Mismatch)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TOPIC: &str = "rstp/v1/car1/plan";

    fn key(text: &str) -> PlanKey {
        PlanKey::from_bytes(text.as_bytes(), "test").unwrap()
    }

    #[test]
    fn a_signed_payload_verifies_and_any_change_of_key_topic_payload_or_tag_is_refused() {
        let k = key("0123456789abcdef0123456789abcdef");
        let payload = br#"{"v":1,"vehicle":"car1","plan_id":"s-1"}"#;
        let mac = k.sign(TOPIC, payload);
        assert!(mac.starts_with("hmac-sha256:") && mac.len() == 12 + 64, "{mac}");
        assert_eq!(k.verify(TOPIC, payload, &[&mac]), Ok(()));
        // Another key, another topic (a plan for car1 replayed to car2), one byte changed.
        assert_eq!(key("another key of 32 bytes, or so..").verify(TOPIC, payload, &[&mac]), Err(AuthError::Mismatch));
        assert_eq!(k.verify("rstp/v1/car2/plan", payload, &[&mac]), Err(AuthError::Mismatch));
        let mut changed = payload.to_vec();
        changed[10] ^= 1;
        assert_eq!(k.verify(TOPIC, &changed, &[&mac]), Err(AuthError::Mismatch));
        // A flipped tag digit, no tag, two tags, a malformed one.
        let flipped = format!("{}{}", &mac[..mac.len() - 1], if mac.ends_with('0') { '1' } else { '0' });
        assert_eq!(k.verify(TOPIC, payload, &[&flipped]), Err(AuthError::Mismatch));
        assert_eq!(k.verify(TOPIC, payload, &[]), Err(AuthError::Missing));
        assert_eq!(k.verify(TOPIC, payload, &[&mac, &mac]), Err(AuthError::Several));
        for bad in ["", "hmac-sha256", "hmac-sha256:abc", "sha1:00", &mac[12..], &format!("hmac-sha256:{}", "zz".repeat(32))] {
            assert!(matches!(k.verify(TOPIC, payload, &[bad]), Err(AuthError::Malformed(_))), "{bad:?}");
        }
    }

    #[test]
    fn the_tag_is_hmac_sha256_over_the_domain_the_topic_and_the_payload() {
        // The canonical input, spelled out independently: the other side of the protocol (any
        // implementation) computes exactly this.
        let k = key("0123456789abcdef0123456789abcdef");
        let payload = b"{\"v\":1}";
        let mut m = <Hmac<Sha256> as Mac>::new_from_slice(b"0123456789abcdef0123456789abcdef").unwrap();
        m.update(b"rstp-plan-mac-v1\0rstp/v1/car1/plan\0{\"v\":1}");
        assert_eq!(k.sign(TOPIC, payload), format!("hmac-sha256:{}", hex::encode(m.finalize().into_bytes())));
    }

    #[test]
    fn keys_come_from_a_file_or_the_environment_trimmed_and_long_enough() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("plan.key");
        std::fs::write(&path, "0123456789abcdef0123456789abcdef\n").unwrap();
        let from_file = PlanKey::resolve(Some(&path), Some("ignored when a file is given".into())).unwrap().unwrap();
        let from_env = PlanKey::resolve(None, Some("  0123456789abcdef0123456789abcdef ".into())).unwrap().unwrap();
        assert_eq!(from_file.sign(TOPIC, b"x"), from_env.sign(TOPIC, b"x"));
        assert!(PlanKey::resolve(None, None).unwrap().is_none());
        assert!(PlanKey::resolve(None, Some(String::new())).unwrap().is_none());
        let e = PlanKey::resolve(None, Some("short".into())).unwrap_err();
        assert!(e.to_string().contains("at least 16"), "{e}");
        let e = PlanKey::load(&dir.path().join("missing.key")).unwrap_err();
        assert!(matches!(e, AuthError::Key { .. }), "{e}");
        let e = PlanKey::load(dir.path()).unwrap_err();
        assert!(e.to_string().contains("not a regular file"), "{e}");
        assert_eq!(format!("{from_file:?}"), "PlanKey(<redacted>)");
    }
}
