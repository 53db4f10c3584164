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

use super::scheduler::{Scheduler, Ticket};
use super::types::*;
use super::{ApiError, Quota, Quotas, Service, auth, not_found};
use crate::ident::gp::FitOptions;
use crate::ident::identify::{self, IdentError, IdentSettings, Identified};
use crate::ident::reident::{ReidentSettings, reidentify_cancellable};
use crate::ident::targets::GridSpec;
use crate::sim::Plant;
use crate::store::{
    JobProtocol, JobRow, JobStatus, NewVersion, ReachStatus, SessionStatus, VersionProtocol,
    now_rfc3339,
};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

/// Progress of a job, for watchers (the gRPC progress stream).
#[derive(Debug, Clone, PartialEq)]
pub struct JobProgress {
    pub status: JobStatus,
    pub done: usize,
    pub total: usize,
    pub model_version_id: Option<String>,
    pub error: Option<String>,
}

/// A job (identification or reaching run) that has not ended, for its watchers and its
/// cancellation.
pub(super) struct JobLive {
    pub(super) done: AtomicUsize,
    pub(super) total: AtomicUsize,
    pub(super) cancelled: AtomicBool,
    /// Wakes the job's task if it is still queued, so that it leaves the queue (and its
    /// clinic's quota) at once.
    cancel_wake: tokio::sync::Notify,
    progress: tokio::sync::watch::Sender<JobProgress>,
}

pub(super) struct Jobs {
    pool: Arc<rayon::ThreadPool>,
    scheduler: Arc<Scheduler>,
    live: Mutex<HashMap<String, Arc<JobLive>>>,
}

/// How often a running job's progress is saved.
const PROGRESS_EVERY: Duration = Duration::from_millis(250);

impl Jobs {
    /// The one job runner of identifications and reaching runs: `work` on the pool (its
    /// threads at low priority; the runtime's threads only wait), `progress` every
    /// [`PROGRESS_EVERY`] while it runs. A panic in `work` is an error, not a lost job.
    pub(super) async fn run<T, F>(
        &self,
        work: impl FnOnce() -> T + Send + 'static,
        mut progress: impl FnMut() -> F,
    ) -> Result<T, String>
    where
        T: Send + 'static,
        F: std::future::Future<Output = ()>,
    {
        let pool = self.pool.clone();
        let mut handle = tokio::task::spawn_blocking(move || pool.install(work));
        let mut tick = tokio::time::interval(PROGRESS_EVERY);
        tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
        tick.tick().await;
        loop {
            tokio::select! {
                done = &mut handle => return done.map_err(|e| format!("the job panicked: {e}")),
                _ = tick.tick() => progress().await,
            }
        }
    }

    pub(super) fn new(threads: usize, quotas: &Quotas) -> Result<Jobs, ApiError> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads.max(1))
            .thread_name(|i| format!("ident-{i}"))
            .start_handler(|_| super::priority::lower_priority())
            .build()
            .map_err(|e| ApiError::Internal(format!("identification pool: {e}")))?;
        Ok(Jobs {
            pool: Arc::new(pool),
            // One job at a time: a GP fit or a feasibility map already uses the whole pool.
            scheduler: Scheduler::new(1, quotas.jobs_per_clinic),
            live: Mutex::new(HashMap::new()),
        })
    }

    /// A place for one more job of `clinic`, or 429 naming the quota.
    pub(super) fn admit(&self, clinic: &str) -> Result<Ticket, ApiError> {
        self.scheduler
            .admit(clinic)
            .map_err(|q| ApiError::QuotaExceeded {
                quota: Quota::JobsPerClinic,
                limit: q.limit,
                message: format!(
                    "the clinic has {} identifications and reaching runs queued or running; \
                     wait for one to end or cancel one",
                    q.limit
                ),
            })
    }

    /// The live entry of a new job, until [`Jobs::unregister`].
    pub(super) fn register(&self, id: &str) -> Arc<JobLive> {
        let (progress, _) = tokio::sync::watch::channel(JobProgress {
            status: JobStatus::Queued,
            done: 0,
            total: 0,
            model_version_id: None,
            error: None,
        });
        let live = Arc::new(JobLive {
            done: AtomicUsize::new(0),
            total: AtomicUsize::new(0),
            cancelled: AtomicBool::new(false),
            cancel_wake: tokio::sync::Notify::new(),
            progress,
        });
        if let Ok(mut m) = self.live.lock() {
            m.insert(id.to_string(), live.clone());
        }
        live
    }

    pub(super) fn unregister(&self, id: &str) {
        if let Ok(mut m) = self.live.lock() {
            m.remove(id);
        }
    }

    pub(super) fn cancel(&self, id: &str) {
        if let Some(j) = self.get(id) {
            j.cancelled.store(true, Ordering::SeqCst);
            // A stored permit: a task about to wait still sees it.
            j.cancel_wake.notify_one();
        }
    }

    /// Wait for `ticket`'s turn; false if the job was cancelled first (it then leaves
    /// the queue without running).
    pub(super) async fn wait_turn(ticket: &mut Ticket, live: &JobLive) -> bool {
        if live.cancelled.load(Ordering::SeqCst) {
            return false;
        }
        tokio::select! {
            _ = ticket.turn() => !live.cancelled.load(Ordering::SeqCst),
            _ = live.cancel_wake.notified() => false,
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

pub(super) fn version_dto(
    v: crate::store::VersionRow,
    ident: Option<serde_json::Value>,
) -> ModelVersion {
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
    protocol: VersionProtocol,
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
                protocol: r.protocol.into(),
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
                protocol: VersionProtocol::Full,
                reason: format!(
                    "session {ordinal}: first identification of the patient (no previous model)"
                ),
                reident: None,
            })
        }
    }
}

