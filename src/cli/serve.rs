//! `fesarm serve`, `fesarm admin`, `fesarm healthcheck` and `fesarm loadtest`.

use super::io::CliError;
use crate::api::{self, ServeConfig};
use crate::service::ServiceOptions;
use crate::service::auth::{self, Role};
use crate::stim::StimulatorEnvelope;
use crate::store::{AuditEntry, NewKey, Store};
use clap::Subcommand;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    /// SQLite database (created and migrated if new).
    #[arg(long, env = "FESARM_DB", default_value = "fesarm.db")]
    pub db: PathBuf,
    /// REST address.
    #[arg(long, env = "FESARM_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    pub http: SocketAddr,
    /// gRPC address.
    #[arg(long, env = "FESARM_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    pub grpc: SocketAddr,
    /// Log as JSON lines (also FESARM_LOG_FORMAT=json).
    #[arg(long)]
    pub log_json: bool,
    /// Threads of the identification pool (default: all cores but one).
    #[arg(long)]
    pub ident_threads: Option<usize>,
    /// The deployment's stimulator range, a JSON file with any of `max_current_ma`,
    /// `min_pulse_width_us`, `max_pulse_width_us`, `min_frequency_hz`,
    /// `max_frequency_hz` (default: a Hasomed RehaStim 2, 0–130 mA, 20–500 µs,
    /// 0.98–125 Hz). Every patient's limits and recruitment must lie inside it.
    #[arg(long, env = "FESARM_STIMULATOR_ENVELOPE", value_name = "FILE")]
    pub stimulator_envelope: Option<PathBuf>,
    /// Open treatment sessions a patient may have (default 1).
    #[arg(long, env = "FESARM_QUOTA_SESSIONS_PER_PATIENT")]
    pub quota_sessions_per_patient: Option<usize>,
    /// Open sessions a clinic may have on this server (default 64).
    #[arg(long, env = "FESARM_QUOTA_SESSIONS_PER_CLINIC")]
    pub quota_sessions_per_clinic: Option<usize>,
    /// Identifications and reaching runs a clinic may have queued or running (default 4).
    #[arg(long, env = "FESARM_QUOTA_JOBS_PER_CLINIC")]
    pub quota_jobs_per_clinic: Option<usize>,
}

/// The envelope in `path`, every field checked and named on error.
fn read_envelope(path: &std::path::Path) -> Result<StimulatorEnvelope, CliError> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| CliError::Usage(format!("--stimulator-envelope {}: {e}", path.display())))?;
    let envelope: StimulatorEnvelope = serde_path_to_error::deserialize(
        &mut serde_json::Deserializer::from_str(&text),
    )
    .map_err(|e| {
        CliError::Usage(format!(
            "--stimulator-envelope {}: `{}`: {}",
            path.display(),
            e.path(),
            e.inner()
        ))
    })?;
    envelope
        .validate()
        .map_err(|e| CliError::Usage(format!("--stimulator-envelope {}: {e}", path.display())))?;
    Ok(envelope)
}

#[derive(Debug, Subcommand)]
pub enum AdminCommand {
    /// Create an API key (and its clinic, if new); the key is printed once.
    CreateKey {
        #[arg(long, env = "FESARM_DB", default_value = "fesarm.db")]
        db: PathBuf,
        /// Clinic name.
        #[arg(long)]
        clinic: String,
        /// operator (the platform: clinics and keys of every clinic; only this command
        /// mints one), admin (its own clinic), clinician or device.
        #[arg(long)]
        role: String,
        /// For a device key: its session id.
        #[arg(long)]
        session: Option<String>,
        #[arg(long, default_value = "")]
        label: String,
        /// Store the key held in this environment variable (`fsk_` and 64 hex digits, as
        /// made by `fsk_$(openssl rand -hex 32)`) instead of making a new one, and print
        /// nothing secret. Idempotent: a key that is present already, with this clinic and
        /// role, is left as it is. For a bootstrap admin key from a secret store (the
        /// Kubernetes Secret of `deploy/k8s/`).
        #[arg(long, value_name = "VAR")]
        key_from_env: Option<String>,
        /// The key stops working this many seconds from now (1 s to 10 years); without
        /// it, it works until it is revoked.
        #[arg(long)]
        expires_in_s: Option<u64>,
    },
    /// Revoke an API key (of any clinic, a bootstrap key included) from the next request
    /// on; audited. Run it on each replica's volume.
    RevokeKey {
        #[arg(long, env = "FESARM_DB", default_value = "fesarm.db")]
        db: PathBuf,
        /// The key's id (`key_…`, as listed by `GET /v1/clinics/{id}/keys`).
        #[arg(long)]
        id: String,
    },
}

