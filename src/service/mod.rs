//! The service (imperative shell): the registry of live treatment sessions, each an actor
//! ([`session`]) around its [`engine::Engine`]; identification and reaching jobs on a
//! rayon pool that leaves a core to the control ticks; authentication; the metrics. The
//! REST and gRPC front ends (`crate::api`) call only this module's methods, which check
//! every input and the caller's clinic and role.

pub mod auth;
pub mod engine;
mod jobs;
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
use crate::store::{PatientRow, SessionRow, Store, StoreError, now_rfc3339};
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
    #[error("{0}")]
    Unavailable(String),
    #[error("internal error: {0}")]
    Internal(String),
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
            ApiError::Unavailable(_) => "unavailable",
            ApiError::Internal(_) => "internal",
        }
    }

    pub fn field(&self) -> Option<&str> {
        match self {
            ApiError::Invalid { field, .. } => Some(field),
            _ => None,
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
}

impl Default for ServiceOptions {
    fn default() -> Self {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        ServiceOptions {
            ident_threads: cores.saturating_sub(1).max(1),
            envelope: StimulatorEnvelope::default(),
        }
    }
}

/// A compiled arm and its passive equilibrium state.
type ArmPlant = (Arc<Plant>, Arc<Vec<f64>>);
type WeakArm = (Weak<Plant>, Weak<Vec<f64>>);

pub struct Service {
    pub store: Store,
    pub metrics: Arc<metrics::Metrics>,
    sessions: Mutex<HashMap<String, Arc<SessionHandle>>>,
    envelope: StimulatorEnvelope,
    arms: Mutex<HashMap<String, Arc<ArmPlant>>>,
    /// Strength-scaled arms of the sessions' patients, by model and strengths (shared by
    /// the sessions and jobs that use them, dropped with the last).
    day_arms: Mutex<HashMap<String, WeakArm>>,
    jobs: jobs::Jobs,
    shutdown: tokio::sync::watch::Sender<bool>,
    draining: AtomicBool,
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
        let (shutdown, _) = tokio::sync::watch::channel(false);
        let service = Arc::new(Service {
            jobs: jobs::Jobs::new(options.ident_threads)?,
            store,
            metrics: Arc::new(metrics::Metrics::default()),
            sessions: Mutex::new(HashMap::new()),
            envelope: options.envelope,
            arms: Mutex::new(HashMap::new()),
            day_arms: Mutex::new(HashMap::new()),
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
            if row.status != "ready" && row.status != "faulted" {
                continue;
            }
            if let Err(e) = service.clone().revive(&row).await {
                tracing::error!(session = %row.id, error = %e, "reloading the session failed");
            }
        }
        Ok(service)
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
        let handles: Vec<Arc<SessionHandle>> = self
            .sessions
            .lock()
            .map(|m| m.values().cloned().collect())
            .unwrap_or_default();
        for h in handles {
            let (reply, rx) = oneshot::channel();
            if h.tx.send(Msg::Close { reply }).await.is_ok() {
                if let Ok(state) = rx.await {
                    let json = serde_json::to_string(&state).unwrap_or_default();
                    let _ = self.store.set_session_state(&h.id, &json).await;
                }
            }
        }
        self.store.flush().await;
    }

    // ---- authentication ----

    pub async fn authenticate(&self, bearer: Option<&str>) -> Result<Caller, ApiError> {
        let Some(header) = bearer else {
            return Err(ApiError::Unauthenticated(
                "missing `authorization: Bearer <key>`".into(),
            ));
        };
        let key = header
            .strip_prefix("Bearer ")
            .or_else(|| header.strip_prefix("bearer "))
            .ok_or_else(|| {
                ApiError::Unauthenticated("`authorization` must be `Bearer <key>`".into())
            })?
            .trim();
        let row = self
            .store
            .key_by_hash(&auth::key_hash(key))
            .await?
            .ok_or_else(|| ApiError::Unauthenticated("unknown or revoked API key".into()))?;
        let role = Role::parse(&row.role)
            .ok_or_else(|| ApiError::Internal(format!("stored role `{}`", row.role)))?;
        Ok(Caller {
            key_id: row.id,
            clinic_id: row.clinic_id,
            role,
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

    fn require_admin(caller: &Caller) -> Result<(), ApiError> {
        if caller.role == Role::Admin {
            Ok(())
        } else {
            Err(ApiError::Forbidden("this needs an admin key".into()))
        }
    }

    async fn audit(&self, caller: &Caller, action: &str, target: &str, detail: serde_json::Value) {
        if let Err(e) = self
            .store
            .audit(
                Some(&caller.clinic_id),
                Some(&caller.key_id),
                action,
                Some(target),
                detail,
            )
            .await
        {
            tracing::error!(error = %e, "audit log write failed");
        }
    }

    // ---- clinics and keys ----

    pub async fn create_clinic(
        &self,
        caller: &Caller,
        req: CreateClinic,
    ) -> Result<Clinic, ApiError> {
        Self::require_admin(caller)?;
        check_name("name", &req.name)?;
        if self.store.clinic_by_name(&req.name).await?.is_some() {
            return Err(ApiError::Conflict(format!(
                "a clinic named `{}` exists",
                req.name
            )));
        }
        let row = self
            .store
            .create_clinic(&auth::new_id("cli"), &req.name)
            .await?;
        self.audit(
            caller,
            "clinic.create",
            &row.id,
            serde_json::json!({"name": row.name}),
        )
        .await;
        Ok(Clinic {
            id: row.id,
            name: row.name,
            created_at: row.created_at,
        })
    }

    pub async fn list_clinics(&self, caller: &Caller) -> Result<Vec<Clinic>, ApiError> {
        Self::require_admin(caller)?;
        Ok(self
            .store
            .clinics()
            .await?
            .into_iter()
            .map(|c| Clinic {
                id: c.id,
                name: c.name,
                created_at: c.created_at,
            })
            .collect())
    }

    pub async fn create_key(
        &self,
        caller: &Caller,
        clinic_id: &str,
        req: CreateKey,
    ) -> Result<ApiKey, ApiError> {
        Self::require_admin(caller)?;
        if self.store.clinic(clinic_id).await?.is_none() {
            return Err(not_found("clinic", clinic_id));
        }
        if req.label.len() > 200 {
            return Err(ApiError::invalid("label", "at most 200 characters"));
        }
        match (req.role, &req.session_id) {
            (Role::Device, None) => {
                return Err(ApiError::invalid(
                    "session_id",
                    "a device key needs its session",
                ));
            }
            (Role::Device, Some(s)) => {
                self.store.session(clinic_id, s).await?.ok_or_else(|| {
                    ApiError::invalid(
                        "session_id",
                        format!("no session `{s}` in clinic `{clinic_id}`"),
                    )
                })?;
            }
            (_, Some(_)) => {
                return Err(ApiError::invalid(
                    "session_id",
                    "only a device key names a session",
                ));
            }
            _ => {}
        }
        let (key, hash) = auth::new_key().map_err(ApiError::Internal)?;
        let row = self
            .store
            .insert_key(
                &auth::new_id("key"),
                clinic_id,
                req.role.as_str(),
                &hash,
                req.session_id.as_deref(),
                &req.label,
            )
            .await?;
        self.audit(
            caller,
            "key.create",
            &row.id,
            serde_json::json!({"clinic_id": clinic_id, "role": row.role}),
        )
        .await;
        Ok(ApiKey {
            id: row.id,
            clinic_id: row.clinic_id,
            role: req.role,
            session_id: row.session_id,
            label: row.label,
            created_at: row.created_at,
            key: Some(key),
        })
    }

    pub async fn list_keys(
        &self,
        caller: &Caller,
        clinic_id: &str,
    ) -> Result<Vec<ApiKey>, ApiError> {
        Self::require_admin(caller)?;
        if self.store.clinic(clinic_id).await?.is_none() {
            return Err(not_found("clinic", clinic_id));
        }
        Ok(self
            .store
            .keys(clinic_id)
            .await?
            .into_iter()
            .filter_map(|k| {
                Some(ApiKey {
                    role: Role::parse(&k.role)?,
                    id: k.id,
                    clinic_id: k.clinic_id,
                    session_id: k.session_id,
                    label: k.label,
                    created_at: k.created_at,
                    key: None,
                })
            })
            .collect())
    }

    // ---- patients ----

    async fn arm_plant(&self, model: &str) -> Result<Arc<ArmPlant>, ApiError> {
        if let Some(a) = self.arms.lock().ok().and_then(|m| m.get(model).cloned()) {
            return Ok(a);
        }
        if model != "default" {
            return Err(ApiError::invalid(
                "model",
                format!("`{model}`: only `default` (the embedded arm) is served"),
            ));
        }
        let built = tokio::task::spawn_blocking(|| -> Result<_, String> {
            let plant = Plant::new(crate::model::default_arm::default_model())
                .map_err(|e| e.to_string())?;
            let eq = plant.passive_equilibrium(None).map_err(|e| e.to_string())?;
            Ok(Arc::new((Arc::new(plant), Arc::new(eq.x))))
        })
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))?
        .map_err(ApiError::Internal)?;
        if let Ok(mut m) = self.arms.lock() {
            m.entry(model.to_string()).or_insert_with(|| built.clone());
        }
        Ok(built)
    }

    /// The patient's arm for a session ([`PatientArm`]): with the day's profile stored in
    /// the session's configuration, the model compiled with that profile's strengths
    /// (`VirtualPatient::arm`) and its passive equilibrium; without one, the model's arm.
    async fn session_arm(
        &self,
        p: &PatientRow,
        row: &SessionRow,
    ) -> Result<Arc<PatientArm>, ApiError> {
        let cfg: SessionConfig =
            serde_json::from_str(&row.config_json).map_err(|e| corrupt("config", e))?;
        let base = self.arm_plant(&p.model).await?;
        let Some(profile) = cfg.profile else {
            return Ok(Arc::new(PatientArm {
                plant: base.0.clone(),
                x_rest: base.1.clone(),
            }));
        };
        let model = base.0.model();
        let patient = VirtualPatient::new(model, &profile, cfg.h_s).map_err(profile_error)?;
        let key = format!("{}:{:?}", p.model, patient.strength());
        let cached = self
            .day_arms
            .lock()
            .ok()
            .and_then(|m| m.get(&key).and_then(|(a, b)| a.upgrade().zip(b.upgrade())));
        let (plant, x_rest) = match cached {
            Some(a) => a,
            None => {
                let model = model.clone();
                let built = tokio::task::spawn_blocking(move || -> Result<_, String> {
                    let plant = patient.arm(&model).map_err(|e| e.to_string())?;
                    let eq = plant.passive_equilibrium(None).map_err(|e| e.to_string())?;
                    Ok((Arc::new(plant), Arc::new(eq.x)))
                })
                .await
                .map_err(|e| ApiError::Internal(e.to_string()))?
                .map_err(|e| ApiError::Internal(format!("the patient's arm: {e}")))?;
                if let Ok(mut m) = self.day_arms.lock() {
                    m.retain(|_, (a, _)| a.strong_count() > 0);
                    m.insert(key, (Arc::downgrade(&built.0), Arc::downgrade(&built.1)));
                }
                built
            }
        };
        Ok(Arc::new(PatientArm { plant, x_rest }))
    }

    pub async fn create_patient(
        &self,
        caller: &Caller,
        req: CreatePatient,
    ) -> Result<Patient, ApiError> {
        Self::require_staff(caller)?;
        check_name("name", &req.name)?;
        let model = req.model.unwrap_or_else(|| "default".into());
        let arm = self.arm_plant(&model).await?;
        let groups: Vec<String> =
            stim_groups(arm.0.model(), req.stim_groups.as_deref().unwrap_or(&[]))
                .map_err(|e| ApiError::invalid("stim_groups", e.to_string()))?
                .into_iter()
                .map(|g| g.name)
                .collect();
        if groups.len() > 32 {
            return Err(ApiError::invalid("stim_groups", "at most 32 groups"));
        }
        let limits = req.safety_limits.unwrap_or_default();
        let recruitment = req
            .recruitment
            .unwrap_or_else(|| vec![ChannelRecruitment::default(); groups.len()]);
        check_stimulation(&limits, &recruitment, groups.len(), &self.envelope)?;
        let emg = req.emg.unwrap_or_else(|| EmgSetup::default_for(&groups));
        emg.validate(&groups)?;
        let profile_json = match &req.profile {
            Some(p) => Some(check_profile(p, arm.0.model())?),
            None => None,
        };
        let now = now_rfc3339();
        let row = PatientRow {
            id: auth::new_id("pat"),
            clinic_id: caller.clinic_id.clone(),
            name: req.name,
            model,
            profile_json,
            safety_limits_json: serde_json::to_string(&limits).unwrap_or_default(),
            recruitment_json: serde_json::to_string(&recruitment).unwrap_or_default(),
            stim_groups_json: serde_json::to_string(&groups).unwrap_or_default(),
            emg_json: serde_json::to_string(&emg).unwrap_or_default(),
            created_at: now.clone(),
            updated_at: now,
            archived_at: None,
        };
        self.store.insert_patient(&row).await?;
        self.audit(caller, "patient.create", &row.id, serde_json::json!({}))
            .await;
        patient_dto(&row)
    }

    async fn patient_row(&self, caller: &Caller, id: &str) -> Result<PatientRow, ApiError> {
        self.store
            .patient(&caller.clinic_id, id)
            .await?
            .ok_or_else(|| not_found("patient", id))
    }

    pub async fn get_patient(&self, caller: &Caller, id: &str) -> Result<Patient, ApiError> {
        Self::require_staff(caller)?;
        patient_dto(&self.patient_row(caller, id).await?)
    }

    pub async fn list_patients(&self, caller: &Caller) -> Result<Vec<Patient>, ApiError> {
        Self::require_staff(caller)?;
        self.store
            .patients(&caller.clinic_id)
            .await?
            .iter()
            .map(patient_dto)
            .collect()
    }

    pub async fn update_patient(
        &self,
        caller: &Caller,
        id: &str,
        req: UpdatePatient,
    ) -> Result<Patient, ApiError> {
        Self::require_staff(caller)?;
        let mut row = self.patient_row(caller, id).await?;
        let s = decode_patient(&row)?;
        if let Some(n) = &req.name {
            check_name("name", n)?;
        }
        let stimulation_changed = req.safety_limits.is_some() || req.recruitment.is_some();
        let limits = req.safety_limits.unwrap_or(s.limits);
        let recruitment = req.recruitment.clone().unwrap_or(s.recruitment.clone());
        if stimulation_changed {
            check_stimulation(&limits, &recruitment, s.groups.len(), &self.envelope)?;
        }
        if let Some(e) = &req.emg {
            e.validate(&s.groups)?;
        }
        let profile_json = match &req.profile {
            Some(p) => Some(check_profile(
                p,
                self.arm_plant(&row.model).await?.0.model(),
            )?),
            None => None,
        };
        if let Some(n) = req.name {
            row.name = n;
        }
        if let Some(p) = profile_json {
            row.profile_json = Some(p);
        }
        row.safety_limits_json = serde_json::to_string(&limits).unwrap_or_default();
        row.recruitment_json = serde_json::to_string(&recruitment).unwrap_or_default();
        if let Some(e) = req.emg {
            row.emg_json = serde_json::to_string(&e).unwrap_or_default();
        }
        // The open sessions first: the PATCH returns only once every one of them obeys
        // the new limits, or fails with nothing changed.
        let live = if stimulation_changed {
            let old = (s.limits, s.recruitment.clone());
            let new = (limits, recruitment.clone());
            self.set_live_limits(id, s.groups.len(), old, new).await?
        } else {
            Vec::new()
        };
        if let Err(e) = self.store.update_patient(&row).await {
            self.revert_live_limits(&live, s.groups.len(), s.limits, &s.recruitment)
                .await;
            return Err(e.into());
        }
        let detail = if stimulation_changed {
            serde_json::json!({
                "safety_limits": { "old": s.limits, "new": limits },
                "recruitment": { "old": s.recruitment, "new": recruitment },
                "open_sessions_updated": live.iter().map(|h| h.id.clone()).collect::<Vec<_>>(),
            })
        } else {
            serde_json::json!({})
        };
        self.audit(caller, "patient.update", id, detail).await;
        self.get_patient(caller, id).await
    }

    /// The open sessions of patient `patient_id`.
    fn live_sessions_of(&self, patient_id: &str) -> Vec<Arc<SessionHandle>> {
        self.sessions
            .lock()
            .map(|m| {
                m.values()
                    .filter(|h| h.patient_id == patient_id)
                    .cloned()
                    .collect()
            })
            .unwrap_or_default()
    }

    /// New limits and recruitment into every open session of the patient; on any
    /// refusal the sessions already changed get `old` back and the error is returned.
    async fn set_live_limits(
        &self,
        patient_id: &str,
        groups: usize,
        old: (PatientLimits, Vec<ChannelRecruitment>),
        new: (PatientLimits, Vec<ChannelRecruitment>),
    ) -> Result<Vec<Arc<SessionHandle>>, ApiError> {
        let recruitment =
            Recruitment::new(new.1).map_err(|e| ApiError::invalid("recruitment", e.to_string()))?;
        let limits = new.0.for_channels(groups);
        let mut done = Vec::new();
        for h in self.live_sessions_of(patient_id) {
            match self.send_limits(&h, limits, &recruitment).await {
                Ok(()) => done.push(h),
                // A session whose thread has ended stimulates no more.
                Err(ApiError::Unavailable(_)) => {}
                Err(e) => {
                    self.revert_live_limits(&done, groups, old.0, &old.1).await;
                    return Err(e);
                }
            }
        }
        Ok(done)
    }

    async fn revert_live_limits(
        &self,
        sessions: &[Arc<SessionHandle>],
        groups: usize,
        limits: PatientLimits,
        recruitment: &[ChannelRecruitment],
    ) {
        let Ok(recruitment) = Recruitment::new(recruitment.to_vec()) else {
            return;
        };
        for h in sessions {
            if let Err(e) = self
                .send_limits(h, limits.for_channels(groups), &recruitment)
                .await
            {
                tracing::error!(session = %h.id, error = %e, "restoring the limits of an open session failed");
            }
        }
    }

    /// Limits and recruitment into one open session's loop, in force from its next update.
    async fn send_limits(
        &self,
        h: &SessionHandle,
        limits: SafetyLimits,
        recruitment: &Recruitment,
    ) -> Result<(), ApiError> {
        self.ask(h, |reply| Msg::SetLimits {
            limits,
            recruitment: recruitment.clone(),
            reply,
        })
        .await
        .and_then(|r| r.map_err(ApiError::from))
    }

    pub async fn archive_patient(&self, caller: &Caller, id: &str) -> Result<(), ApiError> {
        Self::require_staff(caller)?;
        let open = self
            .store
            .sessions_of(&caller.clinic_id, id)
            .await?
            .into_iter()
            .any(|s| s.status != "closed");
        if open {
            return Err(ApiError::Conflict(
                "the patient has an open session; close it first".into(),
            ));
        }
        if !self.store.archive_patient(&caller.clinic_id, id).await? {
            return Err(not_found("patient", id));
        }
        self.audit(caller, "patient.archive", id, serde_json::json!({}))
            .await;
        Ok(())
    }

    // ---- sessions ----

    /// A patient stored under a wider envelope (another deployment, an earlier
    /// configuration) may not be treated here until a clinician brings the limits
    /// inside this stimulator's range: 409 naming the field, nothing clamped.
    fn check_fits_envelope(&self, p: &PatientRow) -> Result<(), ApiError> {
        let s = decode_patient(p)?;
        check_stimulation(&s.limits, &s.recruitment, s.groups.len(), &self.envelope).map_err(|e| {
            ApiError::Precondition(format!(
                "the patient's stored settings do not fit this deployment's stimulator \
                     ({e}); PATCH the patient first"
            ))
        })
    }

    fn spec_for(&self, p: &PatientRow, cfg: &SessionConfig) -> Result<EngineSpec, ApiError> {
        let s = decode_patient(p)?;
        let recruitment = Recruitment::new(s.recruitment)
            .map_err(|e| ApiError::invalid("recruitment", e.to_string()))?;
        Ok(EngineSpec {
            limits: s.limits.for_channels(s.groups.len()),
            groups: s.groups,
            emg: s.emg,
            processor: crate::emg::ProcessorConfig::default(),
            recruitment,
            controller: crate::control::ControllerSettings::default(),
            update_hz: cfg.update_hz,
            h_s: cfg.h_s,
            aux_steps: 100,
            goal_wrist_m: cfg.goal_wrist_m,
            assist: AssistSettings {
                gain: cfg.assist_gain,
            },
            profile: cfg.profile.clone(),
        })
    }

    async fn load_ident(&self, version_id: &str) -> Result<Arc<Identified>, ApiError> {
        let json = self
            .store
            .version_ident_json(version_id)
            .await?
            .ok_or_else(|| not_found("model version", version_id))?;
        let id = tokio::task::spawn_blocking(move || Identified::from_json(&json))
            .await
            .map_err(|e| ApiError::Internal(e.to_string()))?
            .map_err(|e| corrupt("ident_json", e))?;
        Ok(Arc::new(id))
    }

    /// Start the actor of a stored session.
    async fn revive(self: Arc<Self>, row: &SessionRow) -> Result<Arc<SessionHandle>, ApiError> {
        let patient = self
            .store
            .patient(&row.clinic_id, &row.patient_id)
            .await?
            .ok_or_else(|| not_found("patient", &row.patient_id))?;
        let cfg: SessionConfig =
            serde_json::from_str(&row.config_json).map_err(|e| corrupt("config", e))?;
        let spec = Arc::new(self.spec_for(&patient, &cfg)?);
        let arm = self.session_arm(&patient, row).await?;
        let model = match &row.model_version_id {
            Some(v) => Some((v.clone(), self.load_ident(v).await?)),
            None => None,
        };
        let state: Option<EngineState> = row
            .state_json
            .as_deref()
            .and_then(|s| serde_json::from_str(s).ok());
        // A session that faulted stays faulted across restarts: it stimulates no more.
        let fault = (row.status == "faulted").then(|| {
            row.fault
                .clone()
                .unwrap_or_else(|| "the session faulted before the restart".into())
        });
        let tx = session::spawn(ActorInit {
            session_id: row.id.clone(),
            arm,
            spec: spec.clone(),
            model,
            state,
            fault,
            store: self.store.clone(),
            metrics: self.metrics.clone(),
            runtime: tokio::runtime::Handle::current(),
        })
        .map_err(|e| ApiError::Internal(format!("cannot start the session thread: {e}")))?;
        let handle = Arc::new(SessionHandle {
            id: row.id.clone(),
            clinic_id: row.clinic_id.clone(),
            patient_id: row.patient_id.clone(),
            tx,
            streaming: AtomicBool::new(false),
            counters: Default::default(),
            model_version_id: Mutex::new(row.model_version_id.clone()),
            spec,
        });
        if let Ok(mut m) = self.sessions.lock() {
            m.insert(row.id.clone(), handle.clone());
            self.metrics
                .active_sessions
                .store(m.len() as u64, Ordering::Relaxed);
        }
        Ok(handle)
    }

    pub async fn open_session(
        self: &Arc<Self>,
        caller: &Caller,
        patient_id: &str,
        req: OpenSession,
    ) -> Result<Session, ApiError> {
        Self::require_staff(caller)?;
        if self.is_draining() {
            return Err(ApiError::Unavailable("the server is shutting down".into()));
        }
        let patient = self.patient_row(caller, patient_id).await?;
        if let Some(g) = req.goal_wrist_m {
            if g.iter().any(|v| !v.is_finite() || v.abs() > 2.0) {
                return Err(ApiError::invalid(
                    "goal_wrist_m",
                    "needs 3 finite values within ±2 m",
                ));
            }
        }
        let opts = req.identification.clone().unwrap_or_default();
        jobs::check_options(&opts)?;
        let identify = req.identify.unwrap_or(true);
        let latest = self.store.latest_version(patient_id).await?;
        if !identify && latest.is_none() {
            return Err(ApiError::invalid(
                "identify",
                "the patient has no model version yet: the first session must identify",
            ));
        }
        let assist_gain = req.assist_gain.unwrap_or(1.0);
        check_assist_gain(assist_gain)?;
        let base_profile = match &patient.profile_json {
            Some(s) => Some(PatientProfile::from_json(s).map_err(|e| corrupt("profile", e))?),
            None => None,
        };
        let mut cfg = SessionConfig {
            goal_wrist_m: req.goal_wrist_m,
            update_hz: 30.0,
            h_s: 0.003,
            assist_gain,
            profile: base_profile.clone(),
        };
        // Check the settings build an engine before anything is stored.
        self.spec_for(&patient, &cfg)?;
        self.check_fits_envelope(&patient)?;
        let (status, model) = if identify {
            ("identifying", None)
        } else {
            ("ready", latest.as_ref().map(|v| v.id.as_str()))
        };
        let row = self
            .store
            .insert_session(
                &auth::new_id("ses"),
                &caller.clinic_id,
                patient_id,
                status,
                model,
                |ordinal| {
                    cfg.profile = base_profile.as_ref().map(|p| day_profile(p, ordinal));
                    serde_json::to_string(&cfg).unwrap_or_default()
                },
            )
            .await?;
        self.audit(
            caller,
            "session.open",
            &row.id,
            serde_json::json!({"patient_id": patient_id, "identify": identify}),
        )
        .await;
        self.clone().revive(&row).await?;
        if identify {
            self.start_identification(caller, &row.id, opts).await?;
        }
        self.get_session(caller, &row.id).await
    }

    fn handle(&self, id: &str) -> Option<Arc<SessionHandle>> {
        self.sessions.lock().ok().and_then(|m| m.get(id).cloned())
    }

    async fn session_row(&self, caller: &Caller, id: &str) -> Result<SessionRow, ApiError> {
        if !caller.may_use_session(id) {
            return Err(not_found("session", id));
        }
        self.store
            .session(&caller.clinic_id, id)
            .await?
            .ok_or_else(|| not_found("session", id))
    }

    /// The live session for a caller, or why there is none.
    pub async fn live_session(
        &self,
        caller: &Caller,
        id: &str,
    ) -> Result<Arc<SessionHandle>, ApiError> {
        let row = self.session_row(caller, id).await?;
        match row.status.as_str() {
            "closed" => return Err(ApiError::Precondition(format!("session `{id}` is closed"))),
            "faulted" => {
                return Err(ApiError::Precondition(format!(
                    "session `{id}` faulted: {}",
                    row.fault.unwrap_or_default()
                )));
            }
            _ => {}
        }
        self.handle(id)
            .ok_or_else(|| ApiError::Unavailable(format!("session `{id}` is not loaded")))
    }

    async fn ask<T>(
        &self,
        h: &SessionHandle,
        make: impl FnOnce(oneshot::Sender<T>) -> Msg,
    ) -> Result<T, ApiError> {
        let (reply, rx) = oneshot::channel();
        h.tx.send(make(reply))
            .await
            .map_err(|_| ApiError::Unavailable("the session's thread has ended".into()))?;
        rx.await
            .map_err(|_| ApiError::Unavailable("the session's thread has ended".into()))
    }

    pub async fn get_session(&self, caller: &Caller, id: &str) -> Result<Session, ApiError> {
        let row = self.session_row(caller, id).await?;
        let patient = self
            .store
            .patient(&caller.clinic_id, &row.patient_id)
            .await?;
        let (groups, emg) = match &patient {
            Some(p) => {
                let s = decode_patient(p)?;
                (s.groups, s.emg)
            }
            None => (Vec::new(), EmgSetup::default_for(&[])),
        };
        let cfg: SessionConfig =
            serde_json::from_str(&row.config_json).map_err(|e| corrupt("config", e))?;
        let handle = if row.status == "closed" {
            None
        } else {
            self.handle(id)
        };
        let live = match &handle {
            Some(h) => self.ask(h, |reply| Msg::Summary { reply }).await.ok(),
            None => None,
        };
        let job = self.store.jobs_of_session(id).await?.pop().map(|j| j.id);
        let c = handle.as_ref().map(|h| &h.counters);
        let get = |f: fn(&session::Counters) -> &std::sync::atomic::AtomicU64| {
            c.map_or(0, |c| f(c).load(Ordering::Relaxed))
        };
        // A fault seen live but not yet written shows at once.
        let (status, fault) = match live.as_ref().and_then(|l| l.fault.clone()) {
            Some(f) => ("faulted".to_string(), Some(f)),
            None => (row.status.clone(), row.fault.clone()),
        };
        Ok(Session {
            id: row.id.clone(),
            patient_id: row.patient_id.clone(),
            ordinal: row.ordinal,
            status,
            model_version_id: handle
                .as_ref()
                .and_then(|h| h.model_version())
                .or(row.model_version_id.clone()),
            identification_job_id: job,
            fault,
            opened_at: row.opened_at.clone(),
            closed_at: row.closed_at.clone(),
            stim_groups: groups,
            emg_channels: emg.channel_groups.len(),
            emg_fs_hz: emg.fs_hz,
            assist_gain: cfg.assist_gain,
            profile: cfg
                .profile
                .as_ref()
                .and_then(|p| serde_json::to_value(p).ok()),
            t_s: live.as_ref().map(|l| l.t_s),
            q_rad: live.as_ref().map(|l| l.q_rad.clone()),
            wrist_m: live.as_ref().map(|l| l.wrist_m),
            updates: live.as_ref().map(|l| l.updates),
            u_applied: live.as_ref().map(|l| l.u_applied.clone()),
            stats: SessionStats {
                frames_accepted: get(|c| &c.frames_accepted),
                frames_duplicate: get(|c| &c.frames_duplicate),
                frames_out_of_order: get(|c| &c.frames_out_of_order),
                stalls: get(|c| &c.stalls),
                streaming: handle
                    .as_ref()
                    .is_some_and(|h| h.streaming.load(Ordering::Relaxed)),
            },
        })
    }

    pub async fn list_sessions(
        &self,
        caller: &Caller,
        patient_id: &str,
    ) -> Result<Vec<Session>, ApiError> {
        Self::require_staff(caller)?;
        self.patient_row(caller, patient_id).await?;
        let rows = self
            .store
            .sessions_of(&caller.clinic_id, patient_id)
            .await?;
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            out.push(self.get_session(caller, &r.id).await?);
        }
        Ok(out)
    }

    pub async fn close_session(&self, caller: &Caller, id: &str) -> Result<Session, ApiError> {
        Self::require_staff(caller)?;
        let row = self.session_row(caller, id).await?;
        if row.status == "closed" {
            return Err(ApiError::Precondition(format!(
                "session `{id}` is already closed"
            )));
        }
        if let Some(h) = self.handle(id) {
            if let Ok(state) = self.ask(&h, |reply| Msg::Close { reply }).await {
                let json = serde_json::to_string(&state).unwrap_or_default();
                self.store.set_session_state(id, &json).await?;
            }
            if let Ok(mut m) = self.sessions.lock() {
                m.remove(id);
                self.metrics
                    .active_sessions
                    .store(m.len() as u64, Ordering::Relaxed);
            }
        }
        for j in self.store.jobs_of_session(id).await? {
            if matches!(j.status.as_str(), "queued" | "running") {
                self.jobs.cancel(&j.id);
                self.store
                    .end_job(&j.id, "cancelled", "the session was closed")
                    .await?;
            }
        }
        self.store.set_session_status(id, "closed", None).await?;
        self.audit(caller, "session.close", id, serde_json::json!({}))
            .await;
        self.get_session(caller, id).await
    }

    /// Stop a session's stimulation at once (stream stall, disconnect, drain).
    pub async fn stop_stimulation(&self, h: &SessionHandle, reason: StopReason) -> Option<Stopped> {
        self.ask(h, |reply| Msg::Stop { reason, reply }).await.ok()
    }

    // ---- stepping and EMG batches ----

    pub async fn step(
        &self,
        caller: &Caller,
        id: &str,
        req: StepRequest,
    ) -> Result<StateSummary, ApiError> {
        Self::require_staff(caller)?;
        let h = self.live_session(caller, id).await?;
        if h.streaming.load(Ordering::SeqCst) {
            return Err(ApiError::Precondition(
                "an EMG stream is open on this session: manual steps would bypass it; end the stream first".into(),
            ));
        }
        let s = self
            .ask(&h, |reply| Msg::Step {
                steps: req.steps,
                u: req.excitation,
                hand_force_n: req.hand_force_n.unwrap_or([0.0; 3]),
                reply,
            })
            .await??;
        Ok(StateSummary {
            t_s: s.t_s,
            q_rad: s.q_rad,
            wrist_m: s.wrist_m,
            updates: s.updates,
            u_applied: s.u_applied,
        })
    }

    /// Feed one block of EMG to a session; the control updates it completed.
    pub async fn emg_block(
        &self,
        h: &SessionHandle,
        block: engine::EmgBlock,
        received: std::time::Instant,
    ) -> Result<Vec<Update>, ApiError> {
        let ups = self
            .ask(h, |reply| Msg::Emg {
                block,
                received,
                reply,
            })
            .await??;
        let version = h.model_version();
        Ok(ups
            .into_iter()
            .map(|(u, latency_us)| Update {
                update_index: u.update_index,
                t_s: u.t_s,
                commands: u.commands,
                wrist_error_m: u.wrist_error_m,
                wrist_error_norm_m: u.wrist_error_norm_m,
                voluntary_share: u.voluntary_share,
                shadow_divergence_m: u.shadow_divergence_m,
                model_version_id: version.clone(),
                server_latency_us: latency_us,
            })
            .collect())
    }

    pub async fn emg_batch(
        &self,
        caller: &Caller,
        id: &str,
        req: EmgBatch,
    ) -> Result<EmgResult, ApiError> {
        let received = std::time::Instant::now();
        let h = self.live_session(caller, id).await?;
        if h.streaming.load(Ordering::Relaxed) {
            return Err(ApiError::Conflict(format!(
                "session `{id}` is streaming over gRPC"
            )));
        }
        let block = engine::EmgBlock {
            samples: req.channels,
            pulses: req
                .pulses
                .iter()
                .map(|p| crate::emg::Pulse {
                    channel: p.channel,
                    frame: p.sample_index,
                })
                .collect(),
            measured_wrist_m: req.measured.as_ref().map(|m| m.wrist_m.clone()),
            measured_q_rad: req.measured.map(|m| m.q_rad),
        };
        Ok(EmgResult {
            updates: self.emg_block(&h, block, received).await?,
        })
    }

    // ---- telemetry ----

    fn range(q: &TimeRange) -> Result<(f64, f64, i64), ApiError> {
        let from = q.from_s.unwrap_or(0.0);
        let to = q.to_s.unwrap_or(f64::MAX);
        if !from.is_finite() {
            return Err(ApiError::invalid("from_s", "must be finite"));
        }
        if to.is_nan() || to < from {
            return Err(ApiError::invalid("to_s", "must be ≥ from_s"));
        }
        let limit = q.limit.unwrap_or(10_000);
        if !(1..=100_000).contains(&limit) {
            return Err(ApiError::invalid("limit", "must be in [1, 100000]"));
        }
        Ok((from, to, limit))
    }

    pub async fn telemetry(
        &self,
        caller: &Caller,
        id: &str,
        q: TimeRange,
    ) -> Result<Vec<TelemetryPoint>, ApiError> {
        let (from, to, limit) = Self::range(&q)?;
        self.session_row(caller, id).await?;
        self.store.flush().await;
        Ok(self
            .store
            .telemetry(id, from, to, limit)
            .await?
            .into_iter()
            .map(|r| TelemetryPoint {
                update_index: r.update_index,
                t_s: r.t_s,
                wrist_m: serde_json::from_str(&r.wrist_json).unwrap_or([f64::NAN; 3]),
                wrist_error_m: r.wrist_error_m,
                voluntary_share: r.voluntary_share,
                u: serde_json::from_str(&r.u_json).unwrap_or_default(),
                latency_us: r.latency_us,
            })
            .collect())
    }

    pub async fn stimulation_log(
        &self,
        caller: &Caller,
        id: &str,
        q: TimeRange,
    ) -> Result<Vec<StimulationEntry>, ApiError> {
        let (from, to, limit) = Self::range(&q)?;
        self.session_row(caller, id).await?;
        self.store.flush().await;
        Ok(self
            .store
            .stimulation_log(id, from, to, limit)
            .await?
            .into_iter()
            .map(|r| StimulationEntry {
                t_s: r.t_s,
                reason: r.reason,
                commands: serde_json::from_str(&r.commands_json).unwrap_or_default(),
                logged_at: r.logged_at,
            })
            .collect())
    }
}