impl Service {
    /// [`crate::store::Store::end_job`] where no caller can take the error: logged and
    /// counted.
    pub(super) async fn end_job_logged(&self, id: &str, status: JobStatus, why: &str) {
        if let Err(e) = self.store.end_job(id, status, why).await {
            tracing::error!(job = %id, error = %e, "ending the identification job failed");
            self.metrics.store_error("end_job");
        }
    }

    /// [`crate::store::Store::end_reach`], logged and counted on failure.
    pub(super) async fn end_reach_logged(
        &self,
        id: &str,
        status: ReachStatus,
        result_json: Option<&str>,
        error: Option<&str>,
    ) {
        if let Err(e) = self.store.end_reach(id, status, result_json, error).await {
            tracing::error!(run = %id, error = %e, "ending the reaching run failed");
            self.metrics.store_error("end_reach");
        }
    }

    /// The drain: every identification job and reaching run that has not ended is
    /// cancelled with `reason`, in the store first (so that a result finishing later
    /// writes no version: `Store::complete_job` needs a running job), then through the
    /// job's flag (checked before each target). A GP fit or a reaching run cannot stop
    /// inside; its thread is abandoned when the process exits.
    pub async fn cancel_all_work(&self, reason: &str) {
        match self.store.active_work(None).await {
            Ok((jobs, runs)) => self.cancel_work(&jobs, &runs, reason).await,
            Err(e) => {
                tracing::error!(error = %e, "listing the running jobs failed");
                self.metrics.store_error("active_work");
            }
        }
    }

    /// Cancel these identification jobs and reaching runs (see [`Service::cancel_all_work`]).
    pub(super) async fn cancel_work(&self, jobs: &[String], runs: &[String], reason: &str) {
        for id in jobs {
            self.end_job_logged(id, JobStatus::Cancelled, reason).await;
            self.jobs.cancel(id);
            self.metrics.ident_job_done(JobStatus::Cancelled);
            tracing::warn!(job = %id, reason, "identification job cancelled");
        }
        for id in runs {
            self.end_reach_logged(id, ReachStatus::Cancelled, None, Some(reason))
                .await;
            self.jobs.cancel(id);
            tracing::warn!(run = %id, reason, "reaching run cancelled");
        }
    }

    pub async fn start_identification(
        self: &Arc<Self>,
        caller: &super::auth::Caller,
        session_id: &str,
        opts: IdentOptions,
    ) -> Result<IdentJob, ApiError> {
        Self::require_staff(caller)?;
        check_options(&opts)?;
        let ticket = self.jobs.admit(&caller.clinic_id)?;
        self.start_admitted_identification(caller, session_id, opts, ticket)
            .await
    }

