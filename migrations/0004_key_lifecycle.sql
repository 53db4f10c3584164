-- Issue 21, key lifecycle: an optional expiry on every key, in the store's fixed-width
-- RFC 3339 UTC form (so that text order is time order, as for every other time column);
-- revoked_at, present since 0001, is now written by revocation and by the close of a
-- device key's session.
ALTER TABLE api_keys ADD COLUMN expires_at TEXT;
CREATE INDEX api_keys_session ON api_keys(session_id) WHERE session_id IS NOT NULL;
