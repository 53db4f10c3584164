//! `fesarm loadtest`: N concurrent sessions, each streaming EMG (8 channels at 2 kHz by
//! default) over gRPC in real time for T seconds, against a server it starts itself (this
//! binary's `serve` on a temporary database, on loopback).
//!
//! It reports the errors (failed calls, stalls, non-control updates), the server-side
//! latency of the control updates (as the server measures it: from the arrival of the
//! frame that completed an update to the update), the client-side round trip, and the
//! server's resident memory before and while the sessions stream.

use super::io::CliError;
use crate::api::grpc::pb;
use crate::store::Store;
use std::io::{Read, Write};
use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

#[derive(Debug, clap::Args)]
pub struct LoadtestArgs {
    #[arg(long, default_value_t = 50)]
    pub sessions: usize,
    #[arg(long, default_value_t = 60.0)]
    pub duration_s: f64,
    #[arg(long, default_value_t = 8)]
    pub channels: usize,
    #[arg(long, default_value_t = 2000.0)]
    pub fs_hz: f64,
    /// EMG per gRPC frame (ms).
    #[arg(long, default_value_t = 20.0)]
    pub frame_ms: f64,
    /// Training targets of the one identification the sessions share.
    #[arg(long, default_value_t = 27)]
    pub targets: usize,
    /// Identification jobs to run in the same server while the sessions stream: each a
    /// new patient's first (full) identification of `--job-targets` targets, started
    /// again when it ends; after the streams the running ones are waited for.
    #[arg(long, default_value_t = 0)]
    pub jobs: usize,
    #[arg(long, default_value_t = 512)]
    pub job_targets: usize,
    /// HTTP/2 connections that the streams share (0: one per stream, as devices that
    /// reach the server directly).
    #[arg(long, default_value_t = 0)]
    pub connections: usize,
    #[arg(long)]
    pub json: bool,
}

fn http_json(
    addr: SocketAddr,
    method: &str,
    path: &str,
    key: &str,
    body: &serde_json::Value,
) -> Result<(u16, serde_json::Value), CliError> {
    let (status, body) = http_text(addr, method, path, key, body)?;
    // The servers answer small JSON bodies with a Content-Length (no chunking).
    Ok((
        status,
        serde_json::from_str(&body).unwrap_or(serde_json::Value::Null),
    ))
}

/// The value of an unlabelled Prometheus counter or gauge in `/metrics` text.
fn metric(text: &str, name: &str) -> Option<f64> {
    text.lines()
        .find_map(|l| l.strip_prefix(name)?.strip_prefix(' ')?.trim().parse().ok())
}

fn http_text(
    addr: SocketAddr,
    method: &str,
    path: &str,
    key: &str,
    body: &serde_json::Value,
) -> Result<(u16, String), CliError> {
    let err = |e: std::io::Error| CliError::Usage(format!("HTTP {method} {path}: {e}"));
    let mut s = std::net::TcpStream::connect_timeout(&addr, Duration::from_secs(5)).map_err(err)?;
    s.set_read_timeout(Some(Duration::from_secs(60)))
        .map_err(err)?;
    let payload = if method == "GET" {
        String::new()
    } else {
        body.to_string()
    };
    let req = format!(
        "{method} {path} HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {key}\r\nContent-Type: application/json\r\nContent-Length: {}\r\nConnection: close\r\n\r\n{payload}",
        payload.len()
    );
    s.write_all(req.as_bytes()).map_err(err)?;
    let mut buf = Vec::new();
    s.read_to_end(&mut buf).map_err(err)?;
    let text = String::from_utf8_lossy(&buf);
    let status: u16 = text.get(9..12).and_then(|c| c.parse().ok()).unwrap_or(0);
    let body = text.split("\r\n\r\n").nth(1).unwrap_or("");
    Ok((status, body.to_string()))
}

