//! API keys: `fsk_` and 64 hex digits of a random 32-byte secret (from the OS through
//! getrandom). Only the SHA-256 of a key is stored, so the table never holds a usable key;
//! a 256-bit random secret needs no salt or slow hash (nothing to brute-force).

use sha2::{Digest, Sha256};

pub use crate::store::Role;

/// The authenticated caller of a request.
#[derive(Debug, Clone)]
pub struct Caller {
    pub key_id: String,
    pub clinic_id: String,
    pub role: Role,
    /// For a device key: the one session it may use.
    pub session_id: Option<String>,
}

impl Caller {
    /// Whether the caller may manage its clinic's patients and sessions (an operator
    /// manages clinics and keys, not patients).
    pub fn is_staff(&self) -> bool {
        matches!(self.role, Role::Admin | Role::Clinician)
    }

    /// Whether the caller may use session `id` (staff: any of its clinic's, which the
    /// store's clinic filter enforces; a device: its own only).
    pub fn may_use_session(&self, id: &str) -> bool {
        match self.role {
            Role::Device => self.session_id.as_deref() == Some(id),
            Role::Operator => false,
            Role::Admin | Role::Clinician => true,
        }
    }
}

/// Hex SHA-256 of a key, as stored.
pub fn key_hash(key: &str) -> String {
    hex(&Sha256::digest(key.as_bytes()))
}

fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write;
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        let _ = write!(s, "{b:02x}");
    }
    s
}

/// Random bytes from the operating system.
pub fn random_bytes<const N: usize>() -> [u8; N] {
    let mut b = [0u8; N];
    // The OS generator does not fail on Linux once booted; if it ever does, fall back to
    // the clock so that ids stay unique (keys are then refused by `new_key`).
    if getrandom::fill(&mut b).is_err() {
        let t = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default()
            .as_nanos()
            .to_le_bytes();
        for (i, v) in b.iter_mut().enumerate() {
            *v = t[i % t.len()] ^ (i as u8);
        }
    }
    b
}

/// A new key and its hash, or an error if the OS has no randomness.
pub fn new_key() -> Result<(String, String), String> {
    let mut b = [0u8; 32];
    getrandom::fill(&mut b).map_err(|e| format!("no OS randomness for a key: {e}"))?;
    let key = format!("fsk_{}", hex(&b));
    let h = key_hash(&key);
    Ok((key, h))
}

/// The longest lifetime a key may be given (10 years of 365 days).
pub const MAX_KEY_LIFETIME_S: u64 = 10 * 365 * 86_400;

/// The expiry of a key made now that lives `expires_in_s` (None: no expiry), or why the
/// lifetime is refused (1 s to [`MAX_KEY_LIFETIME_S`]); for the API and the CLI alike.
pub fn key_expiry(expires_in_s: Option<u64>) -> Result<Option<String>, String> {
    match expires_in_s {
        None => Ok(None),
        Some(s @ 1..=MAX_KEY_LIFETIME_S) => Ok(Some(crate::store::rfc3339_after(
            std::time::Duration::from_secs(s),
        ))),
        Some(s) => Err(format!(
            "{s}: must be 1 to {MAX_KEY_LIFETIME_S} s (10 years)"
        )),
    }
}

/// A new id with a type prefix: `pat_` and 16 hex digits.
pub fn new_id(prefix: &str) -> String {
    format!("{prefix}_{}", hex(&random_bytes::<8>()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_random_and_only_their_hash_is_kept() {
        let (k1, h1) = new_key().unwrap();
        let (k2, h2) = new_key().unwrap();
        assert_ne!(k1, k2);
        assert!(k1.starts_with("fsk_") && k1.len() == 68);
        assert_eq!(h1, key_hash(&k1));
        assert_ne!(h1, h2);
        assert!(!h1.contains(&k1[4..]));
        // SHA-256("abc"), FIPS 180-2 appendix B.1.
        assert_eq!(
            key_hash("abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
