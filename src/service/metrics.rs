//! Prometheus metrics in the text exposition format (version 0.0.4), kept by hand: a few
//! counters, gauges and fixed-bucket histograms need no client library.

use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

/// Histogram bucket upper bounds (s): 50 µs to 10 s.
const BUCKETS_S: [f64; 16] = [
    5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3, 1e-2, 2.5e-2, 5e-2, 0.1, 0.25, 0.5, 1.0, 2.5,
    10.0,
];

#[derive(Debug, Default, Clone)]
struct Histogram {
    counts: [u64; BUCKETS_S.len()],
    count: u64,
    sum_s: f64,
}

impl Histogram {
    fn observe(&mut self, v_s: f64) {
        for (i, b) in BUCKETS_S.iter().enumerate() {
            if v_s <= *b {
                self.counts[i] += 1;
            }
        }
        self.count += 1;
        self.sum_s += v_s;
    }

    fn write(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        for (i, b) in BUCKETS_S.iter().enumerate() {
            let _ = writeln!(
                out,
                "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {}",
                self.counts[i]
            );
        }
        let _ = writeln!(
            out,
            "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}",
            self.count
        );
        let brace = |s: &str| {
            if s.is_empty() {
                String::new()
            } else {
                format!("{{{s}}}")
            }
        };
        let _ = writeln!(out, "{name}_sum{} {}", brace(labels), self.sum_s);
        let _ = writeln!(out, "{name}_count{} {}", brace(labels), self.count);
    }
}

/// The store's lost records, for [`Metrics::render`].
#[derive(Debug, Clone, Copy, Default)]
pub struct StoreLosses {
    pub dropped: u64,
    pub dropped_stimulation: u64,
    pub failed: u64,
}

#[derive(Debug, Default)]
pub struct Metrics {
    http: Mutex<BTreeMap<(String, String, u16), u64>>,
    http_latency: Mutex<BTreeMap<(String, String), Histogram>>,
    grpc: Mutex<BTreeMap<(String, String), u64>>,
    tick: Mutex<Histogram>,
    pub active_sessions: AtomicU64,
    pub active_streams: AtomicU64,
    pub ident_jobs_running: AtomicU64,
    ident_jobs_done: Mutex<BTreeMap<String, u64>>,
    pub frames_rejected: AtomicU64,
    pub stalls: AtomicU64,
    pub faults: AtomicU64,
    /// Faults that could not be written to the store.
    pub fault_writes_failed: AtomicU64,
    /// Requests refused for a missing, malformed, unknown, revoked or expired key.
    pub auth_failures: AtomicU64,
    /// Of those, the ones beyond the audit's rate (counted, not audited).
    pub auth_failures_unaudited: AtomicU64,
    /// Other store writes that failed, by operation (each is also logged).
    store_errors: Mutex<BTreeMap<&'static str, u64>>,
}

impl Metrics {
    pub fn http_request(&self, method: &str, route: &str, status: u16, latency_s: f64) {
        if let Ok(mut m) = self.http.lock() {
            *m.entry((method.into(), route.into(), status)).or_default() += 1;
        }
        if let Ok(mut m) = self.http_latency.lock() {
            m.entry((method.into(), route.into()))
                .or_default()
                .observe(latency_s);
        }
    }

    pub fn grpc_request(&self, method: &str, code: &str) {
        if let Ok(mut m) = self.grpc.lock() {
            *m.entry((method.into(), code.into())).or_default() += 1;
        }
    }

    /// A control update's server-side latency.
    pub fn tick(&self, latency_s: f64) {
        if let Ok(mut h) = self.tick.lock() {
            h.observe(latency_s);
        }
    }

    pub fn ident_job_done(&self, status: crate::store::JobStatus) {
        if let Ok(mut m) = self.ident_jobs_done.lock() {
            *m.entry(status.as_str().into()).or_default() += 1;
        }
    }

    /// A failed store write that the caller could not return as an error.
    pub fn store_error(&self, operation: &'static str) {
        if let Ok(mut m) = self.store_errors.lock() {
            *m.entry(operation).or_default() += 1;
        }
    }

