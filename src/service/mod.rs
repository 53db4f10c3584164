//! The service (imperative shell): the registry of live treatment sessions, each an actor
//! ([`session`]) around its [`engine::Engine`]; identification and reaching jobs on a
//! rayon pool that leaves a core to the control ticks; authentication; the metrics. The
//! REST and gRPC front ends (`crate::api`) call only this module's methods, which check
//! every input and the caller's clinic and role.

mod arm_models;
pub mod auth;
mod clinics;
pub mod engine;
mod jobs;
mod key_lookups;
pub mod key_watch;
mod patients;
pub mod priority;
mod reaching;
mod scheduler;
mod sessions;
mod streaming;
mod versions;
pub use jobs::JobProgress;
pub mod metrics;
pub mod session;
pub mod types;

use crate::control::assist::AssistSettings;
use crate::ident::identify::{Identified, stim_groups};
use crate::model::Model;
use crate::physio::{PatientProfile, PhysioError, VirtualPatient};
use crate::sim::Plant;
use crate::stim::{ChannelRecruitment, Recruitment, SafetyLimits, StimulatorEnvelope};
use crate::store::{PatientRow, SessionRow, SessionStatus, Store, StoreError, now_rfc3339};
use auth::{Caller, Role};
use engine::{EmgSetup, EngineError, EngineSpec, EngineState};
use session::{ActorInit, Msg, PatientArm, SessionHandle, StopReason, Stopped};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, Weak};
use tokio::sync::oneshot;
use types::*;

/// An error of a request, shared by REST (status + JSON body) and gRPC (status code).
#[derive(Debug, Clone, thiserror::Error, PartialEq)]
pub enum ApiError {
    #[error("{message}")]
    Invalid { field: String, message: String },
    #[error("{0} not found")]
    NotFound(String),
    #[error("{0}")]
    Unauthenticated(String),
    #[error("{0}")]
    Forbidden(String),
    #[error("{0}")]
    Conflict(String),
    #[error("{0}")]
    Precondition(String),
    #[error("{0}")]
    TooLarge(String),
    /// A REST body that is not declared JSON.
    #[error("{0}")]
    UnsupportedMediaType(String),
    #[error("{0}")]
    Unavailable(String),
    /// A quota of [`Quotas`] is reached (REST 429, gRPC `RESOURCE_EXHAUSTED`).
    #[error("quota `{}` ({limit}) reached: {message}", quota.name())]
    QuotaExceeded {
        quota: Quota,
        limit: usize,
        message: String,
    },
    #[error("internal error: {0}")]
    Internal(String),
}

/// The quotas of [`Quotas`], by the name a 429 gives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quota {
    SessionsPerPatient,
    SessionsPerClinic,
    JobsPerClinic,
}

impl Quota {
    pub fn name(self) -> &'static str {
        match self {
            Quota::SessionsPerPatient => "sessions_per_patient",
            Quota::SessionsPerClinic => "sessions_per_clinic",
            Quota::JobsPerClinic => "jobs_per_clinic",
        }
    }
}

/// What one clinic may hold on a replica at once (issue 21). Each open session is a
/// thread and a simulator (about 1 MB and up to a core's 3 % at 30 Hz), each job a
/// training grid on the pool; the defaults are a treatment room's worth, and a
/// replica's 300-session load bar (issue 20) spans several clinics.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Quotas {
    /// Open (not closed or faulted) treatment sessions of one patient: one, as in a
    /// treatment room; a second would stimulate the same arm twice.
    pub sessions_per_patient: usize,
    /// Open sessions of one clinic.
    pub sessions_per_clinic: usize,
    /// Identifications and reaching runs of one clinic, queued or running; beyond it a
    /// request is 429 while other clinics' jobs go on.
    pub jobs_per_clinic: usize,
}

impl Default for Quotas {
    fn default() -> Self {
        Quotas {
            sessions_per_patient: 1,
            sessions_per_clinic: 64,
            jobs_per_clinic: 4,
        }
    }
}