/// The key in environment variable `var`, checked to have the form `new_key` makes.
fn key_from_env(var: &str) -> Result<String, CliError> {
    let key = std::env::var(var)
        .map_err(|_| CliError::Usage(format!("--key-from-env: `{var}` is not set")))?;
    let key = key.trim().to_string();
    let ok = key.len() == 68
        && key.starts_with("fsk_")
        && key[4..]
            .bytes()
            .all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b));
    if !ok {
        return Err(CliError::Usage(format!(
            "--key-from-env: `{var}` must hold `fsk_` and 64 lowercase hex digits"
        )));
    }
    Ok(key)
}

/// Logs to stderr through tracing; the filter is FESARM_LOG (default `info`).
pub fn init_logging(json: bool) {
    let filter = tracing_subscriber::EnvFilter::try_from_env("FESARM_LOG")
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let json = json || std::env::var("FESARM_LOG_FORMAT").is_ok_and(|v| v == "json");
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = if json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}

fn runtime() -> Result<tokio::runtime::Runtime, CliError> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        // The workers carry every tick's frames and updates (`service::priority`).
        .on_thread_start(crate::service::priority::short_slice)
        .build()
        .map_err(|e| CliError::Usage(format!("cannot start the async runtime: {e}")))
}

pub fn serve(args: ServeArgs) -> Result<(), CliError> {
    init_logging(args.log_json);
    let mut options = ServiceOptions::default();
    if let Some(n) = args.ident_threads {
        if n == 0 || n > 256 {
            return Err(CliError::Usage("--ident-threads: between 1 and 256".into()));
        }
        options.ident_threads = n;
    }
    if let Some(path) = &args.stimulator_envelope {
        options.envelope = read_envelope(path)?;
        tracing::info!(envelope = ?options.envelope, "stimulator envelope");
    }
    let q = &mut options.quotas;
    q.sessions_per_patient = args
        .quota_sessions_per_patient
        .unwrap_or(q.sessions_per_patient);
    q.sessions_per_clinic = args
        .quota_sessions_per_clinic
        .unwrap_or(q.sessions_per_clinic);
    q.jobs_per_clinic = args.quota_jobs_per_clinic.unwrap_or(q.jobs_per_clinic);
    options.quotas.validate().map_err(|e| {
        let field = e.field().unwrap_or_default().trim_start_matches("quotas.");
        CliError::Usage(format!("--quota-{}: {e}", field.replace('_', "-")))
    })?;
    let cfg = ServeConfig {
        db: args.db,
        http: args.http,
        grpc: args.grpc,
        options,
    };
    let rt = runtime()?;
    let served = rt.block_on(api::serve(cfg));
    // The drain cancelled every job; one still inside a GP fit (which cannot stop there)
    // is abandoned here rather than awaited, so the process exits within the drain's 5 s.
    rt.shutdown_timeout(std::time::Duration::from_millis(200));
    served.map_err(CliError::Usage)
}

