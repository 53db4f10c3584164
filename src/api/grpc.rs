//! The gRPC API (tonic): `fesarm.v1.FesArm` from `proto/fesarm/v1/fesarm.proto`.
//!
//! `StreamEmg` is where the safety rules of a live stream live: a frame is checked
//! against the stream's last sequence number (a duplicate or an older frame is dropped
//! and counted), then fed to the session's actor; if no control update completes for
//! [`STALL_TIMEOUT`] (no frames, frames too short to complete one, or a busy actor), or
//! the client goes away, or the server drains, the session's stimulation is stopped at
//! once and the event logged (stall and drain also send a zero-stimulation update to
//! the client).

use crate::service::engine::EmgBlock;
use crate::service::session::{SessionHandle, StopReason, Stopped};
use crate::service::types::Session as SessionDto;
use crate::service::{ApiError, Service};
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::{Duration, Instant};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

pub mod pb {
    tonic::include_proto!("fesarm.v1");
    /// The file descriptor set, for reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/fesarm_descriptor.bin"));
}

use pb::fes_arm_server::FesArm;

/// A stream with no completed control update for this long has stalled (issue 6: 200 ms;
/// issue 19: progress, not frames).
pub const STALL_TIMEOUT: Duration = Duration::from_millis(200);

/// Largest gRPC message (bytes).
pub const MESSAGE_LIMIT_BYTES: usize = 1 << 20;

/// The gRPC status of an error; the message names the field (`` `field`: reason ``).
pub fn status_of(e: ApiError) -> Status {
    let msg = e.public_message();
    match e {
        ApiError::Invalid { .. } => Status::invalid_argument(msg),
        ApiError::NotFound(_) => Status::not_found(msg),
        ApiError::Unauthenticated(_) => Status::unauthenticated(msg),
        ApiError::Forbidden(_) => Status::permission_denied(msg),
        ApiError::Conflict(_) => Status::aborted(msg),
        ApiError::Precondition(_) => Status::failed_precondition(msg),
        ApiError::TooLarge(_) => Status::resource_exhausted(msg),
        ApiError::UnsupportedMediaType(_) => Status::invalid_argument(msg),
        ApiError::Unavailable(_) => Status::unavailable(msg),
        ApiError::QuotaExceeded { .. } => Status::resource_exhausted(msg),
        ApiError::Internal(_) => Status::internal(msg),
    }
}

pub struct GrpcApi {
    pub service: Arc<Service>,
}

impl GrpcApi {
    async fn caller<T>(&self, req: &Request<T>) -> Result<crate::service::auth::Caller, Status> {
        let header = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        self.service.authenticate(header).await.map_err(status_of)
    }
}

fn session_pb(s: SessionDto) -> pb::Session {
    pb::Session {
        id: s.id,
        patient_id: s.patient_id,
        status: s.status.to_string(),
        model_version_id: s.model_version_id.unwrap_or_default(),
        t_s: s.t_s.unwrap_or(0.0),
        wrist_m: s.wrist_m.map(|w| w.to_vec()).unwrap_or_default(),
        updates: s.updates.unwrap_or(0),
        frames_accepted: s.stats.frames_accepted,
        frames_duplicate: s.stats.frames_duplicate,
        frames_out_of_order: s.stats.frames_out_of_order,
        stalls: s.stats.stalls,
        fault: s.fault.unwrap_or_default(),
        stim_groups: s.stim_groups,
        emg_channels: s.emg_channels as u32,
        emg_fs_hz: s.emg_fs_hz,
    }
}

fn block_of(f: pb::EmgFrame) -> EmgBlock {
    EmgBlock {
        samples: f
            .channels
            .into_iter()
            .map(|c| c.samples.into_iter().map(f64::from).collect())
            .collect(),
        pulses: f
            .pulses
            .iter()
            .map(|p| crate::emg::Pulse {
                channel: p.channel as usize,
                frame: p.sample_index as usize,
            })
            .collect(),
        measured_wrist_m: f.measured.as_ref().map(|m| m.wrist_m.clone()),
        measured_q_rad: f.measured.map(|m| m.q_rad),
    }
}

