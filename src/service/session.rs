//! The session actor: one OS thread per open treatment session, owning the session's
//! [`Engine`] (simulator, controller, EMG pipeline, safety limiter) and reached only
//! through its channel.
//!
//! A control tick is CPU work (the EMG filters, the controller's solve, a dozen simulator
//! steps), so it never runs on the async runtime: each session's thread does it, and
//! sessions tick in parallel on the cores the OS gives them. The engine borrows the
//! patient's arm and the active model's knowledge, which live on the thread's stack; a
//! new model version rebuilds the engine there from the old one's loop state (simulator,
//! patient, limiter history, goal: [`Engine::with_model`]).

use super::engine::{
    ControlUpdate, EmgBlock, Engine, EngineCarry, EngineError, EngineSpec, EngineState,
};
use super::metrics::Metrics;
use crate::control::ArmKnowledge;
use crate::ident::identify::Identified;
use crate::sim::Plant;
use crate::stim::{Recruitment, SafetyLimits, StimCommand};
use crate::store::{
    LogRecord, RecordKind, SessionStatus, StateRow, StimulationRow, Store, TelemetryRow,
};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::Instant;
use tokio::sync::{mpsc, oneshot};

/// The patient's arm for one session: the model compiled with the strengths of the day's
/// virtual-patient profile (`physio::VirtualPatient::arm`; the model as it is without a
/// profile), shared by the sessions and jobs on the same strengths, and its passive
/// equilibrium. The rest of the patient (reflexes, fatigue) is the engine's
/// `VirtualPatient`, built from the profile in the session's [`EngineSpec`].
#[derive(Debug)]
pub struct PatientArm {
    pub plant: Arc<Plant>,
    pub x_rest: Arc<Vec<f64>>,
}

/// A live summary of a session.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LiveSummary {
    pub t_s: f64,
    pub q_rad: Vec<f64>,
    pub wrist_m: [f64; 3],
    pub updates: u64,
    pub u_applied: Vec<f64>,
    pub fault: Option<String>,
    pub has_model: bool,
}

/// Why stimulation was stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StopReason {
    Stall,
    Disconnect,
    Drain,
    Close,
}

impl StopReason {
    pub fn as_str(self) -> &'static str {
        match self {
            StopReason::Stall => "stall",
            StopReason::Disconnect => "disconnect",
            StopReason::Drain => "drain",
            StopReason::Close => "close",
        }
    }
}

#[derive(Debug, Clone)]
pub struct Stopped {
    /// Session time of the stop: EMG samples received / sample rate (s).
    pub t_s: f64,
    pub updates: u64,
    pub commands: Vec<StimCommand>,
    /// The last known tracking error (goal − wrist, m), if there is a goal.
    pub wrist_error_m: Option<[f64; 3]>,
}

pub enum Msg {
    Emg {
        block: EmgBlock,
        received: Instant,
        reply: oneshot::Sender<Result<Vec<(ControlUpdate, u64)>, EngineError>>,
    },
    Stop {
        reason: StopReason,
        reply: oneshot::Sender<Stopped>,
    },
    Step {
        steps: usize,
        u: Option<Vec<f64>>,
        hand_force_n: [f64; 3],
        reply: oneshot::Sender<Result<LiveSummary, EngineError>>,
    },
    Summary {
        reply: oneshot::Sender<LiveSummary>,
    },
    SetModel {
        version_id: String,
        ident: Arc<Identified>,
    },
    /// A clinician changed the patient's limits or recruitment: in force from the next
    /// update on.
    SetLimits {
        limits: SafetyLimits,
        recruitment: Recruitment,
        reply: oneshot::Sender<Result<(), EngineError>>,
    },
    /// Stop, queue the final state for the store and end the thread (answered once the
    /// state is queued: a [`Store::flush`] then makes it durable).
    Close {
        reply: oneshot::Sender<()>,
    },
}

/// Stream counters of a session (shared by the stream handlers, the summaries and the
/// actor, which saves them with the simulator's state).
#[derive(Debug, Default)]
pub struct Counters {
    pub frames_accepted: AtomicU64,
    pub frames_duplicate: AtomicU64,
    pub frames_out_of_order: AtomicU64,
    pub stalls: AtomicU64,
}

/// [`Counters`] as stored (`sessions.counters_json`).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SavedCounters {
    pub frames_accepted: u64,
    pub frames_duplicate: u64,
    pub frames_out_of_order: u64,
    pub stalls: u64,
}