pub fn admin(cmd: AdminCommand) -> Result<(), CliError> {
    match cmd {
        AdminCommand::CreateKey {
            db,
            clinic,
            role,
            session,
            label,
            key_from_env: key_var,
            expires_in_s,
        } => {
            let expires_at = auth::key_expiry(expires_in_s)
                .map_err(|reason| CliError::Usage(format!("--expires-in-s {reason}")))?;
            let role = Role::parse(&role).ok_or_else(|| {
                CliError::Usage(format!(
                    "--role `{role}`: operator, admin, clinician or device"
                ))
            })?;
            if clinic.trim().is_empty() {
                return Err(CliError::Usage("--clinic: a name is needed".into()));
            }
            if (role == Role::Device) != session.is_some() {
                return Err(CliError::Usage(
                    "--session: needed for a device key, and only for one".into(),
                ));
            }
            let given = key_var.as_deref().map(key_from_env).transpose()?;
            runtime()?.block_on(async move {
                let store = Store::open(&db)
                    .await
                    .map_err(|e| CliError::Usage(format!("opening {}: {e}", db.display())))?;
                let err = |e: crate::store::StoreError| CliError::Usage(e.to_string());
                if let Some(key) = &given {
                    if let Some(found) =
                        store.key_by_hash(&auth::key_hash(key)).await.map_err(err)?
                    {
                        let k = found.key;
                        if !found.in_force {
                            store.close().await;
                            return Err(CliError::Usage(format!(
                                "--key-from-env: the key (key {}) was revoked or has expired; \
                                 put a new one in `{}`",
                                k.id,
                                key_var.as_deref().unwrap_or_default()
                            )));
                        }
                        let same_clinic = store
                            .clinic_by_name(&clinic)
                            .await
                            .map_err(err)?
                            .is_some_and(|c| c.id == k.clinic_id);
                        store.close().await;
                        if !same_clinic || k.role != role || k.session_id != session {
                            return Err(CliError::Usage(format!(
                                "--key-from-env: the key is present already as key {} with \
                                 another clinic, role or session",
                                k.id
                            )));
                        }
                        eprintln!("the key is present already (key {}); nothing to do", k.id);
                        return Ok(());
                    }
                }
                let c = match store.clinic_by_name(&clinic).await.map_err(err)? {
                    Some(c) => c,
                    None => store
                        .create_clinic(&auth::new_id("cli"), &clinic)
                        .await
                        .map_err(err)?,
                };
                if let Some(s) = &session {
                    if store.session(&c.id, s).await.map_err(err)?.is_none() {
                        return Err(CliError::Usage(format!(
                            "--session `{s}`: no such session in clinic `{clinic}`"
                        )));
                    }
                }
                let (key, hash) = match &given {
                    Some(key) => (key.clone(), auth::key_hash(key)),
                    None => auth::new_key().map_err(CliError::Usage)?,
                };
                let k = store
                    .insert_key(NewKey {
                        id: &auth::new_id("key"),
                        clinic_id: &c.id,
                        role,
                        key_sha256: &hash,
                        session_id: session.as_deref(),
                        label: &label,
                        expires_at: expires_at.as_deref(),
                    })
                    .await
                    .map_err(err)?;
                store
                    .audit(&AuditEntry {
                        clinic_id: Some(&c.id),
                        key_id: None,
                        action: "key.create",
                        target_id: Some(&k.id),
                        detail: serde_json::json!({
                            "via": "cli",
                            "role": role.as_str(),
                            "given": given.is_some(),
                        }),
                    })
                    .await
                    .map_err(err)?;
                store.flush().await;
                store.close().await;
                if given.is_some() {
                    eprintln!(
                        "stored the given {} key as key {} for clinic {} ({})",
                        role, k.id, clinic, c.id
                    );
                    return Ok(());
                }
                eprintln!(
                    "created {} key {} for clinic {} ({}); it is shown only now:",
                    role.as_str(),
                    k.id,
                    clinic,
                    c.id
                );
                println!("{key}");
                Ok(())
            })
        }
        AdminCommand::RevokeKey { db, id } => revoke_key(&db, &id),
    }
}