fn zero_update(
    h: &SessionHandle,
    st: &Stopped,
    reason: pb::UpdateReason,
    seq: u64,
    rejected: u64,
    message: String,
) -> pb::StimulationUpdate {
    let error = st.wrist_error_m;
    pb::StimulationUpdate {
        session_id: h.id.clone(),
        // A stop is not a control update: it follows the last one and carries its index
        // (the next control update takes the next), with the last known wrist error.
        update_index: st.updates.saturating_sub(1),
        t_s: st.t_s,
        commands: st
            .commands
            .iter()
            .map(|c| pb::StimCommand {
                channel: c.channel as u32,
                current_ma: c.current_ma,
                pulse_width_us: c.pulse_width_us,
                frequency_hz: c.frequency_hz,
            })
            .collect(),
        wrist_error_m: error.map_or_else(Vec::new, |e| e.to_vec()),
        wrist_error_norm_m: error
            .map_or(0.0, |e| crate::sim::kinematics::distance_m(&e, &[0.0; 3])),
        voluntary_share: 0.0,
        model_version_id: h.model_version().unwrap_or_default(),
        server_latency_us: 0,
        reason: reason as i32,
        shadow_divergence_m: None,
        frame_sequence: seq,
        frames_rejected: rejected,
        message,
    }
}

type Out = mpsc::Sender<Result<pb::StimulationUpdate, Status>>;

/// How long to wait before the stream stalls: what is left of [`STALL_TIMEOUT`] since the
/// last completed update; after a stall, until the device is back (no second stall).
fn stall_wait(stalled: bool, progress_at: Instant) -> Duration {
    if stalled {
        Duration::from_secs(86_400)
    } else {
        STALL_TIMEOUT.saturating_sub(progress_at.elapsed())
    }
}

/// Count a stall and send its zero-stimulation update: the actor's stop when it answered
/// (`st`), else every channel off at the last update's time (the actor is busy; its
/// stop is queued and logged when it runs). False when the client has gone.
async fn send_stall(
    service: &Service,
    h: &SessionHandle,
    out: &Out,
    st: Option<Stopped>,
    last: &Stopped,
    seq: u64,
    rejected: u64,
) -> bool {
    h.counters.stalls.fetch_add(1, Ordering::Relaxed);
    service.metrics.stalls.fetch_add(1, Ordering::Relaxed);
    tracing::warn!(session = %h.id, "no control update for 200 ms: stimulation to zero");
    let st = st.unwrap_or_else(|| Stopped {
        t_s: last.t_s,
        updates: last.updates,
        wrist_error_m: last.wrist_error_m,
        commands: h
            .spec
            .recruitment
            .channels()
            .iter()
            .enumerate()
            .map(|(channel, c)| crate::stim::StimCommand::off(channel, c.frequency_hz, last.t_s))
            .collect(),
    });
    let up = zero_update(
        h,
        &st,
        pb::UpdateReason::Stall,
        seq,
        rejected,
        "no control update for 200 ms".into(),
    );
    out.send(Ok(up)).await.is_ok()
}

/// A stall while the actor is free to answer: stop its stimulation, then send the zero
/// update that it reports.
async fn stop_for_stall(
    service: &Service,
    h: &SessionHandle,
    out: &Out,
    last: &Stopped,
    seq: u64,
    rejected: u64,
) -> bool {
    let st = service.stop_stimulation(h, StopReason::Stall).await;
    send_stall(service, h, out, st, last, seq, rejected).await
}