impl Quotas {
    pub fn validate(&self) -> Result<(), ApiError> {
        for (field, v) in [
            ("sessions_per_patient", self.sessions_per_patient),
            ("sessions_per_clinic", self.sessions_per_clinic),
            ("jobs_per_clinic", self.jobs_per_clinic),
        ] {
            if !(1..=10_000).contains(&v) {
                return Err(ApiError::invalid(
                    format!("quotas.{field}"),
                    format!("{v}: must be in [1, 10000]"),
                ));
            }
        }
        Ok(())
    }
}

impl ApiError {
    pub fn invalid(field: impl Into<String>, message: impl Into<String>) -> ApiError {
        let field = field.into();
        let message = message.into();
        let message = if message.contains(&format!("`{field}`")) {
            message
        } else {
            format!("`{field}`: {message}")
        };
        ApiError::Invalid { field, message }
    }

    pub fn code(&self) -> &'static str {
        match self {
            ApiError::Invalid { .. } => "invalid_argument",
            ApiError::NotFound(_) => "not_found",
            ApiError::Unauthenticated(_) => "unauthenticated",
            ApiError::Forbidden(_) => "permission_denied",
            ApiError::Conflict(_) => "conflict",
            ApiError::Precondition(_) => "failed_precondition",
            ApiError::TooLarge(_) => "payload_too_large",
            ApiError::UnsupportedMediaType(_) => "unsupported_media_type",
            ApiError::Unavailable(_) => "unavailable",
            ApiError::QuotaExceeded { .. } => "quota_exceeded",
            ApiError::Internal(_) => "internal",
        }
    }

    pub fn field(&self) -> Option<&str> {
        match self {
            ApiError::Invalid { field, .. } => Some(field),
            _ => None,
        }
    }

    /// The quota reached, for `quota_exceeded`.
    pub fn quota(&self) -> Option<&'static str> {
        match self {
            ApiError::QuotaExceeded { quota, .. } => Some(quota.name()),
            _ => None,
        }
    }

    /// The message a client is shown. An internal error's own text (a store error may
    /// quote SQL or a constraint) stays in the log, under a correlation id that the
    /// client gets instead.
    pub fn public_message(&self) -> String {
        match self {
            ApiError::Internal(detail) => {
                let id = auth::new_id("err");
                tracing::error!(correlation_id = %id, error = %detail, "internal error");
                format!("internal error (correlation id {id}); the server's log has the cause")
            }
            e => e.to_string(),
        }
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        tracing::error!(error = %e, "store error");
        ApiError::Internal(e.to_string())
    }
}

impl From<EngineError> for ApiError {
    fn from(e: EngineError) -> Self {
        match e {
            EngineError::Invalid { field, reason } => ApiError::invalid(field, reason),
            EngineError::Precondition(m) => ApiError::Precondition(m),
            EngineError::Faulted(_) => ApiError::Precondition(e.to_string()),
        }
    }
}

fn not_found(what: &str, id: &str) -> ApiError {
    ApiError::NotFound(format!("{what} `{id}`"))
}

fn check_name(field: &str, s: &str) -> Result<(), ApiError> {
    if s.trim().is_empty() || s.len() > 200 {
        return Err(ApiError::invalid(field, "must be 1 to 200 characters"));
    }
    Ok(())
}

/// How the service runs.
#[derive(Debug, Clone)]
pub struct ServiceOptions {
    /// Threads of the identification pool (default: all cores but one, at least one).
    pub ident_threads: usize,
    /// What the deployment's stimulator can deliver: every patient's limits and
    /// recruitment must lie inside it (default: a Hasomed RehaStim 2).
    pub envelope: StimulatorEnvelope,
    pub quotas: Quotas,
}

impl Default for ServiceOptions {
    fn default() -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        ServiceOptions {
            ident_threads: cores.saturating_sub(1).max(1),
            envelope: StimulatorEnvelope::default(),
            quotas: Quotas::default(),
        }
    }
}

/// A compiled arm and its passive equilibrium state.
type ArmPlant = (Arc<Plant>, Arc<Vec<f64>>);
type WeakArm = (Weak<Plant>, Weak<Vec<f64>>);