/// Poll an identification job until it ends; its final status.
async fn job_end(http: SocketAddr, key: &str, job: &str) -> Result<String, CliError> {
    loop {
        let path = format!("/v1/identifications/{job}");
        let (_, j) = call_http(http, key, "GET", path, serde_json::Value::Null).await?;
        match j["status"].as_str() {
            Some("queued" | "running") => tokio::time::sleep(Duration::from_millis(250)).await,
            Some(s) => return Ok(s.to_string()),
            None => return Err(CliError::Usage(format!("identification: {j}"))),
        }
    }
}

/// [`http_json`] off the runtime's threads.
async fn call_http(
    http: SocketAddr,
    key: &str,
    method: &'static str,
    path: String,
    body: serde_json::Value,
) -> Result<(u16, serde_json::Value), CliError> {
    let key = key.to_string();
    tokio::task::spawn_blocking(move || http_json(http, method, &path, &key, &body))
        .await
        .map_err(|e| CliError::Usage(e.to_string()))?
}

fn rss_kb(pid: u32) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    s.lines()
        .find(|l| l.starts_with("VmRSS:"))?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

/// CPU time (s, user + system) of process `pid`, or with `threads_named` of its threads
/// whose names start so; from /proc at the kernel's 100 ticks per second.
fn cpu_s(pid: u32, threads_named: Option<&str>) -> f64 {
    let ticks = |stat: &str| -> Option<u64> {
        // Fields after the parenthesised name: state is field 3, utime 14, stime 15.
        let rest = stat.rsplit_once(')')?.1;
        let f: Vec<&str> = rest.split_whitespace().collect();
        Some(f.get(11)?.parse::<u64>().ok()? + f.get(12)?.parse::<u64>().ok()?)
    };
    let total = match threads_named {
        None => std::fs::read_to_string(format!("/proc/{pid}/stat"))
            .ok()
            .and_then(|s| ticks(&s))
            .unwrap_or(0),
        Some(prefix) => std::fs::read_dir(format!("/proc/{pid}/task"))
            .map(|dir| {
                dir.flatten()
                    .filter(|t| {
                        std::fs::read_to_string(t.path().join("comm"))
                            .is_ok_and(|c| c.starts_with(prefix))
                    })
                    .filter_map(|t| {
                        std::fs::read_to_string(t.path().join("stat"))
                            .ok()
                            .and_then(|s| ticks(&s))
                    })
                    .sum()
            })
            .unwrap_or(0),
    };
    total as f64 / 100.0
}

/// CPU seconds of the server, its job threads and this generator, for one window.
#[derive(Clone, Copy)]
struct CpuTimes {
    server_s: f64,
    jobs_s: f64,
    generator_s: f64,
}

impl CpuTimes {
    fn now(server_pid: u32) -> CpuTimes {
        CpuTimes {
            server_s: cpu_s(server_pid, None),
            jobs_s: cpu_s(server_pid, Some("ident-")),
            generator_s: cpu_s(std::process::id(), None),
        }
    }
}

fn free_addr() -> Result<SocketAddr, CliError> {
    std::net::TcpListener::bind("127.0.0.1:0")
        .and_then(|l| l.local_addr())
        .map_err(|e| CliError::Usage(format!("no free port: {e}")))
}

fn percentile(v: &mut [u64], p: f64) -> u64 {
    if v.is_empty() {
        return 0;
    }
    v.sort_unstable();
    let k = ((p / 100.0) * (v.len() - 1) as f64).round() as usize;
    v[k.min(v.len() - 1)]
}

#[derive(Default)]
struct StreamStats {
    updates: u64,
    frames: u64,
    errors: Vec<String>,
    stalls: u64,
    server_latency_us: Vec<u64>,
    /// The generator's own lateness (a frame sent after its tick's deadline): a stall
    /// that follows frames sent late is the generator's, not the server's.
    send_late_max_us: u64,
    /// Frames sent more than [`LATE_FRAME_MS`] after their deadline.
    frames_sent_late: u64,
    /// Sends that waited more than [`LATE_FRAME_MS`] for room in the stream (the
    /// server not reading): lateness that is the server's back-pressure.
    sends_blocked: u64,
}

