//! Treatment sessions: open (with the first identification), the actors' registry,
//! read, list, close.

use super::*;

impl Service {
    /// A patient stored under a wider envelope (another deployment, an earlier
    /// configuration) may not be treated here until a clinician brings the limits
    /// inside this stimulator's range: 409 naming the field, nothing clamped.
    pub(super) fn check_fits_envelope(&self, p: &PatientRow) -> Result<(), ApiError> {
        let s = decode_patient(p)?;
        check_stimulation(&s.limits, &s.recruitment, s.groups.len(), &self.envelope).map_err(|e| {
            ApiError::Precondition(format!(
                "the patient's stored settings do not fit this deployment's stimulator \
                     ({e}); PATCH the patient first"
            ))
        })
    }

    pub(super) fn spec_for(
        &self,
        p: &PatientRow,
        cfg: &SessionConfig,
    ) -> Result<EngineSpec, ApiError> {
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
            linearization: crate::control::Linearization::default(),
            aux_steps: 100,
            goal_wrist_m: cfg.goal_wrist_m,
            assist: AssistSettings {
                gain: cfg.assist_gain,
            },
            profile: cfg.profile.clone(),
        })
    }

    pub(super) async fn load_ident(&self, version_id: &str) -> Result<Arc<Identified>, ApiError> {
        let cached = self
            .idents
            .lock()
            .ok()
            .and_then(|m| m.get(version_id).and_then(Weak::upgrade));
        if let Some(id) = cached {
            return Ok(id);
        }
        let json = self
            .store
            .version_ident_json(version_id)
            .await?
            .ok_or_else(|| not_found("model version", version_id))?;
        let id = tokio::task::spawn_blocking(move || Identified::from_json(&json))
            .await
            .map_err(|e| ApiError::Internal(e.to_string()))?
            .map_err(|e| corrupt("ident_json", e))?;
        let id = Arc::new(id);
        // A cache only: a poisoned lock loses sharing, never a model.
        if let Ok(mut m) = self.idents.lock() {
            m.retain(|_, w| w.strong_count() > 0);
            m.insert(version_id.to_string(), Arc::downgrade(&id));
        }
        Ok(id)
    }

    /// Start the actor of a stored session.
    pub(super) async fn revive(
        self: Arc<Self>,
        row: &SessionRow,
    ) -> Result<Arc<SessionHandle>, ApiError> {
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
        let fault = (row.status == SessionStatus::Faulted).then(|| {
            row.fault
                .clone()
                .unwrap_or_else(|| "the session faulted before the restart".into())
        });
        // The stream counters saved with the state (a row saved before they were has none).
        let saved: session::SavedCounters = match row.counters_json.as_deref() {
            Some(s) => serde_json::from_str(s).map_err(|e| corrupt("counters", e))?,
            None => Default::default(),
        };
        let counters = Arc::new(session::Counters::restored(saved));
        let tx = session::spawn(ActorInit {
            session_id: row.id.clone(),
            arm,
            spec: spec.clone(),
            model,
            state,
            fault,
            counters: counters.clone(),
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
            counters,
            model_version_id: Mutex::new(row.model_version_id.clone()),
            spec,
        });
        let mut m = self.registry()?;
        m.insert(row.id.clone(), handle.clone());
        self.metrics
            .active_sessions
            .store(m.len() as u64, Ordering::Relaxed);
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
        let patient = self.active_patient_row(caller, patient_id).await?;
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
            (SessionStatus::Identifying, None)
        } else {
            (SessionStatus::Ready, latest.as_ref().map(|v| v.id.as_str()))
        };
        // The quotas, then the insert, under one gate: two requests cannot both take
        // the last place. The identification's place is taken before the session is
        // stored, so a refused job leaves no session behind.
        let gate = self.open_gate.lock().await;
        self.check_session_quotas(&caller.clinic_id, patient_id)
            .await?;
        let ticket = if identify {
            Some(self.jobs.admit(&caller.clinic_id)?)
        } else {
            None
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
        drop(gate);
        self.audit(
            caller,
            "session.open",
            &row.id,
            serde_json::json!({"patient_id": patient_id, "identify": identify, "ordinal": row.ordinal}),
        )
        .await;
        self.clone().revive(&row).await?;
        if let Some(ticket) = ticket {
            self.start_admitted_identification(caller, &row.id, opts, ticket)
                .await?;
        }
        self.get_session(caller, &row.id).await
    }

    /// 429 if the patient, or their clinic, has as many open sessions as the quotas allow.
    async fn check_session_quotas(
        &self,
        clinic_id: &str,
        patient_id: &str,
    ) -> Result<(), ApiError> {
        let (of_patient, of_clinic) = self
            .store
            .open_session_counts(clinic_id, patient_id)
            .await?;
        let q = &self.quotas;
        if of_patient >= q.sessions_per_patient as i64 {
            return Err(ApiError::QuotaExceeded {
                quota: Quota::SessionsPerPatient,
                limit: q.sessions_per_patient,
                message: format!(
                    "patient `{patient_id}` has {of_patient} open treatment session(s); close it \
                     (POST /v1/sessions/{{id}}/close) before opening another"
                ),
            });
        }
        if of_clinic >= q.sessions_per_clinic as i64 {
            return Err(ApiError::QuotaExceeded {
                quota: Quota::SessionsPerClinic,
                limit: q.sessions_per_clinic,
                message: format!("the clinic has {of_clinic} open sessions on this server"),
            });
        }
        Ok(())
    }

    /// The registry of live sessions. A lock poisoned by a panic is an error, never
    /// read as "no such session".
    pub(super) fn registry(
        &self,
    ) -> Result<std::sync::MutexGuard<'_, HashMap<String, Arc<SessionHandle>>>, ApiError> {
        self.sessions.lock().map_err(|_| {
            ApiError::Internal("the session registry's lock was poisoned by a panic".into())
        })
    }

    pub(super) fn handle(&self, id: &str) -> Result<Option<Arc<SessionHandle>>, ApiError> {
        Ok(self.registry()?.get(id).cloned())
    }

    pub(super) async fn session_row(
        &self,
        caller: &Caller,
        id: &str,
    ) -> Result<SessionRow, ApiError> {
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
        match row.status {
            SessionStatus::Closed => {
                return Err(ApiError::Precondition(format!("session `{id}` is closed")));
            }
            SessionStatus::Faulted => {
                return Err(ApiError::Precondition(format!(
                    "session `{id}` faulted: {}",
                    row.fault.unwrap_or_default()
                )));
            }
            SessionStatus::Identifying | SessionStatus::NeedsModel | SessionStatus::Ready => {}
        }
        self.handle(id)?
            .ok_or_else(|| ApiError::Unavailable(format!("session `{id}` is not loaded")))
    }

    /// The live session for EMG-driven stimulation: it needs a model in force, so an
    /// identifying or `needs_model` session is refused (at the stream's open) with its
    /// status and reason.
    pub async fn stimulating_session(
        &self,
        caller: &Caller,
        id: &str,
    ) -> Result<Arc<SessionHandle>, ApiError> {
        let h = self.live_session(caller, id).await?;
        if h.model_version().is_some() {
            return Ok(h);
        }
        let row = self.session_row(caller, id).await?;
        let why = row.fault.map(|f| format!(": {f}")).unwrap_or_default();
        Err(ApiError::Precondition(format!(
            "session `{id}` is {} and has no model to control with{why}; start an identification \
             (POST /v1/sessions/{id}/identifications)",
            row.status
        )))
    }

    pub(super) async fn ask<T>(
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
        self.session_view(&row, &session_setup(patient.as_ref())?)
            .await
    }

    /// A session as the API shows it: its row, its patient's stimulation and EMG set-up,
    /// and the live state of its actor.
    async fn session_view(
        &self,
        row: &SessionRow,
        (groups, emg): &(Vec<String>, EmgSetup),
    ) -> Result<Session, ApiError> {
        let id = row.id.as_str();
        let cfg: SessionConfig =
            serde_json::from_str(&row.config_json).map_err(|e| corrupt("config", e))?;
        let handle = if row.status == SessionStatus::Closed {
            None
        } else {
            self.handle(id)?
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
            Some(f) => (SessionStatus::Faulted, Some(f)),
            None => (row.status, row.fault.clone()),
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
            stim_groups: groups.clone(),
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
        page: &ListQuery,
    ) -> Result<Page<Session>, ApiError> {
        Self::require_staff(caller)?;
        let size = page.page_size()?;
        let setup = session_setup(Some(&self.patient_row(caller, patient_id).await?))?;
        if let Some(a) = &page.after {
            match self.store.session(&caller.clinic_id, a).await? {
                Some(s) if s.patient_id == patient_id => {}
                _ => {
                    return Err(ApiError::invalid(
                        "after",
                        format!("no session `{a}` of patient `{patient_id}`"),
                    ));
                }
            }
        }
        let rows = self
            .store
            .sessions_page(
                &caller.clinic_id,
                patient_id,
                page.after.as_deref(),
                size + 1,
            )
            .await?;
        let page = Page::of(rows, size, |r| r.id.clone());
        let mut items = Vec::with_capacity(page.items.len());
        for r in &page.items {
            items.push(self.session_view(r, &setup).await?);
        }
        Ok(Page {
            items,
            next_after: page.next_after,
        })
    }

    pub async fn close_session(&self, caller: &Caller, id: &str) -> Result<Session, ApiError> {
        Self::require_staff(caller)?;
        let row = self.session_row(caller, id).await?;
        if row.status == SessionStatus::Closed {
            return Err(ApiError::Precondition(format!(
                "session `{id}` is already closed"
            )));
        }
        if let Some(h) = self.handle(id)? {
            // The actor queues its final state (and counters) before it answers.
            if self.ask(&h, |reply| Msg::Close { reply }).await.is_ok() {
                self.store.flush().await;
            }
            let mut m = self.registry()?;
            m.remove(id);
            self.metrics
                .active_sessions
                .store(m.len() as u64, Ordering::Relaxed);
        }
        let (jobs, runs) = self.store.active_work(Some(id)).await?;
        self.cancel_work(&jobs, &runs, "the session was closed")
            .await;
        self.store
            .set_session_status(id, SessionStatus::Closed, None)
            .await?;
        // A closed session's device keys stream for nothing: they stop working with it.
        let device_keys_revoked = self.store.revoke_session_keys(id).await?;
        self.audit(
            caller,
            "session.close",
            id,
            serde_json::json!({ "device_keys_revoked": device_keys_revoked }),
        )
        .await;
        self.get_session(caller, id).await
    }

    /// Stop a session's stimulation at once (stream stall, disconnect, drain).
    pub async fn stop_stimulation(&self, h: &SessionHandle, reason: StopReason) -> Option<Stopped> {
        self.ask(h, |reply| Msg::Stop { reason, reply }).await.ok()
    }
}

/// The stimulation groups and EMG set-up a session shows: its patient's (none if the
/// patient row is gone).
fn session_setup(patient: Option<&PatientRow>) -> Result<(Vec<String>, EmgSetup), ApiError> {
    Ok(match patient {
        Some(p) => {
            let s = decode_patient(p)?;
            (s.groups, s.emg)
        }
        None => (Vec::new(), EmgSetup::default_for(&[])),
    })
}