pub struct Service {
    store: Store,
    pub metrics: Arc<metrics::Metrics>,
    sessions: Mutex<HashMap<String, Arc<SessionHandle>>>,
    envelope: StimulatorEnvelope,
    arms: Mutex<HashMap<String, Arc<ArmPlant>>>,
    /// Strength-scaled arms of the sessions' patients, by model and strengths (shared by
    /// the sessions and jobs that use them, dropped with the last).
    day_arms: Mutex<HashMap<String, WeakArm>>,
    /// Parsed model versions by id, shared by the sessions that use them (a version is
    /// immutable), dropped with the last.
    idents: Mutex<HashMap<String, Weak<Identified>>>,
    jobs: jobs::Jobs,
    quotas: Quotas,
    /// Serialises the quota check and the insert of a new session.
    open_gate: tokio::sync::Mutex<()>,
    auth_audit_gate: RateGate,
    key_watches: key_watch::KeyWatches,
    key_lookups: key_lookups::KeyLookups,
    shutdown: tokio::sync::watch::Sender<bool>,
    draining: AtomicBool,
}

/// Failed authentications audited per second at most; the rest are only counted.
const AUTH_FAILURES_AUDITED_PER_S: u32 = 20;

/// At most `per_s` events a second (a fixed one-second window).
struct RateGate {
    per_s: u32,
    window: Mutex<(std::time::Instant, u32)>,
}

impl RateGate {
    fn new(per_s: u32) -> RateGate {
        RateGate {
            per_s,
            window: Mutex::new((std::time::Instant::now(), 0)),
        }
    }

    fn admit(&self) -> bool {
        let mut w = self.window.lock().unwrap_or_else(|p| p.into_inner());
        if w.0.elapsed() >= std::time::Duration::from_secs(1) {
            *w = (std::time::Instant::now(), 0);
        }
        w.1 += 1;
        w.1 <= self.per_s
    }
}

/// Decoded patient settings.
struct PatientSettings {
    groups: Vec<String>,
    limits: PatientLimits,
    recruitment: Vec<ChannelRecruitment>,
    emg: EmgSetup,
    profile: Option<serde_json::Value>,
}

fn corrupt(what: &str, e: impl std::fmt::Display) -> ApiError {
    ApiError::Internal(format!("stored `{what}` is invalid: {e}"))
}

fn decode_patient(p: &PatientRow) -> Result<PatientSettings, ApiError> {
    Ok(PatientSettings {
        groups: serde_json::from_str(&p.stim_groups_json).map_err(|e| corrupt("stim_groups", e))?,
        limits: serde_json::from_str(&p.safety_limits_json)
            .map_err(|e| corrupt("safety_limits", e))?,
        recruitment: serde_json::from_str(&p.recruitment_json)
            .map_err(|e| corrupt("recruitment", e))?,
        emg: serde_json::from_str(&p.emg_json).map_err(|e| corrupt("emg", e))?,
        profile: match &p.profile_json {
            Some(s) => Some(serde_json::from_str(s).map_err(|e| corrupt("profile", e))?),
            None => None,
        },
    })
}

fn patient_dto(p: &PatientRow) -> Result<Patient, ApiError> {
    let s = decode_patient(p)?;
    Ok(Patient {
        id: p.id.clone(),
        clinic_id: p.clinic_id.clone(),
        name: p.name.clone(),
        model: p.model.clone(),
        profile: s.profile,
        stim_groups: s.groups,
        safety_limits: s.limits,
        recruitment: s.recruitment,
        emg: s.emg,
        created_at: p.created_at.clone(),
        updated_at: p.updated_at.clone(),
        archived_at: p.archived_at.clone(),
    })
}

/// A limit error's field, under the API's name for it.
fn stim_field(e: &crate::stim::StimError, from: &str, to: &str, whole: &str) -> String {
    match e {
        crate::stim::StimError::Invalid { field, .. } if field.starts_with(from) => {
            field.replacen(from, to, 1)
        }
        _ => whole.to_string(),
    }
}

/// The patient's limits: valid, and inside the stimulator's envelope (issue 19).
fn check_limits(
    limits: &PatientLimits,
    groups: usize,
    envelope: &StimulatorEnvelope,
) -> Result<(), ApiError> {
    envelope
        .check_limits(&limits.for_channels(groups))
        .map_err(|e| {
            ApiError::invalid(
                stim_field(&e, "limits.", "safety_limits.", "safety_limits"),
                e.to_string(),
            )
        })
}

