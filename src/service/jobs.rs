//! Identification and reaching jobs. CPU work runs on a dedicated rayon pool (all cores
//! but one by default) inside `spawn_blocking`, one identification at a time, so that a
//! long job neither blocks the async runtime nor takes every core from the sessions'
//! control ticks.
//!
//! A job's result is written in one transaction (the new immutable model version, the
//! job succeeded, the session using it); a job killed before that leaves no version, and
//! the next start marks it failed ([`crate::store::Store::fail_interrupted_jobs`]).
//!
//! The first identification of a patient runs the full protocol (`ident::identify`'s
//! collect, then fit). Later ones re-identify from the patient's latest version
//! (`ident::reident::reidentify`: the reduced protocol with the previous posterior as
//! prior, or the full one when the check targets say it is not enough); the version names
//! the protocol that was kept (`full` or `reduced`) and why, and its metrics carry the
//! check errors. Both run on the session's arm (the day's patient), and both stop within
//! about one target once the job is cancelled (the `*_cancellable` variants: the flag is
//! checked before each target), so a cancelled job frees the pool at once and writes no
//! version.

use super::types::*;
use super::{ApiError, Service, auth, not_found};
use crate::control::ArmKnowledge;
use crate::control::feasibility::{FeasibilitySettings, build_map};
use crate::control::follower::{FollowerSettings, random_starts, reach};
use crate::ident::gp::FitOptions;
use crate::ident::identify::{self, IdentError, IdentSettings, Identified};
use crate::ident::reident::{ReidentSettings, reidentify_cancellable};
use crate::ident::targets::GridSpec;
use crate::sim::Plant;
use crate::store::{JobRow, NewVersion, ReachRow, now_rfc3339};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Progress of a job, for watchers (the gRPC progress stream).
#[derive(Debug, Clone, PartialEq)]
pub struct JobProgress {
    pub status: String,
    pub done: usize,
    pub total: usize,
    pub model_version_id: Option<String>,
    pub error: Option<String>,
}

pub(super) struct JobLive {
    done: AtomicUsize,
    total: AtomicUsize,
    cancelled: AtomicBool,
    progress: tokio::sync::watch::Sender<JobProgress>,
}

pub(super) struct Jobs {
    pool: Arc<rayon::ThreadPool>,
    slots: Arc<tokio::sync::Semaphore>,
    live: Mutex<HashMap<String, Arc<JobLive>>>,
}

impl Jobs {
    pub(super) fn new(threads: usize) -> Result<Jobs, ApiError> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .thread_name(|i| format!("ident-{i}"))
            .build()
            .map_err(|e| ApiError::Internal(format!("identification pool: {e}")))?;
        Ok(Jobs {
            pool: Arc::new(pool),
            slots: Arc::new(tokio::sync::Semaphore::new(1)),
            live: Mutex::new(HashMap::new()),
        })
    }

    pub(super) fn cancel(&self, id: &str) {
        if let Some(j) = self.live.lock().ok().and_then(|m| m.get(id).cloned()) {
            j.cancelled.store(true, Ordering::SeqCst);
        }
    }

    fn get(&self, id: &str) -> Option<Arc<JobLive>> {
        self.live.lock().ok().and_then(|m| m.get(id).cloned())
    }
}

/// Largest training grid a request may ask for (10³).
const MAX_TARGETS: usize = 1000;

pub(super) fn check_options(o: &IdentOptions) -> Result<(), ApiError> {
    if let Some(t) = o.targets {
        if !(8..=MAX_TARGETS).contains(&t) {
            return Err(ApiError::invalid(
                "identification.targets",
                format!("{t}: must be in [8, {MAX_TARGETS}]"),
            ));
        }
    }
    if let Some(h) = o.held_out_per_axis {
        if !(2..=6).contains(&h) {
            return Err(ApiError::invalid(
                "identification.held_out_per_axis",
                format!("{h}: must be in [2, 6]"),
            ));
        }
    }
    Ok(())
}

