//! Key lookups in flight, shared: the requests that present one key while its lookup runs
//! wait for that lookup instead of queueing their own.
//!
//! Why: a device opens its streams in a burst. `fesarm loadtest --sessions 300` opens 300
//! streams with one key within 33 ms while the first of them already tick; the lookups ran
//! one after another on the key connection (`Store::key_by_hash`), each waiting for two
//! thread hand-offs on a saturated machine, and 115 of the 300 waited past that pool's
//! 5 s: 115 streams refused, 0 after this change (closing note of issue 20).
//!
//! Nothing is remembered once a lookup ends, so a revocation holds from the next request
//! on, whoever made it (the REST API or `fesarm admin revoke-key` on the file): only a
//! request that arrived while a lookup begun before the revocation was still running
//! shares its answer, and such a request was concurrent with the revocation. A failed
//! lookup is logged and not shared: each waiter then asks the store itself.

use crate::store::{KeyLookup, Store, StoreError};
use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use tokio::sync::OnceCell;

/// The answer of one lookup: `None` when the store failed.
type Flight = Arc<OnceCell<Option<Option<KeyLookup>>>>;

#[derive(Default)]
pub struct KeyLookups {
    /// Lookups running, by key hash.
    in_flight: Mutex<HashMap<String, Flight>>,
}

impl KeyLookups {
    /// The key with SHA-256 `key_sha256`, from the lookup already running for it or from
    /// a new one.
    pub async fn lookup(
        &self,
        store: &Store,
        key_sha256: &str,
    ) -> Result<Option<KeyLookup>, StoreError> {
        let flight = self
            .lock()
            .entry(key_sha256.to_string())
            .or_default()
            .clone();
        let shared = flight
            .get_or_init(|| async {
                let found = match store.key_by_hash(key_sha256).await {
                    Ok(found) => Some(found),
                    Err(e) => {
                        tracing::warn!(error = %e, "a key lookup failed; its waiters ask again");
                        None
                    }
                };
                // Ended: later requests start their own lookup. The entry is this flight's:
                // another is only inserted once this one is removed, and a waiter that takes
                // over a cancelled lookup runs it on the same cell.
                self.lock().remove(key_sha256);
                found
            })
            .await;
        match shared {
            Some(found) => Ok(found.clone()),
            None => store.key_by_hash(key_sha256).await,
        }
    }

    /// The map of lookups; it is only inserted into and removed from, so a panic
    /// elsewhere cannot leave it inconsistent.
    fn lock(&self) -> std::sync::MutexGuard<'_, HashMap<String, Flight>> {
        self.in_flight.lock().unwrap_or_else(|p| p.into_inner())
    }
}