/// A frame this late leaves the server without input for most of its stall window.
const LATE_FRAME_MS: u64 = 100;

pub fn run(args: LoadtestArgs) -> Result<(), CliError> {
    if args.sessions == 0 || args.sessions > 1000 {
        return Err(CliError::Usage("--sessions: between 1 and 1000".into()));
    }
    if !(args.duration_s > 0.0 && args.duration_s <= 3600.0) {
        return Err(CliError::Usage("--duration-s: in (0, 3600]".into()));
    }
    if !(args.frame_ms >= 1.0 && args.frame_ms <= 100.0) {
        return Err(CliError::Usage("--frame-ms: in [1, 100]".into()));
    }
    if args.jobs > 16 {
        return Err(CliError::Usage("--jobs: at most 16".into()));
    }
    if !(8..=4096).contains(&args.job_targets) {
        return Err(CliError::Usage("--job-targets: between 8 and 4096".into()));
    }
    // The server opens at most this many streams on a connection; the rest would wait.
    let per_connection = crate::api::GRPC_MAX_CONCURRENT_STREAMS as usize;
    let fewest = args.sessions.div_ceil(per_connection);
    if args.connections != 0 && args.connections < fewest {
        return Err(CliError::Usage(format!(
            "--connections: 0 (one per stream) or at least {fewest}: the server takes {per_connection} streams on a connection"
        )));
    }
    let dir = std::env::temp_dir().join(format!("fesarm-loadtest-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(|e| CliError::Usage(e.to_string()))?;
    let result = run_in(&args, &dir);
    let _ = std::fs::remove_dir_all(&dir);
    result
}

fn run_in(args: &LoadtestArgs, dir: &std::path::Path) -> Result<(), CliError> {
    let db: PathBuf = dir.join("fesarm.db");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| CliError::Usage(e.to_string()))?;
    let key = rt.block_on(async {
        let store = Store::open(&db)
            .await
            .map_err(|e| CliError::Usage(e.to_string()))?;
        let c = store
            .create_clinic(&crate::service::auth::new_id("cli"), "loadtest")
            .await
            .map_err(|e| CliError::Usage(e.to_string()))?;
        let (key, hash) = crate::service::auth::new_key().map_err(CliError::Usage)?;
        store
            .insert_key(crate::store::NewKey {
                id: &crate::service::auth::new_id("key"),
                clinic_id: &c.id,
                role: crate::store::Role::Clinician,
                key_sha256: &hash,
                session_id: None,
                label: "loadtest",
                expires_at: None,
            })
            .await
            .map_err(|e| CliError::Usage(e.to_string()))?;
        store.close().await;
        Ok::<_, CliError>(key)
    })?;
    let (http, grpc) = (free_addr()?, free_addr()?);
    let exe = std::env::current_exe().map_err(|e| CliError::Usage(e.to_string()))?;
    let mut child = std::process::Command::new(exe)
        .arg("serve")
        .env("FESARM_DB", &db)
        .env("FESARM_HTTP_ADDR", http.to_string())
        .env("FESARM_GRPC_ADDR", grpc.to_string())
        .env("FESARM_LOG", "warn")
        // One patient's sessions stand for a replica's many patients; the job runner's
        // patients are one clinic too (issue 21's quotas are per patient and clinic).
        .env(
            "FESARM_QUOTA_SESSIONS_PER_PATIENT",
            args.sessions.to_string(),
        )
        .env(
            "FESARM_QUOTA_SESSIONS_PER_CLINIC",
            (args.sessions + args.jobs + 1).to_string(),
        )
        .env("FESARM_QUOTA_JOBS_PER_CLINIC", (args.jobs + 1).to_string())
        .stdout(std::process::Stdio::null())
        .stderr(
            std::fs::File::create(dir.join("server.log"))
                .map_err(|e| CliError::Usage(e.to_string()))?,
        )
        .spawn()
        .map_err(|e| CliError::Usage(format!("starting the server: {e}")))?;
    let out = rt.block_on(drive(args, http, grpc, &key, child.id()));
    let _ = std::process::Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status();
    let _ = child.wait();
    let report = out?;
    if args.json {
        println!(
            "{}",
            serde_json::to_string_pretty(&report).unwrap_or_default()
        );
    } else {
        let g = |k: &str| report[k].clone();
        let connections = match args.connections {
            0 => "one connection each".to_string(),
            n => format!("{n} shared connections"),
        };
        println!(
            "{} sessions × {} channels at {} Hz for {} s over gRPC ({connections})",
            args.sessions, args.channels, args.fs_hz, args.duration_s
        );
        println!(
            "updates {} of {} expected, frames {}, errors {}, stalls {}",
            g("updates"),
            g("updates_expected"),
            g("frames"),
            g("errors"),
            g("stalls")
        );
        println!(
            "generator: frames sent > {LATE_FRAME_MS} ms late {} (latest {} ms), sends held back by the server > {LATE_FRAME_MS} ms {}",
            g("generator_frames_late"),
            g("generator_late_max_ms"),
            g("generator_sends_blocked")
        );
        println!(
            "server-side update latency µs: p50 {} p99 {} max {}",
            g("server_latency_p50_us"),
            g("server_latency_p99_us"),
            g("server_latency_max_us")
        );
        println!(
            "CPU while streaming (core-s): server {} (its job threads {}), generator {}",
            g("cpu_server_s"),
            g("cpu_server_jobs_s"),
            g("cpu_generator_s")
        );
        println!(
            "store: {} log records dropped (of them stimulation log {}; budgets or a full queue), {} in failed batches",
            g("log_records_dropped"),
            g("stimulation_records_dropped"),
            g("log_records_failed")
        );
        println!(
            "server RSS: {} MB idle (1 session), {} MB streaming; {} MB per added session",
            g("rss_idle_mb"),
            g("rss_streaming_mb"),
            g("mb_per_session")
        );
        if args.jobs > 0 {
            println!(
                "identification jobs beside the streams ({} targets): {} started, {} succeeded, durations s {}",
                args.job_targets,
                g("jobs_started"),
                g("jobs_succeeded"),
                g("job_durations_s")
            );
            if let Some(f) = report["job_failures"].as_array().filter(|a| !a.is_empty()) {
                println!("job runners stopped early: {f:?}");
            }
        }
        if let Some(e) = report["first_errors"].as_array().filter(|a| !a.is_empty()) {
            println!("first errors: {e:?}");
        }
    }
    Ok(())
}

async fn drive(
    args: &LoadtestArgs,
    http: SocketAddr,
    grpc: SocketAddr,
    key: &str,
    server_pid: u32,
) -> Result<serde_json::Value, CliError> {
    let t0 = Instant::now();
    while !super::serve::healthcheck(&format!("http://{http}/healthz"))? {
        if t0.elapsed() > Duration::from_secs(30) {
            return Err(CliError::Usage("the server did not come up".into()));
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let call = |method: &'static str, path: String, body: serde_json::Value| {
        call_http(http, key, method, path, body)
    };
    let (s, p) = call(
        "POST",
        "/v1/patients".into(),
        serde_json::json!({"name": "load"}),
    )
    .await?;
    if s != 200 {
        return Err(CliError::Usage(format!("creating the patient: {s} {p}")));
    }
    // EMG channel c records from stimulation group c (while there are groups).
    let groups: Vec<serde_json::Value> = p["stim_groups"].as_array().cloned().unwrap_or_default();
    let emg = serde_json::json!({
        "fs_hz": args.fs_hz,
        "channel_groups": (0..args.channels).map(|c| groups.get(c).cloned().unwrap_or(serde_json::Value::Null)).collect::<Vec<_>>(),
        "mvc_envelope_mv": vec![0.8; args.channels],
    });
    let path = format!("/v1/patients/{}", p["id"].as_str().unwrap_or_default());
    let (s, p) = call("PATCH", path, serde_json::json!({"emg": emg})).await?;
    if s != 200 {
        return Err(CliError::Usage(format!(
            "setting the EMG channels: {s} {p}"
        )));
    }
    let pid = p["id"].as_str().unwrap_or_default().to_string();
    let (s, first) = call(
        "POST",
        format!("/v1/patients/{pid}/sessions"),
        serde_json::json!({"identification": {"targets": args.targets, "held_out_per_axis": 2}}),
    )
    .await?;
    if s != 200 {
        return Err(CliError::Usage(format!(
            "opening the first session: {s} {first}"
        )));
    }
    let job = first["identification_job_id"]
        .as_str()
        .unwrap_or_default()
        .to_string();
    let status = job_end(http, key, &job).await?;
    if status != "succeeded" {
        return Err(CliError::Usage(format!("identification: {status}")));
    }
    let rss_idle = rss_kb(server_pid).unwrap_or(0);
    let mut sessions = vec![first["id"].as_str().unwrap_or_default().to_string()];
    for _ in 1..args.sessions {
        let (s, v) = call(
            "POST",
            format!("/v1/patients/{pid}/sessions"),
            serde_json::json!({"identify": false}),
        )
        .await?;
        if s != 200 {
            return Err(CliError::Usage(format!("opening a session: {s} {v}")));
        }
        sessions.push(v["id"].as_str().unwrap_or_default().to_string());
    }
    let frame_len = (args.fs_hz * args.frame_ms / 1000.0).round().max(1.0) as usize;
    let frames = (args.duration_s * 1000.0 / args.frame_ms).round() as u64;
    let cpu_before = CpuTimes::now(server_pid);
    let peak_rss = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let sampler = {
        let peak = peak_rss.clone();
        tokio::spawn(async move {
            loop {
                tokio::time::sleep(Duration::from_millis(500)).await;
                if let Some(r) = rss_kb(server_pid) {
                    peak.fetch_max(r, std::sync::atomic::Ordering::Relaxed);
                }
            }
        })
    };
    let streaming = Arc::new(std::sync::atomic::AtomicBool::new(true));
    let job_tasks: Vec<_> = (0..args.jobs)
        .map(|k| {
            let (key, streaming, targets) = (key.to_string(), streaming.clone(), args.job_targets);
            tokio::spawn(async move { run_jobs(http, &key, k, targets, &streaming).await })
        })
        .collect();
    let shared = connect_shared(grpc, args.connections.min(args.sessions)).await?;
    let mut tasks = Vec::new();
    for (i, sid) in sessions.iter().enumerate() {
        let connection = (!shared.is_empty()).then(|| shared[i % shared.len()].clone());
        let (sid, key, channels, fs, frame_ms) = (
            sid.clone(),
            key.to_string(),
            args.channels,
            args.fs_hz,
            args.frame_ms,
        );
        tasks.push(tokio::spawn(async move {
            stream_one(
                grpc, connection, &key, &sid, i as u64, channels, fs, frame_len, frames, frame_ms,
            )
            .await
        }));
        // Stagger the starts over one frame so that the sessions do not tick in lockstep.
        tokio::time::sleep(Duration::from_secs_f64(
            args.frame_ms / 1000.0 / args.sessions as f64,
        ))
        .await;
    }
    let mut all = StreamStats::default();
    for t in tasks {
        let s = t.await.unwrap_or_else(|e| StreamStats {
            errors: vec![e.to_string()],
            ..Default::default()
        });
        all.updates += s.updates;
        all.frames += s.frames;
        all.stalls += s.stalls;
        all.send_late_max_us = all.send_late_max_us.max(s.send_late_max_us);
        all.frames_sent_late += s.frames_sent_late;
        all.sends_blocked += s.sends_blocked;
        all.errors.extend(s.errors);
        all.server_latency_us.extend(s.server_latency_us);
    }
    sampler.abort();
    let cpu_after = CpuTimes::now(server_pid);
    streaming.store(false, std::sync::atomic::Ordering::SeqCst);
    let mut jobs = JobStats::default();
    for t in job_tasks {
        match t.await {
            Ok(s) => {
                jobs.started += s.started;
                jobs.succeeded += s.succeeded;
                jobs.durations_s.extend(s.durations_s);
                jobs.failures.extend(s.failures);
            }
            Err(e) => jobs.failures.push(format!("job runner: {e}")),
        }
    }
    // A runner's failure is an error of the run too (it also stands in `job_failures`,
    // where the first five errors of the streams cannot hide it).
    all.errors.extend(jobs.failures.iter().cloned());
    let rss_streaming = peak_rss.load(std::sync::atomic::Ordering::Relaxed);
    // Records the store lost: dropped by a full queue, or in a batch that failed.
    let metrics = {
        let key = key.to_string();
        tokio::task::spawn_blocking(move || {
            http_text(http, "GET", "/metrics", &key, &serde_json::Value::Null)
        })
        .await
        .map_err(|e| CliError::Usage(e.to_string()))??
        .1
    };
    let lost = |name: &str| metric(&metrics, name).unwrap_or(f64::NAN);
    let expected = (frames as f64 * frame_len as f64 / fs_per_update(args.fs_hz)).round() as u64
        * args.sessions as u64;
    let mut lat = all.server_latency_us.clone();
    let mb = |kb: u64| (kb as f64 / 1024.0 * 10.0).round() / 10.0;
    Ok(serde_json::json!({
        "sessions": args.sessions,
        "duration_s": args.duration_s,
        "channels": args.channels,
        "fs_hz": args.fs_hz,
        "frame_ms": args.frame_ms,
        "frames": all.frames,
        "updates": all.updates,
        "updates_expected": expected,
        "errors": all.errors.len(),
        "stalls": all.stalls,
        "generator_late_max_ms": all.send_late_max_us as f64 / 1000.0,
        "generator_frames_late": all.frames_sent_late,
        "generator_sends_blocked": all.sends_blocked,
        "first_errors": all.errors.iter().take(5).collect::<Vec<_>>(),
        "server_latency_p50_us": percentile(&mut lat, 50.0),
        "server_latency_p99_us": percentile(&mut lat, 99.0),
        "server_latency_max_us": lat.last().copied().unwrap_or(0),
        "log_records_dropped": lost("fesarm_log_records_dropped_total"),
        "stimulation_records_dropped": lost("fesarm_stimulation_records_dropped_total"),
        "log_records_failed": lost("fesarm_log_records_failed_total"),
        // Where the two cores went while the sessions streamed (core-seconds).
        "cpu_server_s": cpu_after.server_s - cpu_before.server_s,
        "cpu_server_jobs_s": cpu_after.jobs_s - cpu_before.jobs_s,
        "cpu_generator_s": cpu_after.generator_s - cpu_before.generator_s,
        "rss_idle_mb": mb(rss_idle),
        "rss_streaming_mb": mb(rss_streaming),
        "connections": args.connections,
        "jobs": args.jobs,
        "job_targets": args.job_targets,
        "jobs_started": jobs.started,
        "jobs_succeeded": jobs.succeeded,
        "job_durations_s": jobs.durations_s,
        "job_failures": jobs.failures,
        "mb_per_session": if args.sessions > 1 { ((mb(rss_streaming.saturating_sub(rss_idle)) / (args.sessions - 1) as f64) * 100.0).round() / 100.0 } else { 0.0 },
    }))
}

#[derive(Debug, Default)]
struct JobStats {
    started: usize,
    succeeded: usize,
    durations_s: Vec<f64>,
    /// Why a runner stopped before the streams ended; its counts up to then still count.
    failures: Vec<String>,
}

/// One job runner of `--jobs`: while the sessions stream, a new patient's first
/// identification after another (a full protocol each time); the one running when the
/// streams end is waited for, so that its duration is measured beside the load. A failed
/// request ends the runner with what it had counted and the failure beside it (a 300-
/// session run once printed "0 started" for a job that had run: a failed status poll
/// had dropped the counts).
async fn run_jobs(
    http: SocketAddr,
    key: &str,
    runner: usize,
    targets: usize,
    streaming: &std::sync::atomic::AtomicBool,
) -> JobStats {
    let mut stats = JobStats::default();
    let call = |method: &'static str, path: String, body: serde_json::Value| {
        call_http(http, key, method, path, body)
    };
    let ended: Result<(), CliError> = async {
        while streaming.load(std::sync::atomic::Ordering::SeqCst) {
            let name = format!("job-{runner}-{}", stats.started);
            let (s, p) = call(
                "POST",
                "/v1/patients".into(),
                serde_json::json!({"name": name}),
            )
            .await?;
            if s != 200 {
                return Err(CliError::Usage(format!(
                    "creating a job's patient: {s} {p}"
                )));
            }
            let pid = p["id"].as_str().unwrap_or_default().to_string();
            let t0 = Instant::now();
            let (s, session) = call(
                "POST",
                format!("/v1/patients/{pid}/sessions"),
                serde_json::json!({"identification": {"targets": targets, "held_out_per_axis": 2}}),
            )
            .await?;
            if s != 200 {
                return Err(CliError::Usage(format!(
                    "opening a job's session: {s} {session}"
                )));
            }
            stats.started += 1;
            let job = session["identification_job_id"]
                .as_str()
                .unwrap_or_default()
                .to_string();
            let status = job_end(http, key, &job).await?;
            if status == "succeeded" {
                stats.succeeded += 1;
                stats
                    .durations_s
                    .push((t0.elapsed().as_secs_f64() * 10.0).round() / 10.0);
            }
            let sid = session["id"].as_str().unwrap_or_default();
            call(
                "POST",
                format!("/v1/sessions/{sid}/close"),
                serde_json::json!({}),
            )
            .await?;
        }
        Ok(())
    }
    .await;
    if let Err(e) = ended {
        stats.failures.push(format!("job runner {runner}: {e}"));
    }
    stats
}

async fn connect(grpc: SocketAddr) -> Result<tonic::transport::Channel, String> {
    tonic::transport::Endpoint::from_shared(format!("http://{grpc}"))
        .map_err(|e| e.to_string())?
        .tcp_nodelay(true)
        .connect()
        .await
        .map_err(|e| format!("connect: {e}"))
}

/// `n` HTTP/2 connections for the streams to share, as a gateway's upstream pool does
/// (Envoy multiplexes its streams to a replica over one connection per worker).
async fn connect_shared(
    grpc: SocketAddr,
    n: usize,
) -> Result<Vec<tonic::transport::Channel>, CliError> {
    let mut shared = Vec::with_capacity(n);
    for _ in 0..n {
        shared.push(connect(grpc).await.map_err(CliError::Usage)?);
    }
    Ok(shared)
}

fn fs_per_update(fs_hz: f64) -> f64 {
    fs_hz / 30.0
}

#[allow(clippy::too_many_arguments)]
async fn stream_one(
    grpc: SocketAddr,
    connection: Option<tonic::transport::Channel>,
    key: &str,
    sid: &str,
    seed: u64,
    channels: usize,
    fs_hz: f64,
    frame_len: usize,
    frames: u64,
    frame_ms: f64,
) -> StreamStats {
    let mut stats = StreamStats::default();
    let channel = match connection {
        Some(c) => c,
        None => match connect(grpc).await {
            Ok(c) => c,
            Err(e) => {
                stats.errors.push(e);
                return stats;
            }
        },
    };
    let Ok(header) = format!("Bearer {key}").parse::<tonic::metadata::MetadataValue<_>>() else {
        stats.errors.push("bad key".into());
        return stats;
    };
    let mut client = pb::fes_arm_client::FesArmClient::with_interceptor(
        channel,
        move |mut r: tonic::Request<()>| {
            r.metadata_mut().insert("authorization", header.clone());
            Ok(r)
        },
    );
    // One second of synthetic EMG (activation 0.1), looped.
    let n = channels;
    let second = fs_hz.round() as usize;
    let mut emg = vec![0.0; second * n];
    match crate::emg::EmgSynthesizer::new(
        crate::emg::SynthConfig::default(),
        fs_hz,
        &vec![1.0; n],
        seed,
    ) {
        Ok(mut s) => {
            if let Err(e) = s.synthesize(&vec![0.1; second * n], &[], &mut emg) {
                stats.errors.push(e.to_string());
                return stats;
            }
        }
        Err(e) => {
            stats.errors.push(e.to_string());
            return stats;
        }
    }
    // Per channel, the second and a frame more, so that every frame is one slice (300
    // generators share the server's two cores).
    let looped: Vec<Vec<f32>> = (0..n)
        .map(|c| {
            (0..second + frame_len)
                .map(|i| emg[(i % second) * n + c] as f32)
                .collect()
        })
        .collect();
    let (tx, rx) = tokio::sync::mpsc::channel::<pb::EmgFrame>(8);
    let sid_s = sid.to_string();
    let sender = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs_f64(frame_ms / 1000.0));
        let mut pos = 0usize;
        let (mut late_max_us, mut late_frames, mut blocked) = (0u64, 0u64, 0u64);
        for seq in 1..=frames {
            let deadline = tick.tick().await;
            let late_us = deadline.elapsed().as_micros() as u64;
            late_max_us = late_max_us.max(late_us);
            late_frames += u64::from(late_us > LATE_FRAME_MS * 1000);
            let chans = looped
                .iter()
                .map(|c| pb::ChannelSamples {
                    samples: c[pos..pos + frame_len].to_vec(),
                })
                .collect();
            pos = (pos + frame_len) % second;
            let f = pb::EmgFrame {
                session_id: sid_s.clone(),
                sequence: seq,
                device_timestamp_us: 0,
                channels: chans,
                pulses: Vec::new(),
                measured: None,
            };
            let sent = std::time::Instant::now();
            if tx.send(f).await.is_err() {
                return (seq - 1, late_max_us, late_frames, blocked);
            }
            blocked += u64::from(sent.elapsed().as_millis() as u64 > LATE_FRAME_MS);
        }
        // Hold the stream open briefly so the last updates arrive, then close it.
        tokio::time::sleep(Duration::from_millis(50)).await;
        (frames, late_max_us, late_frames, blocked)
    });
    match client
        .stream_emg(tokio_stream::wrappers::ReceiverStream::new(rx))
        .await
    {
        Ok(resp) => {
            let mut inbound = resp.into_inner();
            loop {
                match inbound.message().await {
                    Ok(Some(u)) => {
                        if u.reason == pb::UpdateReason::Control as i32 {
                            stats.updates += 1;
                            stats.server_latency_us.push(u.server_latency_us);
                        } else if u.reason == pb::UpdateReason::Stall as i32 {
                            stats.stalls += 1;
                        } else {
                            stats
                                .errors
                                .push(format!("update reason {}: {}", u.reason, u.message));
                        }
                    }
                    Ok(None) => break,
                    Err(e) => {
                        stats.errors.push(format!("stream: {e}"));
                        break;
                    }
                }
            }
        }
        Err(e) => stats.errors.push(format!("StreamEmg: {e}")),
    }
    (
        stats.frames,
        stats.send_late_max_us,
        stats.frames_sent_late,
        stats.sends_blocked,
    ) = sender.await.unwrap_or((0, 0, 0, 0));
    stats
}