fn job_dto(j: JobRow) -> IdentJob {
    IdentJob {
        settings: serde_json::from_str(&j.settings_json).unwrap_or(serde_json::Value::Null),
        id: j.id,
        session_id: j.session_id,
        patient_id: j.patient_id,
        status: j.status,
        protocol: j.protocol,
        reason: j.reason,
        parent_version_id: j.parent_version_id,
        progress_done: j.progress_done,
        progress_total: j.progress_total,
        error: j.error,
        model_version_id: j.model_version_id,
        created_at: j.created_at,
        started_at: j.started_at,
        finished_at: j.finished_at,
    }
}

fn version_dto(v: crate::store::VersionRow, ident: Option<serde_json::Value>) -> ModelVersion {
    ModelVersion {
        metrics: serde_json::from_str(&v.metrics_json).unwrap_or(serde_json::Value::Null),
        id: v.id,
        patient_id: v.patient_id,
        parent_version_id: v.parent_version_id,
        session_id: v.session_id,
        job_id: v.job_id,
        protocol: v.protocol,
        reason: v.reason,
        data_hash: v.data_hash,
        model_hash: v.model_hash,
        created_at: v.created_at,
        ident,
    }
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// What an identification job produced.
struct Outcome {
    identified: Identified,
    /// The protocol that was run (`full`, or `reduced` for a re-identification that the
    /// check targets accepted) and why.
    protocol: String,
    reason: String,
    /// Re-identification figures for the version's metrics (check errors, time).
    reident: Option<serde_json::Value>,
}

/// The identification itself (blocking; run on the identification pool), on `plant`, the
/// patient's arm for the session. With a parent version, the re-identification of
/// [`crate::ident::reident`] (default settings, with `settings` as its full protocol);
/// without, the full protocol. Either stops with [`IdentError::Cancelled`] within about
/// one target once the job's cancel flag is set.
fn run_identification(
    plant: &Plant,
    group_names: &[String],
    settings: &IdentSettings,
    parent: Option<&Identified>,
    ordinal: i64,
    live: &JobLive,
) -> Result<Outcome, IdentError> {
    let progress = |done: usize, total: usize| {
        live.done.store(done, Ordering::Relaxed);
        live.total.store(total, Ordering::Relaxed);
    };
    let options = FitOptions::default();
    match parent {
        Some(previous) => {
            let reident = ReidentSettings {
                full: settings.clone(),
                ..ReidentSettings::default()
            };
            let r = reidentify_cancellable(
                plant.model(),
                plant,
                previous,
                &reident,
                &options,
                &progress,
                &live.cancelled,
            )?;
            let finite = |v: f64| v.is_finite().then_some(v);
            Ok(Outcome {
                protocol: r.protocol.as_str().into(),
                reason: format!("session {ordinal}: {}", r.reason),
                reident: Some(serde_json::json!({
                    "check_error": finite(r.check_error),
                    "stale_check_error": finite(r.stale_check_error),
                    "max_check_error": reident.max_check_error,
                    "targets_run": r.targets_run,
                    "patient_time_s": r.patient_time_s,
                    "full_patient_time_s": r.full_patient_time_s,
                })),
                identified: r.identified,
            })
        }
        None => {
            let groups = identify::stim_groups(plant.model(), group_names)?;
            let data = identify::collect_cancellable(
                plant,
                settings,
                &groups,
                &progress,
                &live.cancelled,
            )?;
            if live.cancelled.load(Ordering::SeqCst) {
                return Err(IdentError::Cancelled);
            }
            let identified = identify::fit(plant.model(), settings, &groups, data, &options, None)?;
            Ok(Outcome {
                identified,
                protocol: "full".into(),
                reason: format!(
                    "session {ordinal}: first identification of the patient (no previous model)"
                ),
                reident: None,
            })
        }
    }
}

impl Service {
    pub async fn start_identification(
        self: &Arc<Self>,
        caller: &super::auth::Caller,
        session_id: &str,
        opts: IdentOptions,
    ) -> Result<IdentJob, ApiError> {
        Self::require_staff(caller)?;
        check_options(&opts)?;
        if self.is_draining() {
            return Err(ApiError::Unavailable("the server is shutting down".into()));
        }
        let row = self.session_row(caller, session_id).await?;
        if row.status == "closed" || row.status == "faulted" {
            return Err(ApiError::Precondition(format!(
                "session `{session_id}` is {}",
                row.status
            )));
        }
        if self
            .store
            .jobs_of_session(session_id)
            .await?
            .iter()
            .any(|j| matches!(j.status.as_str(), "queued" | "running"))
        {
            return Err(ApiError::Conflict(format!(
                "session `{session_id}` already has an identification job running"
            )));
        }
        let patient = self.patient_row(caller, &row.patient_id).await?;
        let groups: Vec<String> = serde_json::from_str(&patient.stim_groups_json)
            .map_err(|e| super::corrupt("stim_groups", e))?;
        let parent = self.store.latest_version(&row.patient_id).await?;
        let settings = IdentSettings {
            grid: GridSpec::with_total(opts.targets.unwrap_or(64)),
            held_out_per_axis: opts.held_out_per_axis.unwrap_or(3),
            ..IdentSettings::default()
        };
        // What the job will run; a re-identification names the protocol it kept (reduced
        // or full) and why when it ends.
        let (protocol, reason) = match &parent {
            Some(p) => (
                "reident",
                format!(
                    "session {}: re-identification from version {}: the reduced protocol, or the full one if its check targets ask for it",
                    row.ordinal, p.id
                ),
            ),
            None => (
                "full",
                format!(
                    "session {}: first identification of the patient (no previous model)",
                    row.ordinal
                ),
            ),
        };
        let job = JobRow {
            id: auth::new_id("job"),
            clinic_id: caller.clinic_id.clone(),
            session_id: session_id.into(),
            patient_id: row.patient_id.clone(),
            status: "queued".into(),
            protocol: protocol.into(),
            reason,
            parent_version_id: parent.as_ref().map(|p| p.id.clone()),
            settings_json: serde_json::to_string(&settings).unwrap_or_default(),
            progress_done: 0,
            progress_total: 0,
            error: None,
            model_version_id: None,
            created_at: now_rfc3339(),
            started_at: None,
            finished_at: None,
        };
        self.store.insert_job(&job).await?;
        self.audit(
            caller,
            "identification.start",
            &job.id,
            serde_json::json!({"session_id": session_id, "protocol": protocol}),
        )
        .await;
        let parent_ident = match &parent {
            Some(p) => Some(self.load_ident(&p.id).await?),
            None => None,
        };
        let arm = self.session_arm(&patient, &row).await?;
        let (progress, _) = tokio::sync::watch::channel(JobProgress {
            status: "queued".into(),
            done: 0,
            total: 0,
            model_version_id: None,
            error: None,
        });
        let live = Arc::new(JobLive {
            done: AtomicUsize::new(0),
            total: AtomicUsize::new(0),
            cancelled: AtomicBool::new(false),
            progress,
        });
        if let Ok(mut m) = self.jobs.live.lock() {
            m.insert(job.id.clone(), live.clone());
        }
        let service = self.clone();
        let job_id = job.id.clone();
        let session = session_id.to_string();
        let patient_id = row.patient_id.clone();
        let clinic_id = caller.clinic_id.clone();
        let parent_id = job.parent_version_id.clone();
        let ordinal = row.ordinal;
        tokio::spawn(async move {
            let finish = |status: &str, version: Option<String>, error: Option<String>| {
                let p = live.progress.borrow().clone();
                live.progress.send_replace(JobProgress {
                    status: status.into(),
                    model_version_id: version,
                    error,
                    ..p
                });
            };
            let Ok(_permit) = service.jobs.slots.clone().acquire_owned().await else {
                return;
            };
            match service.store.start_job(&job_id).await {
                Ok(true) => {}
                _ => {
                    finish(
                        "cancelled",
                        None,
                        Some("cancelled before it started".into()),
                    );
                    return;
                }
            }
            service
                .metrics
                .ident_jobs_running
                .fetch_add(1, Ordering::Relaxed);
            live.progress.send_modify(|p| p.status = "running".into());
            let finished = Arc::new(AtomicBool::new(false));
            let poller = {
                let (service, live, finished, job_id) = (
                    service.clone(),
                    live.clone(),
                    finished.clone(),
                    job_id.clone(),
                );
                tokio::spawn(async move {
                    let mut last = (usize::MAX, usize::MAX);
                    while !finished.load(Ordering::SeqCst) {
                        tokio::time::sleep(Duration::from_millis(250)).await;
                        let now = (
                            live.done.load(Ordering::Relaxed),
                            live.total.load(Ordering::Relaxed),
                        );
                        if now != last {
                            last = now;
                            let _ = service.store.job_progress(&job_id, now.0, now.1).await;
                            live.progress.send_modify(|p| {
                                p.done = now.0;
                                p.total = now.1;
                            });
                        }
                    }
                })
            };
            let pool = service.jobs.pool.clone();
            let plant = arm.plant.clone();
            let live2 = live.clone();
            let settings2 = settings.clone();
            // Err((cancelled, why)).
            let result = tokio::task::spawn_blocking(move || {
                pool.install(|| {
                    run_identification(
                        &plant,
                        &groups,
                        &settings2,
                        parent_ident.as_deref(),
                        ordinal,
                        &live2,
                    )
                })
            })
            .await
            .map_err(|e| (false, format!("the job panicked: {e}")))
            .and_then(|r| r.map_err(|e| (matches!(e, IdentError::Cancelled), e.to_string())));
            // The work has ended (the gauge counts jobs using the pool).
            service
                .metrics
                .ident_jobs_running
                .fetch_sub(1, Ordering::Relaxed);
            finished.store(true, Ordering::SeqCst);
            let _ = poller.await;
            match result {
                Ok(outcome) => {
                    let id = outcome.identified;
                    let mut metrics = serde_json::json!({
                        "validation": id.validation,
                        "targets_used": id.targets_used,
                        "targets_flagged": id.targets_flagged,
                        "held_out": id.data.held_out.len(),
                    });
                    if let (Some(m), Some(r)) = (metrics.as_object_mut(), outcome.reident) {
                        m.insert("reident".into(), r);
                    }
                    let data_json = serde_json::to_string(&id.data).unwrap_or_default();
                    let version = NewVersion {
                        id: auth::new_id("mv"),
                        clinic_id,
                        patient_id,
                        parent_version_id: parent_id,
                        session_id: session.clone(),
                        job_id: job_id.clone(),
                        protocol: outcome.protocol,
                        reason: outcome.reason,
                        data_hash: sha256_hex(data_json.as_bytes()),
                        model_hash: id.model_hash.clone(),
                        metrics_json: metrics.to_string(),
                        ident_json: id.to_json(),
                    };
                    match service.store.complete_job(&version).await {
                        Ok(true) => {
                            tracing::info!(job = %job_id, model_version = %version.id, "identification succeeded");
                            service.metrics.ident_job_done("succeeded");
                            if let Some(h) = service.handle(&session) {
                                if let Ok(mut g) = h.model_version_id.lock() {
                                    *g = Some(version.id.clone());
                                }
                                let _ =
                                    h.tx.send(super::session::Msg::SetModel {
                                        version_id: version.id.clone(),
                                        ident: Arc::new(id),
                                    })
                                    .await;
                            }
                            live.progress.send_modify(|p| p.done = p.total);
                            finish("succeeded", Some(version.id), None);
                        }
                        Ok(false) => {
                            service.metrics.ident_job_done("cancelled");
                            finish("cancelled", None, Some("cancelled".into()));
                        }
                        Err(e) => {
                            let why = format!("storing the result failed: {e}");
                            let _ = service.store.end_job(&job_id, "failed", &why).await;
                            service.metrics.ident_job_done("failed");
                            finish("failed", None, Some(why));
                        }
                    }
                }
                Err((cancelled, why)) => {
                    let cancelled = cancelled || live.cancelled.load(Ordering::SeqCst);
                    let status = if cancelled { "cancelled" } else { "failed" };
                    if !cancelled {
                        tracing::warn!(job = %job_id, error = %why, "identification failed");
                    }
                    let _ = service.store.end_job(&job_id, status, &why).await;
                    service.metrics.ident_job_done(status);
                    finish(status, None, Some(why));
                }
            }
            if let Ok(mut m) = service.jobs.live.lock() {
                m.remove(&job_id);
            }
        });
        self.get_job(caller, &job.id).await
    }

    pub async fn get_job(
        &self,
        caller: &super::auth::Caller,
        id: &str,
    ) -> Result<IdentJob, ApiError> {
        Self::require_staff(caller)?;
        let j = self
            .store
            .job(&caller.clinic_id, id)
            .await?
            .ok_or_else(|| not_found("identification job", id))?;
        let mut dto = job_dto(j);
        if let Some(l) = self.jobs.get(id) {
            if dto.status == "running" {
                dto.progress_done = l.done.load(Ordering::Relaxed) as i64;
                dto.progress_total = l.total.load(Ordering::Relaxed) as i64;
            }
        }
        Ok(dto)
    }

    /// A receiver of the job's progress, if it is still live.
    pub async fn watch_job(
        &self,
        caller: &super::auth::Caller,
        id: &str,
    ) -> Result<Option<tokio::sync::watch::Receiver<JobProgress>>, ApiError> {
        self.get_job(caller, id).await?;
        Ok(self.jobs.get(id).map(|l| l.progress.subscribe()))
    }

    pub async fn cancel_job(
        &self,
        caller: &super::auth::Caller,
        id: &str,
    ) -> Result<IdentJob, ApiError> {
        let j = self.get_job(caller, id).await?;
        if !matches!(j.status.as_str(), "queued" | "running") {
            return Err(ApiError::Precondition(format!(
                "job `{id}` has already ended ({})",
                j.status
            )));
        }
        self.jobs.cancel(id);
        self.store
            .end_job(
                id,
                "cancelled",
                &format!("cancelled by key {}", caller.key_id),
            )
            .await?;
        self.audit(caller, "identification.cancel", id, serde_json::json!({}))
            .await;
        self.get_job(caller, id).await
    }

    // ---- model versions ----

    pub async fn list_versions(
        &self,
        caller: &super::auth::Caller,
        patient_id: &str,
    ) -> Result<Vec<ModelVersion>, ApiError> {
        Self::require_staff(caller)?;
        self.patient_row(caller, patient_id).await?;
        Ok(self
            .store
            .versions_of(&caller.clinic_id, patient_id)
            .await?
            .into_iter()
            .map(|v| version_dto(v, None))
            .collect())
    }

    pub async fn get_version(
        &self,
        caller: &super::auth::Caller,
        id: &str,
        include_ident: bool,
    ) -> Result<ModelVersion, ApiError> {
        let v = self
            .store
            .version(&caller.clinic_id, id)
            .await?
            .ok_or_else(|| not_found("model version", id))?;
        if caller.role == super::auth::Role::Device {
            // A device may read the version its own session uses.
            let ok = match &caller.session_id {
                Some(s) => self.handle(s).and_then(|h| h.model_version()).as_deref() == Some(id),
                None => false,
            };
            if !ok {
                return Err(not_found("model version", id));
            }
        }
        let ident = if include_ident {
            let json = self.store.version_ident_json(id).await?.unwrap_or_default();
            Some(serde_json::from_str(&json).map_err(|e| super::corrupt("ident_json", e))?)
        } else {
            None
        };
        Ok(version_dto(v, ident))
    }

    pub async fn compare_versions(
        &self,
        caller: &super::auth::Caller,
        a: &str,
        b: &str,
    ) -> Result<ModelComparison, ApiError> {
        Self::require_staff(caller)?;
        let va = self
            .store
            .version(&caller.clinic_id, a)
            .await?
            .ok_or_else(|| not_found("model version", a))?;
        let vb = self
            .store
            .version(&caller.clinic_id, b)
            .await?
            .ok_or_else(|| not_found("model version", b))?;
        if va.patient_id != vb.patient_id {
            return Err(ApiError::invalid(
                "b",
                "the two versions belong to different patients",
            ));
        }
        let all = self
            .store
            .versions_of(&caller.clinic_id, &va.patient_id)
            .await?;
        let parent: HashMap<&str, Option<&str>> = all
            .iter()
            .map(|v| (v.id.as_str(), v.parent_version_id.as_deref()))
            .collect();
        let descends = |from: &str, to: &str| {
            let mut cur = Some(from);
            while let Some(c) = cur {
                if c == to {
                    return true;
                }
                cur = parent.get(c).copied().flatten();
            }
            false
        };
        let related = descends(b, a) || descends(a, b);
        let ia = self.load_ident(a).await?;
        let ib = self.load_ident(b).await?;
        let (held_out, diffs) = tokio::task::spawn_blocking(move || -> Result<_, String> {
            let (pa, ma) = ia.torque_models().map_err(|e| e.to_string())?;
            let (pb, mb) = ib.torque_models().map_err(|e| e.to_string())?;
            let configs: Vec<[f64; 5]> = ia.data.training.iter().filter(|s| s.flag.is_none()).map(|s| s.config_rad).collect();
            let rms = |x: &crate::ident::gp::TorqueModel, y: &crate::ident::gp::TorqueModel| {
                let mut s = 0.0;
                for c in &configs {
                    let (p, q) = (x.predict_mean(c), y.predict_mean(c));
                    s += (0..4).map(|k| (p[k] - q[k]).powi(2)).sum::<f64>();
                }
                (s / (configs.len().max(1) * 4) as f64).sqrt()
            };
            let mut diffs = serde_json::Map::new();
            diffs.insert("passive".into(), rms(&pa, &pb).into());
            for ((g, x), y) in ia.groups.iter().zip(&ma).zip(&mb) {
                diffs.insert(g.name.clone(), rms(x, y).into());
            }
            let mut held = serde_json::Map::new();
            for (k, v) in &ia.validation {
                held.insert(k.clone(), serde_json::json!({"a": v.semiparametric, "b": ib.validation.get(k).map(|w| w.semiparametric)}));
            }
            Ok((serde_json::Value::Object(held), serde_json::Value::Object(diffs)))
        })
        .await
        .map_err(|e| ApiError::Internal(e.to_string()))?
        .map_err(ApiError::Internal)?;
        Ok(ModelComparison {
            a: a.into(),
            b: b.into(),
            related,
            held_out_error: held_out,
            prediction_rms_diff_nm: diffs,
        })
    }

    // ---- reaching runs ----

    pub async fn start_reach(
        self: &Arc<Self>,
        caller: &super::auth::Caller,
        session_id: &str,
        req: StartReach,
    ) -> Result<ReachRun, ApiError> {
        Self::require_staff(caller)?;
        if req.to_m.iter().any(|v| !v.is_finite() || v.abs() > 2.0) {
            return Err(ApiError::invalid(
                "to_m",
                "needs 3 finite values within ±2 m",
            ));
        }
        if let Some(f) = req.from_m {
            if f.iter().any(|v| !v.is_finite() || v.abs() > 2.0) {
                return Err(ApiError::invalid(
                    "from_m",
                    "needs 3 finite values within ±2 m",
                ));
            }
        }
        let counts = req.feasibility_counts.unwrap_or([6, 5, 4]);
        if counts.contains(&0) || counts.iter().product::<usize>() > 2000 {
            return Err(ApiError::invalid(
                "feasibility_counts",
                "each ≥ 1, at most 2000 points",
            ));
        }
        let min_d = req.min_distance_m.unwrap_or(0.0);
        // Positions are within ±2 m and an arm's reach is well under 1 m, so a start 2 m
        // from the target cannot exist; refuse it before the feasibility map is built.
        if !(0.0..=2.0).contains(&min_d) {
            return Err(ApiError::invalid("min_distance_m", "must be in [0, 2] m"));
        }
        let h = self.live_session(caller, session_id).await?;
        let version = h
            .model_version()
            .ok_or_else(|| ApiError::Precondition("the session has no model version yet".into()))?;
        let row = self.session_row(caller, session_id).await?;
        let patient = self.patient_row(caller, &row.patient_id).await?;
        let run = ReachRow {
            id: auth::new_id("rch"),
            clinic_id: caller.clinic_id.clone(),
            session_id: session_id.into(),
            model_version_id: version.clone(),
            status: "running".into(),
            request_json: serde_json::json!({"to_m": req.to_m, "from_m": req.from_m, "seed": req.seed, "min_distance_m": min_d, "feasibility_counts": counts}).to_string(),
            phase: "queued".into(),
            progress_done: 0,
            progress_total: 0,
            result_json: None,
            error: None,
            created_at: now_rfc3339(),
            finished_at: None,
        };
        self.store.insert_reach(&run).await?;
        self.audit(
            caller,
            "reach.start",
            &run.id,
            serde_json::json!({"session_id": session_id}),
        )
        .await;
        let ident = self.load_ident(&version).await?;
        let arm = self.session_arm(&patient, &row).await?;
        let service = self.clone();
        let run_id = run.id.clone();
        tokio::spawn(async move {
            let Ok(_permit) = service.jobs.slots.clone().acquire_owned().await else {
                return;
            };
            let done = Arc::new((AtomicUsize::new(0), AtomicUsize::new(0)));
            let finished = Arc::new(AtomicBool::new(false));
            let poller = {
                let (service, done, finished, run_id) = (
                    service.clone(),
                    done.clone(),
                    finished.clone(),
                    run_id.clone(),
                );
                tokio::spawn(async move {
                    while !finished.load(Ordering::SeqCst) {
                        tokio::time::sleep(Duration::from_millis(250)).await;
                        let _ = service
                            .store
                            .reach_progress(
                                &run_id,
                                "feasibility map",
                                done.0.load(Ordering::Relaxed),
                                done.1.load(Ordering::Relaxed),
                            )
                            .await;
                    }
                })
            };
            let pool = service.jobs.pool.clone();
            let d2 = done.clone();
            let result = tokio::task::spawn_blocking(move || {
                pool.install(|| -> Result<serde_json::Value, String> {
                    let plant = &arm.plant;
                    let knowledge = ArmKnowledge::new(&ident, plant).map_err(|e| e.to_string())?;
                    let mut settings = FeasibilitySettings::default();
                    settings.grid.counts = counts;
                    let map = build_map(plant, &ident, &knowledge, &settings, &|a, b| {
                        d2.0.store(a, Ordering::Relaxed);
                        d2.1.store(b, Ordering::Relaxed);
                    })
                    .map_err(|e| e.to_string())?;
                    let follower = FollowerSettings::default();
                    let start = match req.from_m {
                        Some(p) => {
                            let (indices, set) = map.feasible_set().map_err(|e| e.to_string())?;
                            let (k, _) = set.nearest(p).map_err(|e| e.to_string())?;
                            indices[k]
                        }
                        None => random_starts(
                            &map,
                            req.to_m,
                            min_d,
                            1,
                            req.seed.unwrap_or(1),
                            &follower.path,
                        )
                        .map_err(|e| e.to_string())?[0],
                    };
                    let r = reach(plant, &knowledge, &map, start, req.to_m, &follower)
                        .map_err(|e| e.to_string())?;
                    Ok(serde_json::json!({
                        "feasible_points": map.feasible().count(),
                        "map_points": map.points.len(),
                        "final_error_m": r.final_error_m,
                        "path_rms_error_m": r.path_rms_error_m,
                        "time_to_target_s": r.time_to_target_s,
                        "success": r.success,
                        "fault": r.fault,
                        "duration_s": r.duration_s,
                        "stimulation_s": r.stimulation_s,
                        "max_du": r.max_du,
                        "start_m": r.start_m,
                        "target_m": r.target_m,
                        "waypoints_m": r.waypoints_m,
                        "trace": r.trace,
                    }))
                })
            })
            .await
            .unwrap_or_else(|e| Err(format!("the run panicked: {e}")));
            finished.store(true, Ordering::SeqCst);
            let _ = poller.await;
            let _ = match result {
                Ok(v) => {
                    service
                        .store
                        .end_reach(&run_id, "succeeded", Some(&v.to_string()), None)
                        .await
                }
                Err(e) => {
                    service
                        .store
                        .end_reach(&run_id, "failed", None, Some(&e))
                        .await
                }
            };
        });
        self.get_reach(caller, &run.id).await
    }

    pub async fn get_reach(
        &self,
        caller: &super::auth::Caller,
        id: &str,
    ) -> Result<ReachRun, ApiError> {
        Self::require_staff(caller)?;
        let r = self
            .store
            .reach(&caller.clinic_id, id)
            .await?
            .ok_or_else(|| not_found("reaching run", id))?;
        Ok(ReachRun {
            result: r
                .result_json
                .as_deref()
                .and_then(|s| serde_json::from_str(s).ok()),
            id: r.id,
            session_id: r.session_id,
            model_version_id: r.model_version_id,
            status: r.status,
            phase: r.phase,
            progress_done: r.progress_done,
            progress_total: r.progress_total,
            error: r.error,
            created_at: r.created_at,
            finished_at: r.finished_at,
        })
    }
}