    pub fn render(&self, store: StoreLosses) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "# HELP fesarm_http_requests_total HTTP requests by route and status."
        );
        let _ = writeln!(out, "# TYPE fesarm_http_requests_total counter");
        if let Ok(m) = self.http.lock() {
            for ((method, route, status), n) in m.iter() {
                let _ = writeln!(
                    out,
                    "fesarm_http_requests_total{{method=\"{method}\",route=\"{route}\",status=\"{status}\"}} {n}"
                );
            }
        }
        let _ = writeln!(
            out,
            "# HELP fesarm_http_request_duration_seconds HTTP request latency."
        );
        let _ = writeln!(out, "# TYPE fesarm_http_request_duration_seconds histogram");
        if let Ok(m) = self.http_latency.lock() {
            for ((method, route), h) in m.iter() {
                h.write(
                    &mut out,
                    "fesarm_http_request_duration_seconds",
                    &format!("method=\"{method}\",route=\"{route}\""),
                );
            }
        }
        let _ = writeln!(
            out,
            "# HELP fesarm_grpc_requests_total gRPC calls by method and status code."
        );
        let _ = writeln!(out, "# TYPE fesarm_grpc_requests_total counter");
        if let Ok(m) = self.grpc.lock() {
            for ((method, code), n) in m.iter() {
                let _ = writeln!(
                    out,
                    "fesarm_grpc_requests_total{{method=\"{method}\",code=\"{code}\"}} {n}"
                );
            }
        }
        let _ = writeln!(
            out,
            "# HELP fesarm_control_tick_seconds Server-side latency of a control update."
        );
        let _ = writeln!(out, "# TYPE fesarm_control_tick_seconds histogram");
        if let Ok(h) = self.tick.lock() {
            h.write(&mut out, "fesarm_control_tick_seconds", "");
        }
        let gauge = |out: &mut String, name: &str, help: &str, v: u64| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} gauge");
            let _ = writeln!(out, "{name} {v}");
        };
        gauge(
            &mut out,
            "fesarm_active_sessions",
            "Open treatment sessions.",
            self.active_sessions.load(Ordering::Relaxed),
        );
        gauge(
            &mut out,
            "fesarm_active_streams",
            "Open EMG streams.",
            self.active_streams.load(Ordering::Relaxed),
        );
        gauge(
            &mut out,
            "fesarm_ident_jobs_running",
            "Identification jobs running.",
            self.ident_jobs_running.load(Ordering::Relaxed),
        );
        let counter = |out: &mut String, name: &str, help: &str, v: u64| {
            let _ = writeln!(out, "# HELP {name} {help}");
            let _ = writeln!(out, "# TYPE {name} counter");
            let _ = writeln!(out, "{name} {v}");
        };
        counter(
            &mut out,
            "fesarm_emg_frames_rejected_total",
            "EMG frames rejected as duplicate or out of order.",
            self.frames_rejected.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "fesarm_emg_stalls_total",
            "EMG streams that stalled for more than 200 ms.",
            self.stalls.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "fesarm_session_faults_total",
            "Sessions faulted by their simulator.",
            self.faults.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "fesarm_session_fault_writes_failed_total",
            "Session faults that could not be written to the store.",
            self.fault_writes_failed.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "fesarm_auth_failures_total",
            "Requests refused for a missing, malformed, unknown, revoked or expired key.",
            self.auth_failures.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "fesarm_auth_failures_unaudited_total",
            "Failed authentications beyond the audit log's rate, counted only.",
            self.auth_failures_unaudited.load(Ordering::Relaxed),
        );
        counter(
            &mut out,
            "fesarm_log_records_dropped_total",
            "Telemetry, stimulation-log and state-snapshot records dropped (a session's budget or a full write queue).",
            store.dropped,
        );
        counter(
            &mut out,
            "fesarm_stimulation_records_dropped_total",
            "Of the dropped records, the stimulation log's (telemetry is dropped first).",
            store.dropped_stimulation,
        );
        counter(
            &mut out,
            "fesarm_log_records_failed_total",
            "Telemetry, stimulation-log and session-state records whose batch write failed.",
            store.failed,
        );
        let _ = writeln!(
            out,
            "# HELP fesarm_ident_jobs_total Finished identification jobs by status."
        );
        let _ = writeln!(out, "# TYPE fesarm_ident_jobs_total counter");
        if let Ok(m) = self.ident_jobs_done.lock() {
            for (status, n) in m.iter() {
                let _ = writeln!(out, "fesarm_ident_jobs_total{{status=\"{status}\"}} {n}");
            }
        }
        let _ = writeln!(
            out,
            "# HELP fesarm_store_errors_total Store writes that failed in the background, by operation."
        );
        let _ = writeln!(out, "# TYPE fesarm_store_errors_total counter");
        if let Ok(m) = self.store_errors.lock() {
            for (operation, n) in m.iter() {
                let _ = writeln!(
                    out,
                    "fesarm_store_errors_total{{operation=\"{operation}\"}} {n}"
                );
            }
        }
        out
    }
}