fn revoke_key(db: &Path, id: &str) -> Result<(), CliError> {
    runtime()?.block_on(async move {
        let store = Store::open(db)
            .await
            .map_err(|e| CliError::Usage(format!("opening {}: {e}", db.display())))?;
        let err = |e: crate::store::StoreError| CliError::Usage(e.to_string());
        let Some((k, revoked_now)) = store.revoke_key(id).await.map_err(err)? else {
            store.close().await;
            return Err(CliError::Usage(format!("--id `{id}`: no such key")));
        };
        if revoked_now {
            store
                .audit(&AuditEntry {
                    clinic_id: Some(&k.clinic_id),
                    key_id: None,
                    action: "key.revoke",
                    target_id: Some(&k.id),
                    detail: serde_json::json!({"via": "cli", "role": k.role.as_str()}),
                })
                .await
                .map_err(err)?;
        }
        store.flush().await;
        store.close().await;
        eprintln!(
            "key {} ({}, clinic {}) revoked at {}",
            k.id,
            k.role.as_str(),
            k.clinic_id,
            k.revoked_at.as_deref().unwrap_or("?")
        );
        Ok(())
    })
}

/// GET `/healthz`; exit 0 if it answers 200, 1 otherwise (container HEALTHCHECK).
pub fn healthcheck(url: &str) -> Result<bool, CliError> {
    use std::io::{Read, Write};
    let rest = url
        .strip_prefix("http://")
        .ok_or_else(|| CliError::Usage(format!("--url `{url}`: needs http://host:port")))?;
    let (hostport, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/healthz"),
    };
    let addr: Vec<SocketAddr> = std::net::ToSocketAddrs::to_socket_addrs(hostport)
        .map_err(|e| CliError::Usage(format!("--url `{url}`: {e}")))?
        .collect();
    let Some(addr) = addr.first() else {
        return Ok(false);
    };
    let timeout = std::time::Duration::from_secs(3);
    let Ok(mut s) = std::net::TcpStream::connect_timeout(addr, timeout) else {
        return Ok(false);
    };
    let _ = s.set_read_timeout(Some(timeout));
    let req = format!("GET {path} HTTP/1.1\r\nHost: {hostport}\r\nConnection: close\r\n\r\n");
    if s.write_all(req.as_bytes()).is_err() {
        return Ok(false);
    }
    let mut buf = Vec::new();
    let _ = s.read_to_end(&mut buf);
    let head = String::from_utf8_lossy(&buf);
    Ok(head.starts_with("HTTP/1.1 200") || head.starts_with("HTTP/1.0 200"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn envelope_from(tag: &str, text: &str) -> Result<StimulatorEnvelope, CliError> {
        let path =
            std::env::temp_dir().join(format!("fesarm-envelope-{tag}-{}.json", std::process::id()));
        std::fs::write(&path, text).expect("temp file");
        let out = read_envelope(&path);
        std::fs::remove_file(&path).ok();
        out
    }

    #[test]
    fn an_envelope_file_is_read_and_checked_by_field() {
        let e = envelope_from("ok", r#"{"max_current_ma": 100.0}"#).unwrap();
        assert_eq!(e.max_current_ma, 100.0);
        assert_eq!(
            e.max_pulse_width_us,
            StimulatorEnvelope::default().max_pulse_width_us
        );
        let unknown = envelope_from("unknown", r#"{"max_curent_ma": 100.0}"#).unwrap_err();
        assert!(unknown.to_string().contains("max_curent_ma"), "{unknown}");
        let bad = envelope_from("bad", r#"{"max_pulse_width_us": 10.0}"#).unwrap_err();
        assert!(bad.to_string().contains("max_pulse_width_us"), "{bad}");
        assert!(read_envelope(std::path::Path::new("/nonexistent/envelope.json")).is_err());
    }
}