/// The body of one `StreamEmg` call.
async fn run_stream(
    service: Arc<Service>,
    caller: crate::service::auth::Caller,
    mut inbound: Streaming<pb::EmgFrame>,
    out: Out,
) {
    let mut drain = service.shutdown_signal();
    // The first frame names the session.
    let first = tokio::select! {
        m = inbound.message() => m,
        _ = drain.changed() => return,
    };
    let first = match first {
        Ok(Some(f)) => f,
        Ok(None) => return,
        Err(e) => {
            let _ = out
                .send(Err(Status::invalid_argument(format!(
                    "the first frame could not be decoded: {}",
                    e.message()
                ))))
                .await;
            return;
        }
    };
    let session_id = first.session_id.clone();
    if session_id.is_empty() {
        let _ = out
            .send(Err(Status::invalid_argument(
                "`session_id`: required in every frame",
            )))
            .await;
        return;
    }
    let h = match service.stimulating_session(&caller, &session_id).await {
        Ok(h) => h,
        Err(e) => {
            let _ = out.send(Err(status_of(e))).await;
            return;
        }
    };
    if h.streaming.swap(true, Ordering::SeqCst) {
        let _ = out
            .send(Err(Status::aborted(format!(
                "session `{session_id}` already has an EMG stream"
            ))))
            .await;
        return;
    }
    service
        .metrics
        .active_streams
        .fetch_add(1, Ordering::Relaxed);
    tracing::info!(session = %session_id, "EMG stream opened");
    service.stream_opened(&caller, &session_id).await;
    let mut last_seq: Option<u64> = None;
    let mut rejected: u64 = 0;
    // The stall rule counts control progress, not frames (issue 19): the deadline runs
    // from the last completed update (or the stream's start), whether the device sends
    // nothing, sends frames too short to complete an update, or the actor is busy.
    let mut progress_at = Instant::now();
    let mut stalled = false;
    let key = service.watch_stream_key(&caller);
    // The last completed update, for a stall the busy actor cannot answer.
    let mut last = Stopped {
        t_s: 0.0,
        updates: 0,
        commands: Vec::new(),
        wrist_error_m: None,
    };
    let mut next = Some(first);
    let end: Option<StopReason> = loop {
        let frame = match next.take() {
            Some(f) => f,
            None => {
                let wait = stall_wait(stalled, progress_at);
                tokio::select! {
                    r = tokio::time::timeout(wait, inbound.message()) => match r {
                        Err(_) if !stalled => {
                            stalled = true;
                            if !stop_for_stall(&service, &h, &out, &last, last_seq.unwrap_or(0), rejected).await {
                                break Some(StopReason::Disconnect);
                            }
                            continue;
                        }
                        Err(_) => continue,
                        Ok(Ok(Some(f))) => f,
                        Ok(Ok(None)) => break Some(StopReason::Disconnect),
                        Ok(Err(e)) => {
                            let _ = out.send(Err(Status::invalid_argument(format!("a frame could not be decoded: {}", e.message())))).await;
                            break Some(StopReason::Disconnect);
                        }
                    },
                    _ = drain.changed() => break Some(StopReason::Drain),
                }
            }
        };
        let received = Instant::now();
        if frame.session_id != session_id {
            let _ = out
                .send(Err(Status::invalid_argument(format!(
                    "`session_id`: `{}` differs from this stream's `{session_id}`",
                    frame.session_id
                ))))
                .await;
            break Some(StopReason::Disconnect);
        }
        let seq = frame.sequence;
        if let Some(last) = last_seq {
            if seq <= last {
                rejected += 1;
                service
                    .metrics
                    .frames_rejected
                    .fetch_add(1, Ordering::Relaxed);
                if seq == last {
                    h.counters.frames_duplicate.fetch_add(1, Ordering::Relaxed);
                } else {
                    h.counters
                        .frames_out_of_order
                        .fetch_add(1, Ordering::Relaxed);
                }
                tracing::debug!(session = %session_id, seq, last, "frame rejected by sequence number");
                continue;
            }
        }
        // A key revoked (or expired) while its stream runs ends the stream within the
        // watcher's poll (`service::key_watch`), not at the stream's end.
        if key.ended() {
            tracing::warn!(session = %session_id, key = %caller.key_id, "the stream's key was revoked or has expired: ending it");
            let _ = out
                .send(Err(Status::unauthenticated(
                    "the stream's key was revoked or has expired",
                )))
                .await;
            break Some(StopReason::Disconnect);
        }
        let block = block_of(frame);
        // The deadline also runs while the actor works on the frame: a stall then sends
        // the zero update at once and queues the actor's stop behind the frame; the
        // frame's own updates, computed before that stop, are stale and not sent.
        let reply = service.emg_block(&h, block, received);
        tokio::pin!(reply);
        let mut stale = false;
        let result = loop {
            let wait = stall_wait(stalled, progress_at);
            tokio::select! {
                // A reply in hand is judged by when the actor completed it (below), not
                // by when this task was polled: on 2 cores at 300 sessions a runtime
                // worker can be 100 ms late, and an unbiased select then cut stimulation
                // for updates computed in time.
                biased;
                r = &mut reply => break r,
                _ = tokio::time::sleep(wait), if !stalled => {
                    stalled = true;
                    stale = true;
                    let stopper = service.clone();
                    let busy = h.clone();
                    tokio::spawn(async move {
                        stopper.stop_stimulation(&busy, StopReason::Stall).await;
                    });
                    if !send_stall(&service, &h, &out, None, &last, last_seq.unwrap_or(0), rejected).await {
                        break Err(ApiError::Unavailable("the client went away".into()));
                    }
                }
            }
        };
        if out.is_closed() {
            break Some(StopReason::Disconnect);
        }
        match result {
            Ok(updates) => {
                last_seq = Some(seq);
                h.counters.frames_accepted.fetch_add(1, Ordering::Relaxed);
                // When the actor completed the frame's updates (all at once).
                let done = updates
                    .last()
                    .map(|u| received + Duration::from_micros(u.server_latency_us));
                if !stalled && done.is_some_and(|d| d > progress_at + STALL_TIMEOUT) {
                    // Completed after the deadline: the stall is this frame's.
                    stalled = true;
                    stale = true;
                    if !stop_for_stall(&service, &h, &out, &last, last_seq.unwrap_or(0), rejected)
                        .await
                    {
                        break Some(StopReason::Disconnect);
                    }
                }
                if stale {
                    tracing::warn!(session = %session_id, seq, updates = updates.len(), "a frame's updates came after a stall: not sent");
                    continue;
                }
                if let Some(u) = updates.last() {
                    progress_at = Instant::now();
                    stalled = false;
                    last.t_s = u.t_s;
                    last.updates = u.update_index + 1;
                    last.wrist_error_m = Some(u.wrist_error_m);
                }
                for u in updates {
                    let msg = pb::StimulationUpdate {
                        session_id: session_id.clone(),
                        update_index: u.update_index,
                        t_s: u.t_s,
                        commands: u
                            .commands
                            .iter()
                            .map(|c| pb::StimCommand {
                                channel: c.channel as u32,
                                current_ma: c.current_ma,
                                pulse_width_us: c.pulse_width_us,
                                frequency_hz: c.frequency_hz,
                            })
                            .collect(),
                        wrist_error_m: u.wrist_error_m.to_vec(),
                        wrist_error_norm_m: u.wrist_error_norm_m,
                        voluntary_share: u.voluntary_share,
                        model_version_id: u.model_version_id.unwrap_or_default(),
                        server_latency_us: u.server_latency_us,
                        reason: pb::UpdateReason::Control as i32,
                        shadow_divergence_m: u.shadow_divergence_m,
                        frame_sequence: seq,
                        frames_rejected: rejected,
                        message: String::new(),
                    };
                    if out.send(Ok(msg)).await.is_err() {
                        break;
                    }
                }
                if out.is_closed() {
                    break Some(StopReason::Disconnect);
                }
            }
            Err(e @ ApiError::Invalid { .. }) => {
                // A bad frame ends the stream; the session's state is unchanged.
                let _ = out.send(Err(status_of(e))).await;
                break Some(StopReason::Disconnect);
            }
            Err(e) => {
                if let Some(st) = service.stop_stimulation(&h, StopReason::Disconnect).await {
                    let up = zero_update(
                        &h,
                        &st,
                        pb::UpdateReason::Fault,
                        seq,
                        rejected,
                        e.to_string(),
                    );
                    let _ = out.send(Ok(up)).await;
                }
                let _ = out.send(Err(status_of(e))).await;
                break None;
            }
        }
    };
    match end {
        Some(StopReason::Drain) => {
            if let Some(st) = service.stop_stimulation(&h, StopReason::Drain).await {
                let up = zero_update(
                    &h,
                    &st,
                    pb::UpdateReason::Drain,
                    last_seq.unwrap_or(0),
                    rejected,
                    "the server is shutting down".into(),
                );
                let _ = out.send(Ok(up)).await;
            }
            tracing::info!(session = %session_id, "EMG stream drained: final zero-stimulation update sent");
        }
        Some(reason) => {
            service.stop_stimulation(&h, reason).await;
            tracing::warn!(session = %session_id, "EMG stream ended (client gone): stimulation to zero");
        }
        None => {}
    }
    h.streaming.store(false, Ordering::SeqCst);
    service
        .metrics
        .active_streams
        .fetch_sub(1, Ordering::Relaxed);
    let detail = serde_json::json!({
        "ended_by": end.map_or("fault", StopReason::as_str),
        "last_frame_sequence": last_seq,
        "frames_rejected": rejected,
        "updates": last.updates,
        "t_s": last.t_s,
    });
    service.stream_closed(&caller, &session_id, detail).await;
}