    /// [`Service::start_identification`] with its place in the clinic's quota taken
    /// (`open_session` takes it before it stores the session).
    pub(super) async fn start_admitted_identification(
        self: &Arc<Self>,
        caller: &super::auth::Caller,
        session_id: &str,
        opts: IdentOptions,
        mut ticket: Ticket,
    ) -> Result<IdentJob, ApiError> {
        if self.is_draining() {
            return Err(ApiError::Unavailable("the server is shutting down".into()));
        }
        let row = self.session_row(caller, session_id).await?;
        if matches!(row.status, SessionStatus::Closed | SessionStatus::Faulted) {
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
            .any(|j| j.status.is_active())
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
                JobProtocol::Reident,
                format!(
                    "session {}: re-identification from version {}: the reduced protocol, or the full one if its check targets ask for it",
                    row.ordinal, p.id
                ),
            ),
            None => (
                JobProtocol::Full,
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
            status: JobStatus::Queued,
            protocol,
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
        let live = self.jobs.register(&job.id);
        let service = self.clone();
        let job_id = job.id.clone();
        let session = session_id.to_string();
        let patient_id = row.patient_id.clone();
        let clinic_id = caller.clinic_id.clone();
        let parent_id = job.parent_version_id.clone();
        let ordinal = row.ordinal;
        tokio::spawn(async move {
            let finish = |status: JobStatus, version: Option<String>, error: Option<String>| {
                let p = live.progress.borrow().clone();
                live.progress.send_replace(JobProgress {
                    status,
                    model_version_id: version,
                    error,
                    ..p
                });
            };
            let started = Jobs::wait_turn(&mut ticket, &live).await
                && matches!(service.store.start_job(&job_id).await, Ok(true));
            if !started {
                finish(
                    JobStatus::Cancelled,
                    None,
                    Some("cancelled before it started".into()),
                );
                service.jobs.unregister(&job_id);
                return;
            }
            service
                .metrics
                .ident_jobs_running
                .fetch_add(1, Ordering::Relaxed);
            live.progress.send_modify(|p| p.status = JobStatus::Running);
            let progress = {
                let (service, live, job_id) = (service.clone(), live.clone(), job_id.clone());
                let mut last = (usize::MAX, usize::MAX);
                move || {
                    let now = (
                        live.done.load(Ordering::Relaxed),
                        live.total.load(Ordering::Relaxed),
                    );
                    let changed = std::mem::replace(&mut last, now) != now;
                    let (service, live, job_id) = (service.clone(), live.clone(), job_id.clone());
                    async move {
                        if !changed {
                            return;
                        }
                        if let Err(e) = service.store.job_progress(&job_id, now.0, now.1).await {
                            tracing::warn!(job = %job_id, error = %e, "saving the job's progress failed");
                            service.metrics.store_error("job_progress");
                        }
                        live.progress.send_modify(|p| {
                            p.done = now.0;
                            p.total = now.1;
                        });
                    }
                }
            };
            let plant = arm.plant.clone();
            let live2 = live.clone();
            let settings2 = settings.clone();
            // Err((cancelled, why)).
            let work = move || {
                run_identification(
                    &plant,
                    &groups,
                    &settings2,
                    parent_ident.as_deref(),
                    ordinal,
                    &live2,
                )
            };
            let result = service
                .jobs
                .run(work, progress)
                .await
                .map_err(|e| (false, e))
                .and_then(|r| r.map_err(|e| (matches!(e, IdentError::Cancelled), e.to_string())));
            // The work has ended (the gauge counts jobs using the pool).
            service
                .metrics
                .ident_jobs_running
                .fetch_sub(1, Ordering::Relaxed);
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
                            service.metrics.ident_job_done(JobStatus::Succeeded);
                            let open = service.handle(&session).unwrap_or_else(|e| {
                                tracing::error!(session = %session, error = %e, "the new model cannot reach the session");
                                None
                            });
                            if let Some(h) = open {
                                if let Ok(mut g) = h.model_version_id.lock() {
                                    *g = Some(version.id.clone());
                                }
                                let sent =
                                    h.tx.send(super::session::Msg::SetModel {
                                        version_id: version.id.clone(),
                                        ident: Arc::new(id),
                                    })
                                    .await;
                                if sent.is_err() {
                                    // The session closed meanwhile: the version is stored
                                    // and a new session will use it.
                                    tracing::warn!(session = %session, "the session ended before its new model arrived");
                                }
                            }
                            live.progress.send_modify(|p| p.done = p.total);
                            finish(JobStatus::Succeeded, Some(version.id), None);
                        }
                        Ok(false) => {
                            service.metrics.ident_job_done(JobStatus::Cancelled);
                            finish(JobStatus::Cancelled, None, Some("cancelled".into()));
                        }
                        Err(e) => {
                            let why = format!("storing the result failed: {e}");
                            service
                                .end_job_logged(&job_id, JobStatus::Failed, &why)
                                .await;
                            service.metrics.ident_job_done(JobStatus::Failed);
                            finish(JobStatus::Failed, None, Some(why));
                        }
                    }
                }
                Err((cancelled, why)) => {
                    let cancelled = cancelled || live.cancelled.load(Ordering::SeqCst);
                    let status = if cancelled {
                        JobStatus::Cancelled
                    } else {
                        JobStatus::Failed
                    };
                    if !cancelled {
                        tracing::warn!(job = %job_id, error = %why, "identification failed");
                    }
                    service.end_job_logged(&job_id, status, &why).await;
                    service.metrics.ident_job_done(status);
                    finish(status, None, Some(why));
                }
            }
            service.jobs.unregister(&job_id);
            drop(ticket);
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
            if dto.status == JobStatus::Running {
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
        if !j.status.is_active() {
            return Err(ApiError::Precondition(format!(
                "job `{id}` has already ended ({})",
                j.status
            )));
        }
        self.jobs.cancel(id);
        self.store
            .end_job(
                id,
                JobStatus::Cancelled,
                &format!("cancelled by key {}", caller.key_id),
            )
            .await?;
        self.audit(caller, "identification.cancel", id, serde_json::json!({}))
            .await;
        self.get_job(caller, id).await
    }
}