/// Each channel's recruitment: valid, inside the envelope and within the patient's own
/// limits (a current or rate the limiter would clamp is refused, not clamped later).
fn check_recruitment(
    r: &[ChannelRecruitment],
    groups: usize,
    envelope: &StimulatorEnvelope,
    limits: &PatientLimits,
) -> Result<(), ApiError> {
    if r.len() != groups {
        return Err(ApiError::invalid(
            "recruitment",
            format!("{} calibrations for {groups} stimulation groups", r.len()),
        ));
    }
    let limits = limits.for_channels(groups);
    for (i, c) in r.iter().enumerate() {
        envelope.check_recruitment(c, &limits).map_err(|e| {
            let whole = format!("recruitment[{i}]");
            ApiError::invalid(
                stim_field(&e, "recruitment.", &format!("{whole}."), &whole),
                e.to_string(),
            )
        })?;
    }
    Ok(())
}

/// A patient's limits and recruitment together: the limits inside the envelope, then
/// each channel's recruitment inside the limits.
fn check_stimulation(
    limits: &PatientLimits,
    recruitment: &[ChannelRecruitment],
    groups: usize,
    envelope: &StimulatorEnvelope,
) -> Result<(), ApiError> {
    check_limits(limits, groups, envelope)?;
    check_recruitment(recruitment, groups, envelope, limits)
}

/// A profile error as a 400 naming the field under `profile`.
fn profile_error(e: PhysioError) -> ApiError {
    let inner = match &e {
        PhysioError::Parse { field, .. }
        | PhysioError::OutOfRange { field, .. }
        | PhysioError::UnknownMuscle { field, .. }
        | PhysioError::Shape { field, .. }
        | PhysioError::NonFinite { field } => field.trim_matches('.').to_string(),
        PhysioError::Sim(_) => String::new(),
    };
    let field = if inner.is_empty() {
        "profile".to_string()
    } else {
        format!("profile.{inner}")
    };
    ApiError::invalid(field, e.to_string())
}

/// Check a patient's profile against their model; the JSON to store.
fn check_profile(profile: &serde_json::Value, model: &Model) -> Result<String, ApiError> {
    let text = profile.to_string();
    PatientProfile::from_json(&text)
        .and_then(|p| p.validate_for(model))
        .map_err(profile_error)?;
    Ok(text)
}

/// The patient's profile for their `ordinal`-th session (1, 2, ...): the stored one
/// advanced `ordinal − 1` times (`PatientProfile::advance`, seeded, so the same every
/// time).
fn day_profile(base: &PatientProfile, ordinal: i64) -> PatientProfile {
    let mut p = base.clone();
    for _ in 1..ordinal.max(1) {
        p = p.advance();
    }
    p
}

fn check_assist_gain(gain: f64) -> Result<(), ApiError> {
    AssistSettings { gain }
        .validate()
        .map_err(|e| ApiError::invalid("assist_gain", e.to_string()))
}

impl Service {
    /// Start the service on an open store: fail the jobs a stopped server left behind and
    /// reload the open sessions.
    pub async fn start(store: Store, options: ServiceOptions) -> Result<Arc<Service>, ApiError> {
        options.quotas.validate()?;
        let (shutdown, _) = tokio::sync::watch::channel(false);
        let service = Arc::new(Service {
            jobs: jobs::Jobs::new(options.ident_threads, &options.quotas)?,
            quotas: options.quotas,
            open_gate: tokio::sync::Mutex::new(()),
            auth_audit_gate: RateGate::new(AUTH_FAILURES_AUDITED_PER_S),
            key_watches: key_watch::KeyWatches::default(),
            key_lookups: key_lookups::KeyLookups::default(),
            store,
            metrics: Arc::new(metrics::Metrics::default()),
            sessions: Mutex::new(HashMap::new()),
            envelope: options.envelope,
            arms: Mutex::new(HashMap::new()),
            day_arms: Mutex::new(HashMap::new()),
            idents: Mutex::new(HashMap::new()),
            shutdown,
            draining: AtomicBool::new(false),
        });
        let failed = service
            .store
            .fail_interrupted_jobs("the server stopped while the job ran; start it again")
            .await?;
        for j in &failed {
            tracing::warn!(job = %j, "identification job interrupted by a restart: failed");
        }
        for row in service.store.open_sessions().await? {
            // An identifying session's job failed above (it is now ready or needs_model);
            // every open session gets its actor back, to answer reads.
            if !row.status.is_open() {
                continue;
            }
            if let Err(e) = service.clone().revive(&row).await {
                tracing::error!(session = %row.id, error = %e, "reloading the session failed");
            }
        }
        key_watch::spawn(Arc::downgrade(&service));
        Ok(service)
    }