impl Counters {
    pub fn saved(&self) -> SavedCounters {
        SavedCounters {
            frames_accepted: self.frames_accepted.load(Ordering::Relaxed),
            frames_duplicate: self.frames_duplicate.load(Ordering::Relaxed),
            frames_out_of_order: self.frames_out_of_order.load(Ordering::Relaxed),
            stalls: self.stalls.load(Ordering::Relaxed),
        }
    }

    pub fn restored(saved: SavedCounters) -> Counters {
        Counters {
            frames_accepted: AtomicU64::new(saved.frames_accepted),
            frames_duplicate: AtomicU64::new(saved.frames_duplicate),
            frames_out_of_order: AtomicU64::new(saved.frames_out_of_order),
            stalls: AtomicU64::new(saved.stalls),
        }
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(&self.saved()).unwrap_or_default()
    }
}

/// The registry's handle of a live session.
pub struct SessionHandle {
    pub id: String,
    pub clinic_id: String,
    pub patient_id: String,
    pub tx: mpsc::Sender<Msg>,
    pub streaming: AtomicBool,
    pub counters: Arc<Counters>,
    pub model_version_id: std::sync::Mutex<Option<String>>,
    pub spec: Arc<EngineSpec>,
}

impl SessionHandle {
    pub fn model_version(&self) -> Option<String> {
        self.model_version_id.lock().ok().and_then(|g| g.clone())
    }
}

pub struct ActorInit {
    pub session_id: String,
    pub arm: Arc<PatientArm>,
    pub spec: Arc<EngineSpec>,
    pub model: Option<(String, Arc<Identified>)>,
    pub state: Option<EngineState>,
    pub fault: Option<String>,
    pub counters: Arc<Counters>,
    pub store: Store,
    pub metrics: Arc<Metrics>,
    pub runtime: tokio::runtime::Handle,
}

/// Updates between saved snapshots of the simulator state (1 s at 30 Hz).
const SNAPSHOT_EVERY: u64 = 30;

/// Start the actor's thread; returns its channel.
pub fn spawn(init: ActorInit) -> std::io::Result<mpsc::Sender<Msg>> {
    let (tx, rx) = mpsc::channel(256);
    std::thread::Builder::new()
        .name(format!("session-{}", init.session_id))
        .stack_size(1 << 20)
        .spawn(move || {
            super::priority::short_slice();
            run_guarded(init, rx)
        })?;
    Ok(tx)
}

fn state_row(init: &ActorInit, state: &EngineState) -> StateRow {
    StateRow {
        session_id: init.session_id.clone(),
        state_json: serde_json::to_string(state).unwrap_or_default(),
        counters_json: init.counters.to_json(),
    }
}

/// Queue the periodic snapshot behind the session's telemetry, for the store's batch
/// writer. Like a telemetry row it is dropped (and counted) if the queue is full: the
/// actor never waits for the disk mid-stream, and the next snapshot follows a second
/// later.
fn snapshot_state(init: &ActorInit, state: &EngineState) {
    init.store.log(LogRecord::State(state_row(init, state)));
}

/// Queue the state of a fault, a step or a close, waiting for room if the queue is full:
/// a restart must find it.
fn save_state(init: &ActorInit, state: &EngineState) {
    if let Err(e) = init.store.save_state_blocking(state_row(init, state)) {
        tracing::error!(session = %init.session_id, error = %e, "saving the session state failed");
        init.metrics.store_error("save_state");
    }
}

fn log_stimulation(init: &ActorInit, t_s: f64, reason: &str, commands: &[StimCommand]) {
    init.store
        .log_for(&init.session_id, RecordKind::Stimulation, || {
            LogRecord::Stimulation(StimulationRow {
                session_id: init.session_id.clone(),
                t_s,
                reason: reason.into(),
                commands_json: serde_json::to_string(commands).unwrap_or_default(),
            })
        });
}

/// Attempts at writing a fault before the session answers again.
const FAULT_WRITE_ATTEMPTS: usize = 3;

/// Mark the session faulted in the store before the actor answers anything else (issue
/// 19): a fault that is not on disk could be forgotten by a restart. The actor's thread
/// is not a runtime thread, so it can wait for the write.
fn record_fault(init: &ActorInit, why: &str) {
    FaultWriter::of(init).write(why);
}

/// What writing a fault needs, kept apart from the actor's state so that a panic that
/// unwinds through the actor can still be written.
struct FaultWriter {
    session_id: String,
    store: Store,
    metrics: Arc<Metrics>,
    runtime: tokio::runtime::Handle,
}