#[tonic::async_trait]
impl FesArm for GrpcApi {
    type StreamEmgStream = ReceiverStream<Result<pb::StimulationUpdate, Status>>;
    type StartIdentificationStream = ReceiverStream<Result<pb::IdentificationProgress, Status>>;

    async fn stream_emg(
        &self,
        req: Request<Streaming<pb::EmgFrame>>,
    ) -> Result<Response<Self::StreamEmgStream>, Status> {
        let caller = self.caller(&req).await?;
        self.service.metrics.grpc_request("StreamEmg", "started");
        let (tx, rx) = mpsc::channel(64);
        tokio::spawn(run_stream(
            self.service.clone(),
            caller,
            req.into_inner(),
            tx,
        ));
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn get_session(
        &self,
        req: Request<pb::GetSessionRequest>,
    ) -> Result<Response<pb::Session>, Status> {
        let caller = self.caller(&req).await?;
        let id = req.into_inner().session_id;
        let r = self
            .service
            .get_session(&caller, &id)
            .await
            .map(session_pb)
            .map_err(status_of);
        self.service
            .metrics
            .grpc_request("GetSession", if r.is_ok() { "ok" } else { "error" });
        Ok(Response::new(r?))
    }

    async fn step(
        &self,
        req: Request<pb::StepRequest>,
    ) -> Result<Response<pb::StepResponse>, Status> {
        let caller = self.caller(&req).await?;
        let r = req.into_inner();
        let force = match r.hand_force_n.as_slice() {
            [] => None,
            [x, y, z] => Some([*x, *y, *z]),
            _ => {
                return Err(Status::invalid_argument(
                    "`hand_force_n`: needs 3 values (N) or none",
                ));
            }
        };
        let body = crate::service::types::StepRequest {
            steps: r.steps as usize,
            excitation: (!r.excitation.is_empty()).then_some(r.excitation),
            hand_force_n: force,
        };
        let s = self
            .service
            .step(&caller, &r.session_id, body)
            .await
            .map_err(status_of);
        self.service
            .metrics
            .grpc_request("Step", if s.is_ok() { "ok" } else { "error" });
        let s = s?;
        Ok(Response::new(pb::StepResponse {
            t_s: s.t_s,
            q_rad: s.q_rad,
            wrist_m: s.wrist_m.to_vec(),
            applied_excitation: s.u_applied,
        }))
    }

    async fn start_identification(
        &self,
        req: Request<pb::StartIdentificationRequest>,
    ) -> Result<Response<Self::StartIdentificationStream>, Status> {
        let caller = self.caller(&req).await?;
        let r = req.into_inner();
        let opts = crate::service::types::IdentOptions {
            targets: (r.targets > 0).then_some(r.targets as usize),
            held_out_per_axis: (r.held_out_per_axis > 0).then_some(r.held_out_per_axis as usize),
        };
        let job = self
            .service
            .start_identification(&caller, &r.session_id, opts)
            .await
            .map_err(status_of)?;
        self.service
            .metrics
            .grpc_request("StartIdentification", "ok");
        let watch = self
            .service
            .watch_job(&caller, &job.id)
            .await
            .map_err(status_of)?;
        let (tx, rx) = mpsc::channel(16);
        let service = self.service.clone();
        tokio::spawn(async move {
            let send = |p: &crate::service::JobProgress| pb::IdentificationProgress {
                job_id: job.id.clone(),
                status: p.status.to_string(),
                done: p.done as u32,
                total: p.total as u32,
                model_version_id: p.model_version_id.clone().unwrap_or_default(),
                error: p.error.clone().unwrap_or_default(),
            };
            let Some(mut w) = watch else {
                if let Ok(j) = service.get_job(&caller, &job.id).await {
                    let _ = tx
                        .send(Ok(pb::IdentificationProgress {
                            job_id: j.id,
                            status: j.status.to_string(),
                            done: j.progress_done as u32,
                            total: j.progress_total as u32,
                            model_version_id: j.model_version_id.unwrap_or_default(),
                            error: j.error.unwrap_or_default(),
                        }))
                        .await;
                }
                return;
            };
            loop {
                let p = w.borrow_and_update().clone();
                let terminal = !p.status.is_active();
                if tx.send(Ok(send(&p))).await.is_err() || terminal {
                    return;
                }
                if w.changed().await.is_err() {
                    let p = w.borrow().clone();
                    let _ = tx.send(Ok(send(&p))).await;
                    return;
                }
            }
        });
        Ok(Response::new(ReceiverStream::new(rx)))
    }

    async fn get_model_version(
        &self,
        req: Request<pb::GetModelVersionRequest>,
    ) -> Result<Response<pb::ModelVersion>, Status> {
        let caller = self.caller(&req).await?;
        let id = req.into_inner().model_version_id;
        let v = self
            .service
            .get_version(&caller, &id, false)
            .await
            .map_err(status_of);
        self.service
            .metrics
            .grpc_request("GetModelVersion", if v.is_ok() { "ok" } else { "error" });
        let v = v?;
        Ok(Response::new(pb::ModelVersion {
            id: v.id,
            patient_id: v.patient_id,
            parent_version_id: v.parent_version_id.unwrap_or_default(),
            session_id: v.session_id,
            protocol: v.protocol.as_str().into(),
            reason: v.reason,
            data_hash: v.data_hash,
            model_hash: v.model_hash,
            metrics_json: v.metrics.to_string(),
            created_at: v.created_at,
        }))
    }
}