    /// Watch the key of a stream that `caller` opened: [`key_watch::KeyWatch::ended`]
    /// turns true within [`key_watch::POLL`] of its revocation or expiry.
    pub fn watch_stream_key(&self, caller: &Caller) -> Arc<key_watch::KeyWatch> {
        self.key_watches.watch(&caller.key_id)
    }

    /// A receiver that turns true when the server drains.
    pub fn shutdown_signal(&self) -> tokio::sync::watch::Receiver<bool> {
        self.shutdown.subscribe()
    }

    /// Start draining: streams send a final zero-stimulation update and end.
    pub fn begin_drain(&self) {
        self.draining.store(true, Ordering::SeqCst);
        let _ = self.shutdown.send(true);
    }

    pub fn is_draining(&self) -> bool {
        self.draining.load(Ordering::SeqCst)
    }

    /// Stop every session's stimulation, save their states and end their threads.
    pub async fn shutdown_sessions(&self) {
        // Even a poisoned registry is drained: its map only ever holds whole entries.
        let handles: Vec<Arc<SessionHandle>> = self
            .sessions
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner)
            .values()
            .cloned()
            .collect();
        for h in handles {
            let (reply, rx) = oneshot::channel();
            // The actor queues its final state before it answers.
            if h.tx.send(Msg::Close { reply }).await.is_ok() {
                let _ = rx.await;
            }
        }
        self.store.flush().await;
    }

    /// Readiness: the store answers and every migration is applied.
    pub async fn ready(&self) -> Result<(), ApiError> {
        self.store
            .ready()
            .await
            .map_err(|e| ApiError::Unavailable(format!("store not ready: {e}")))
    }

    /// The metrics in Prometheus text.
    pub fn render_metrics(&self) -> String {
        self.metrics.render(metrics::StoreLosses {
            dropped: self.store.dropped_records(),
            dropped_stimulation: self.store.dropped_stimulation_records(),
            failed: self.store.failed_records(),
        })
    }

    /// The audit log, newest first: a clinic's admin reads their clinic's, an operator
    /// every entry (also those of no clinic: an unknown key's failed authentication).
    /// The cursor `after` is the id of the last entry of the previous page.
    pub async fn audit_log(
        &self,
        caller: &Caller,
        page: &ListQuery,
    ) -> Result<Page<AuditEntryView>, ApiError> {
        let clinic = match caller.role {
            Role::Operator => None,
            Role::Admin => Some(caller.clinic_id.as_str()),
            Role::Clinician | Role::Device => {
                return Err(ApiError::Forbidden(
                    "the audit log needs an admin key".into(),
                ));
            }
        };
        let size = page.page_size()?;
        let before = match page.after.as_deref() {
            None => None,
            Some(a) => Some(a.parse::<i64>().map_err(|_| {
                ApiError::invalid("after", format!("`{a}`: an audit entry's id (an integer)"))
            })?),
        };
        let rows = self.store.audit_page(clinic, before, size + 1).await?;
        let page = Page::of(rows, size, |r| r.id.to_string());
        Ok(Page {
            items: page.items.into_iter().map(AuditEntryView::from).collect(),
            next_after: page.next_after,
        })
    }

    /// Flush and close the store (the end of a drain).
    pub async fn close_store(&self) {
        self.store.close().await;
    }

    // ---- authentication ----

    pub async fn authenticate(&self, bearer: Option<&str>) -> Result<Caller, ApiError> {
        let Some(header) = bearer else {
            self.auth_failure(None, "no key").await;
            return Err(ApiError::Unauthenticated(
                "missing `authorization: Bearer <key>`".into(),
            ));
        };
        let Some(key) = header
            .strip_prefix("Bearer ")
            .or_else(|| header.strip_prefix("bearer "))
        else {
            self.auth_failure(None, "malformed authorization header")
                .await;
            return Err(ApiError::Unauthenticated(
                "`authorization` must be `Bearer <key>`".into(),
            ));
        };
        let key = key.trim();
        let found = self
            .key_lookups
            .lookup(&self.store, &auth::key_hash(key))
            .await?;
        let row = match found {
            Some(found) if found.in_force => found.key,
            found => {
                let why = match &found {
                    None => "unknown key",
                    Some(f) if f.key.revoked_at.is_some() => "revoked key",
                    Some(_) => "expired key",
                };
                self.auth_failure(found.as_ref().map(|f| &f.key), why).await;
                return Err(ApiError::Unauthenticated(
                    "unknown or revoked API key".into(),
                ));
            }
        };
        Ok(Caller {
            key_id: row.id,
            clinic_id: row.clinic_id,
            role: row.role,
            session_id: row.session_id,
        })
    }

    fn require_staff(caller: &Caller) -> Result<(), ApiError> {
        if caller.is_staff() {
            Ok(())
        } else {
            Err(ApiError::Forbidden(
                "a device key may only stream and read its own session".into(),
            ))
        }
    }

    fn require_operator(caller: &Caller) -> Result<(), ApiError> {
        if caller.role == Role::Operator {
            Ok(())
        } else {
            Err(ApiError::Forbidden(
                "this needs an operator key (`fesarm admin create-key --role operator`)".into(),
            ))
        }
    }

    /// An operator may manage any clinic's keys; a clinic's admin only its own clinic's,
    /// and another clinic is not found (as for every other resource).
    fn require_key_manager(caller: &Caller, clinic_id: &str) -> Result<(), ApiError> {
        match caller.role {
            Role::Operator => Ok(()),
            Role::Admin if caller.clinic_id == clinic_id => Ok(()),
            Role::Admin => Err(not_found("clinic", clinic_id)),
            Role::Clinician | Role::Device => {
                Err(ApiError::Forbidden("this needs an admin key".into()))
            }
        }
    }

    /// `caller`'s audit entry for `action` on `target`.
    fn audit_entry<'a>(
        caller: &'a Caller,
        action: &'a str,
        target: &'a str,
        detail: serde_json::Value,
    ) -> crate::store::AuditEntry<'a> {
        crate::store::AuditEntry {
            clinic_id: Some(&caller.clinic_id),
            key_id: Some(&caller.key_id),
            action,
            target_id: Some(target),
            detail,
        }
    }

    /// Write an audit entry of an action that has happened: a failed write is logged and
    /// counted (`fesarm_store_errors_total{operation="audit"}`), not the request's error.
    /// Changes of safety limits write theirs in the change's own transaction instead
    /// (`Store::update_patient`), so that one is never made unaudited.
    async fn audit(&self, caller: &Caller, action: &str, target: &str, detail: serde_json::Value) {
        self.write_audit(&Self::audit_entry(caller, action, target, detail))
            .await;
    }

    async fn write_audit(&self, entry: &crate::store::AuditEntry<'_>) {
        if let Err(e) = self.store.audit(entry).await {
            tracing::error!(error = %e, action = entry.action, "audit log write failed");
            self.metrics.store_error("audit");
        }
    }

    /// A failed authentication: counted, and audited (with the key's clinic and id when
    /// the key is known) up to [`AUTH_FAILURES_AUDITED_PER_S`], so that a flood of bad
    /// keys cannot turn into a flood of writes.
    async fn auth_failure(&self, key: Option<&crate::store::KeyRow>, reason: &str) {
        self.metrics.auth_failures.fetch_add(1, Ordering::Relaxed);
        if !self.auth_audit_gate.admit() {
            self.metrics
                .auth_failures_unaudited
                .fetch_add(1, Ordering::Relaxed);
            return;
        }
        self.write_audit(&crate::store::AuditEntry {
            clinic_id: key.map(|k| k.clinic_id.as_str()),
            key_id: key.map(|k| k.id.as_str()),
            action: "auth.failure",
            target_id: key.map(|k| k.id.as_str()),
            detail: serde_json::json!({ "reason": reason }),
        })
        .await;
    }
}