impl FaultWriter {
    fn of(init: &ActorInit) -> FaultWriter {
        FaultWriter {
            session_id: init.session_id.clone(),
            store: init.store.clone(),
            metrics: init.metrics.clone(),
            runtime: init.runtime.clone(),
        }
    }

    fn write(&self, why: &str) {
        tracing::error!(session = %self.session_id, fault = %why, "session faulted: stimulation stopped");
        self.metrics.faults.fetch_add(1, Ordering::Relaxed);
        for attempt in 1..=FAULT_WRITE_ATTEMPTS {
            let written = self.runtime.block_on(self.store.set_session_status(
                &self.session_id,
                SessionStatus::Faulted,
                Some(why),
            ));
            match written {
                Ok(()) => return,
                Err(e) => {
                    tracing::error!(session = %self.session_id, attempt, error = %e, "writing the session's fault failed");
                    std::thread::sleep(std::time::Duration::from_millis(50 * attempt as u64));
                }
            }
        }
        self.metrics
            .fault_writes_failed
            .fetch_add(1, Ordering::Relaxed);
    }
}

/// The actor's body: a panic inside it ends the thread (its channel closes, so nothing
/// more is commanded; the streams send every channel off) and faults the session with
/// the panic's message as the reason.
fn run_guarded(init: ActorInit, rx: mpsc::Receiver<Msg>) {
    let faults = FaultWriter::of(&init);
    let ran = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| run(init, rx)));
    if let Err(payload) = ran {
        let message = payload
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| payload.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "no message".into());
        faults.write(&format!("the session's thread panicked: {message}"));
    }
}

fn summary(engine: &Engine) -> LiveSummary {
    LiveSummary {
        t_s: engine.t_s(),
        q_rad: engine.q_rad().to_vec(),
        wrist_m: engine.wrist_m(),
        updates: engine.updates(),
        u_applied: engine.u_applied().to_vec(),
        fault: engine.fault().map(str::to_string),
        has_model: engine.has_model(),
    }
}

fn run(mut init: ActorInit, mut rx: mpsc::Receiver<Msg>) {
    let arm = init.arm.clone();
    let spec = init.spec.clone();
    let mut state = init.state.take();
    let mut model = init.model.take();
    let mut pending_fault = init.fault.take();
    let mut carry: Option<EngineCarry> = None;
    'rebuild: loop {
        let knowledge = match &model {
            Some((_, id)) => match ArmKnowledge::new(id, &arm.plant) {
                Ok(k) => Some(k),
                Err(e) => {
                    pending_fault.get_or_insert(format!("the model version cannot be used: {e}"));
                    None
                }
            },
            None => None,
        };
        let pair = knowledge
            .as_ref()
            .zip(model.as_ref().map(|(_, id)| id.as_ref()));
        let built = match (carry.take(), pair) {
            // A new model version mid-session: the loop goes on under it.
            (Some(c), Some((k, id))) => {
                Engine::with_model(&arm.plant, &spec, k, id, c, &arm.x_rest)
            }
            (_, pair) => Engine::new(&arm.plant, &spec, pair, state.take(), &arm.x_rest),
        };
        let mut engine = match built {
            Ok(e) => e,
            Err(e) => {
                pending_fault.get_or_insert(e.to_string());
                match Engine::new(&arm.plant, &spec, None, None, &arm.x_rest) {
                    Ok(e) => e,
                    Err(e) => {
                        tracing::error!(session = %init.session_id, error = %e, "the session cannot start");
                        return;
                    }
                }
            }
        };
        if let Some(f) = pending_fault.take() {
            record_fault(&init, &f);
            return serve_faulted(rx, f);
        }
        if let Some(c) = engine.goal_choice() {
            tracing::info!(
                session = %init.session_id,
                goal_wrist_m = ?c.goal.wrist_m,
                postures_checked = c.checked,
                settled_error_mm = c.settled_error_m * 1e3,
                "goal chosen"
            );
        }
        let mut faulted = engine.fault().is_some();
        let mut last_snapshot = engine.updates();
        while let Some(msg) = rx.blocking_recv() {
            match msg {
                Msg::Emg {
                    block,
                    received,
                    reply,
                } => {
                    let r = engine.emg(&block);
                    let latency_us = received.elapsed().as_micros() as u64;
                    let r = r.map(|ups| {
                        for up in &ups {
                            init.metrics.tick(latency_us as f64 * 1e-6);
                            init.store
                                .log_for(&init.session_id, RecordKind::Telemetry, || {
                                    LogRecord::Telemetry(TelemetryRow {
                                        session_id: init.session_id.clone(),
                                        update_index: up.update_index,
                                        t_s: up.t_s,
                                        wrist_m: up.wrist_m,
                                        wrist_error_m: up.wrist_error_norm_m,
                                        voluntary_share: up.voluntary_share,
                                        u: up.u_applied.clone(),
                                        latency_us,
                                    })
                                });
                            log_stimulation(&init, up.t_s, "control", &up.commands);
                        }
                        ups.into_iter().map(|u| (u, latency_us)).collect()
                    });
                    if let Err(EngineError::Faulted(f)) = &r {
                        if !faulted {
                            faulted = true;
                            log_stimulation(&init, engine.t_s(), "fault", &engine.stop());
                            record_fault(&init, f);
                            save_state(&init, &engine.state());
                        }
                    }
                    if engine.updates() >= last_snapshot + SNAPSHOT_EVERY {
                        last_snapshot = engine.updates();
                        snapshot_state(&init, &engine.state());
                    }
                    let _ = reply.send(r);
                }
                Msg::Stop { reason, reply } => {
                    let commands = engine.stop();
                    log_stimulation(&init, engine.t_s(), reason.as_str(), &commands);
                    tracing::warn!(session = %init.session_id, reason = reason.as_str(), t_s = engine.t_s(), "stimulation stopped");
                    // A stall's stop must not wait for the disk either.
                    snapshot_state(&init, &engine.state());
                    let _ = reply.send(Stopped {
                        t_s: engine.emg_time_s(),
                        updates: engine.updates(),
                        commands,
                        wrist_error_m: engine.wrist_error_m(),
                    });
                }
                Msg::Step {
                    steps,
                    u,
                    hand_force_n,
                    reply,
                } => {
                    let r = engine.step(steps, u.as_deref(), hand_force_n);
                    if let Err(EngineError::Faulted(f)) = &r {
                        if !faulted {
                            faulted = true;
                            log_stimulation(&init, engine.t_s(), "fault", &engine.stop());
                            record_fault(&init, f);
                        }
                    } else if let Ok(commands) = &r {
                        if !commands.is_empty() {
                            log_stimulation(&init, engine.t_s(), "step", commands);
                        }
                    }
                    save_state(&init, &engine.state());
                    let _ = reply.send(r.map(|_| summary(&engine)));
                }
                Msg::Summary { reply } => {
                    let _ = reply.send(summary(&engine));
                }
                Msg::SetLimits {
                    limits,
                    recruitment,
                    reply,
                } => {
                    let r = engine.set_limits(limits, recruitment);
                    if r.is_ok() {
                        tracing::info!(session = %init.session_id, ?limits, "safety limits changed in the open session");
                        log_stimulation(&init, engine.t_s(), "limits", &[]);
                    }
                    let _ = reply.send(r);
                }
                Msg::SetModel { version_id, ident } => {
                    if faulted {
                        continue;
                    }
                    tracing::info!(session = %init.session_id, model_version = %version_id, "model version in force");
                    carry = Some(engine.into_carry());
                    model = Some((version_id, ident));
                    continue 'rebuild;
                }
                Msg::Close { reply } => {
                    let commands = engine.stop();
                    log_stimulation(&init, engine.t_s(), "close", &commands);
                    save_state(&init, &engine.state());
                    let _ = reply.send(());
                    return;
                }
            }
        }
        return;
    }
}

/// A session whose engine could not be built answers every request with the fault.
fn serve_faulted(mut rx: mpsc::Receiver<Msg>, fault: String) {
    let empty = LiveSummary {
        t_s: 0.0,
        q_rad: Vec::new(),
        wrist_m: [0.0; 3],
        updates: 0,
        u_applied: Vec::new(),
        fault: Some(fault.clone()),
        has_model: false,
    };
    while let Some(msg) = rx.blocking_recv() {
        match msg {
            Msg::Emg { reply, .. } => {
                let _ = reply.send(Err(EngineError::Faulted(fault.clone())));
            }
            Msg::Step { reply, .. } => {
                let _ = reply.send(Err(EngineError::Faulted(fault.clone())));
            }
            Msg::Stop { reply, .. } => {
                let _ = reply.send(Stopped {
                    t_s: 0.0,
                    updates: 0,
                    commands: Vec::new(),
                    wrist_error_m: None,
                });
            }
            Msg::Summary { reply } => {
                let _ = reply.send(empty.clone());
            }
            Msg::SetModel { .. } => {}
            Msg::SetLimits { reply, .. } => {
                // Nothing stimulates here: any limit holds.
                let _ = reply.send(Ok(()));
            }
            Msg::Close { reply } => {
                let _ = reply.send(());
                return;
            }
        }
    }
}
