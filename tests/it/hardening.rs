//! Issue 21 acceptance, quotas, timeouts, records and audit, on a real server on loopback
//! (REST through reqwest, gRPC through the generated client, a real SQLite file): a
//! second open session of a patient and jobs beyond the clinic's quota get 429 while
//! another clinic's job runs next; closing a session cancels its jobs and a reaching run
//! can be cancelled; a client that sends its headers a byte a second is cut off; one
//! session's flood of records loses none of another's; a limit change is in
//! `GET /v1/audit` with its old and new values.

use crate::service_common::*;
use fesarm::store::{
    AuditEntry, LogRecord, PatientRow, SessionStatus, StimulationRow, Store, TelemetryRow,
    now_rfc3339,
};
use serde_json::{Value, json};
use std::time::{Duration, Instant};

/// A 429 naming `quota`.
fn assert_quota(res: &(u16, Value), quota: &str) {
    assert_eq!(res.0, 429, "{}", res.1);
    assert_eq!(res.1["error"]["code"], "quota_exceeded", "{}", res.1);
    assert_eq!(res.1["error"]["quota"], quota, "{}", res.1);
    let message = res.1["error"]["message"].as_str().unwrap_or_default();
    assert!(
        message.contains(quota),
        "the message names the quota: {message}"
    );
}

async fn job_status(rest: &Rest, job_id: &str) -> String {
    let (s, j) = rest.get(&format!("/v1/identifications/{job_id}")).await;
    assert_eq!(s, 200, "{j}");
    text(&j, "status")
}

async fn wait_reach(rest: &Rest, run_id: &str, limit: Duration) -> Value {
    let t0 = Instant::now();
    loop {
        let (s, r) = rest.get(&format!("/v1/reaching-runs/{run_id}")).await;
        assert_eq!(s, 200, "{r}");
        if r["status"] != "running" {
            return r;
        }
        assert!(t0.elapsed() < limit, "run {run_id} still running: {r}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn quotas_refuse_with_429_and_a_freed_slot_goes_to_the_next_clinic() {
    let dir = TempDir::new("quotas");
    let db = dir.0.join("fesarm.db");
    let a = create_key(&db, "Clinic A", "admin", None);
    let b = create_key(&db, "Clinic B", "admin", None);
    let server = start_in_process(&dir, fesarm::service::ServiceOptions::default()).await;
    let quotas = fesarm::service::Quotas::default();
    let a = Rest::new(&format!("http://{}", server.http_addr), &a);
    let b = a.with_key(&b);
    let ident = json!({"identification": small_ident()});

    // Clinic A fills its job quota: one identification runs, the others queue.
    let mut a_sessions = Vec::new();
    for k in 0..quotas.jobs_per_clinic {
        let pid = text(
            &a.ok("/v1/patients", json!({"name": format!("a{k}")})).await,
            "id",
        );
        let s = a
            .ok(&format!("/v1/patients/{pid}/sessions"), ident.clone())
            .await;
        a_sessions.push((pid, text(&s, "id"), text(&s, "identification_job_id")));
    }
    // The patient's second open session, and a job beyond the clinic's quota: 429, and
    // the refused job leaves no session behind.
    let (p0, s0, _) = a_sessions[0].clone();
    assert_quota(
        &a.post(&format!("/v1/patients/{p0}/sessions"), ident.clone())
            .await,
        "sessions_per_patient",
    );
    let extra = text(&a.ok("/v1/patients", json!({"name": "extra"})).await, "id");
    assert_quota(
        &a.post(&format!("/v1/patients/{extra}/sessions"), ident.clone())
            .await,
        "jobs_per_clinic",
    );
    assert_eq!(
        a.get(&format!("/v1/patients/{extra}/sessions")).await.1,
        json!([])
    );
    assert_quota(
        &a.post(&format!("/v1/sessions/{s0}/identifications"), small_ident())
            .await,
        "jobs_per_clinic",
    );

    // Clinic B's job is not behind all of A's: it gets the slot A's running job frees.
    let pb = text(&b.ok("/v1/patients", json!({"name": "b"})).await, "id");
    let sb = b
        .ok(&format!("/v1/patients/{pb}/sessions"), ident.clone())
        .await;
    let b_job = wait_job(
        &b,
        &text(&sb, "identification_job_id"),
        Duration::from_secs(120),
    )
    .await;
    assert_eq!(b_job["status"], "succeeded", "{b_job}");
    let mut a_states = Vec::new();
    for (_, _, job) in &a_sessions {
        a_states.push(job_status(&a, job).await);
    }
    eprintln!("when clinic B's job succeeded, clinic A's were {a_states:?}");
    assert_eq!(a_states[0], "succeeded", "{a_states:?}");
    assert!(
        a_states[2..].iter().all(|s| s == "queued"),
        "B's job ran second, before A's third and fourth: {a_states:?}"
    );

    // Closing a session cancels its job, queued or running, and frees the quota.
    for (_, sid, job) in &a_sessions[1..] {
        a.ok(&format!("/v1/sessions/{sid}/close"), json!({})).await;
        assert_eq!(job_status(&a, job).await, "cancelled");
    }
    a.ok(&format!("/v1/sessions/{s0}/identifications"), small_ident())
        .await;

    // A reaching run can be cancelled; its slot is freed for the next run at once.
    let sid_b = text(&sb, "id");
    let big = b
        .ok(
            &format!("/v1/sessions/{sid_b}/reaching-runs"),
            json!({"to_m": [0.0, -0.3, 0.3], "feasibility_counts": [12, 12, 12]}),
        )
        .await;
    let big_id = text(&big, "id");
    tokio::time::sleep(Duration::from_millis(500)).await;
    let cancelled = b
        .ok(&format!("/v1/reaching-runs/{big_id}/cancel"), json!({}))
        .await;
    assert_eq!(cancelled["status"], "cancelled", "{cancelled}");
    let (s, v) = b
        .post(&format!("/v1/reaching-runs/{big_id}/cancel"), json!({}))
        .await;
    assert_eq!(s, 409, "an ended run cannot be cancelled again: {v}");
    let t0 = Instant::now();
    let small = b
        .ok(
            &format!("/v1/sessions/{sid_b}/reaching-runs"),
            json!({"to_m": [0.0, -0.3, 0.3], "feasibility_counts": [2, 2, 2]}),
        )
        .await;
    let small = wait_reach(&b, &text(&small, "id"), Duration::from_secs(120)).await;
    eprintln!(
        "after the cancel, the next run ended {} in {:?} ({})",
        small["status"],
        t0.elapsed(),
        small["error"]
    );
    // It ran: its whole map was built (whether the tiny map reaches the target or not).
    assert_eq!(
        (&small["progress_done"], &small["progress_total"]),
        (&json!(8), &json!(8)),
        "{small}"
    );
    let big = wait_reach(&b, &big_id, Duration::from_secs(5)).await;
    assert_eq!(big["status"], "cancelled", "{big}");
    assert!(
        big["result"].is_null(),
        "a cancelled run has no result: {big}"
    );
    server.shutdown().await;
}

/// Slowloris: the request line and headers one byte a second. The server closes the
/// connection at its header-read timeout instead of waiting for the blank line.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_slow_client_is_cut_off_by_the_header_timeout() {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let dir = TempDir::new("slowloris");
    let server = start_in_process(&dir, fesarm::service::ServiceOptions::default()).await;
    let mut tcp = tokio::net::TcpStream::connect(server.http_addr)
        .await
        .unwrap();
    let request = b"GET /healthz HTTP/1.1\r\nhost: fesarm\r\nuser-agent: slow\r\n\r\n";
    let t0 = Instant::now();
    let mut answer = Vec::new();
    let mut sent = 0;
    let cut_after = loop {
        assert!(
            sent < request.len(),
            "the whole request went through: {answer:?}"
        );
        if tcp.write_all(&request[sent..sent + 1]).await.is_err() {
            break t0.elapsed();
        }
        sent += 1;
        let mut buf = [0u8; 1024];
        match tokio::time::timeout(Duration::from_secs(1), tcp.read(&mut buf)).await {
            Err(_) => continue,
            Ok(Ok(0)) | Ok(Err(_)) => break t0.elapsed(),
            // hyper may answer 408 before it closes.
            Ok(Ok(n)) => answer.extend_from_slice(&buf[..n]),
        }
    };
    let answer = String::from_utf8_lossy(&answer);
    eprintln!(
        "a byte-a-second client was cut off after {cut_after:?} ({sent} bytes sent; answer {answer:?})"
    );
    let timeout = fesarm::api::http::HEADER_READ_TIMEOUT;
    assert!(
        cut_after >= timeout - Duration::from_secs(1)
            && cut_after <= timeout + Duration::from_secs(3),
        "{cut_after:?}"
    );
    assert!(
        answer.is_empty() || answer.starts_with("HTTP/1.1 408"),
        "{answer}"
    );
    // A client that sends its request at once is served.
    let rest = Rest::new(&format!("http://{}", server.http_addr), "none");
    assert_eq!(rest.get("/healthz").await.0, 200);
    server.shutdown().await;
}

fn telemetry(session: &str, update_index: u64) -> LogRecord {
    LogRecord::Telemetry(TelemetryRow {
        session_id: session.into(),
        update_index,
        t_s: update_index as f64 / 30.0,
        wrist_m: [0.0; 3],
        wrist_error_m: 0.0,
        voluntary_share: 0.0,
        u: vec![0.0],
        latency_us: 0,
    })
}

/// A store in `dir` with one clinic and one patient, and a session of the patient per
/// name (`ses_{name}`).
async fn store_with_sessions(dir: &TempDir, names: &[String]) -> (Store, Vec<String>) {
    let store = Store::open(&dir.0.join("fesarm.db")).await.unwrap();
    let clinic = store.create_clinic("cli_flood", "Flood").await.unwrap();
    let now = now_rfc3339();
    let patient = PatientRow {
        id: "pat_flood".into(),
        clinic_id: clinic.id.clone(),
        name: "flood".into(),
        model: "default".into(),
        profile_json: None,
        safety_limits_json: "{}".into(),
        recruitment_json: "[]".into(),
        stim_groups_json: "[]".into(),
        emg_json: "{}".into(),
        created_at: now.clone(),
        updated_at: now,
        archived_at: None,
    };
    let audit = AuditEntry {
        clinic_id: Some(&clinic.id),
        key_id: None,
        action: "patient.create",
        target_id: Some(&patient.id),
        detail: json!({}),
    };
    store.insert_patient(&patient, &audit).await.unwrap();
    let mut sessions = Vec::new();
    for name in names {
        let s = store
            .insert_session(
                &format!("ses_{name}"),
                &clinic.id,
                &patient.id,
                SessionStatus::Ready,
                None,
                |_| "{}".into(),
            )
            .await
            .unwrap();
        sessions.push(s.id);
    }
    (store, sessions)
}

/// A session that floods the batch writer loses its own rows only: another session's
/// rows, queued between the flood's, are all written, and every dropped row is counted.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flood_of_one_sessions_records_drops_none_of_anothers() {
    let dir = TempDir::new("flood");
    let (store, sessions) = store_with_sessions(&dir, &["flood".into(), "quiet".into()]).await;
    let (flood, quiet) = (&sessions[0], &sessions[1]);
    // 200,000 rows of one session at once (three times the shared queue), with one row
    // of the other session after every 400.
    let (flood_rows, quiet_every) = (200_000u64, 400u64);
    for k in 0..flood_rows {
        store.log(telemetry(flood, k));
        if k % quiet_every == 0 {
            store.log(telemetry(quiet, k / quiet_every));
        }
    }
    store.flush().await;
    store.flush().await;
    let count = |s: &str| {
        let store = store.clone();
        let s = s.to_string();
        async move {
            store
                .telemetry(&s, 0.0, f64::MAX, 100_000)
                .await
                .unwrap()
                .len() as u64
        }
    };
    let (flood_written, quiet_written) = (count(flood).await, count(quiet).await);
    let dropped = store.dropped_records();
    eprintln!(
        "flood: {flood_written} of {flood_rows} written; quiet: {quiet_written} of {}; dropped {dropped}",
        flood_rows / quiet_every
    );
    assert_eq!(
        quiet_written,
        flood_rows / quiet_every,
        "none of the quiet session's rows is lost"
    );
    assert!(flood_written < flood_rows, "the flood exceeded its budget");
    assert_eq!(
        dropped,
        flood_rows - flood_written,
        "every dropped row is counted"
    );
    store.close().await;
}

/// Under overload the stimulation log is kept before telemetry: 200 sessions offer
/// 120,000 telemetry rows at once (more than the shared queue holds, and each session's
/// telemetry capped at a quarter of its budget), then 40 stimulation-log rows each. Every
/// stimulation row is written, telemetry rows are dropped, and every drop is counted by
/// kind.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_queue_drops_telemetry_before_the_stimulation_log() {
    let dir = TempDir::new("overload");
    let names: Vec<String> = (0..200).map(|k| format!("s{k:03}")).collect();
    let (store, sessions) = store_with_sessions(&dir, &names).await;
    let (telemetry_each, stimulation_each) = (600u64, 40u64);
    for k in 0..telemetry_each {
        for s in &sessions {
            store.log(telemetry(s, k));
        }
    }
    for k in 0..stimulation_each {
        for s in &sessions {
            store.log(LogRecord::Stimulation(StimulationRow {
                session_id: s.clone(),
                t_s: k as f64 / 30.0,
                reason: "control".into(),
                commands_json: "[]".into(),
            }));
        }
    }
    store.flush().await;
    store.flush().await;
    let (mut telemetry_written, mut stimulation_written) = (0u64, 0u64);
    for s in &sessions {
        telemetry_written += store
            .telemetry(s, 0.0, f64::MAX, 100_000)
            .await
            .unwrap()
            .len() as u64;
        stimulation_written += store
            .stimulation_log(s, 0.0, f64::MAX, 100_000)
            .await
            .unwrap()
            .len() as u64;
    }
    let n = sessions.len() as u64;
    let (dropped, dropped_stimulation) =
        (store.dropped_records(), store.dropped_stimulation_records());
    eprintln!(
        "telemetry {telemetry_written} of {} written, stimulation log {stimulation_written} of {}; dropped {dropped} (stimulation {dropped_stimulation})",
        n * telemetry_each,
        n * stimulation_each
    );
    assert_eq!(
        stimulation_written,
        n * stimulation_each,
        "no stimulation row is lost"
    );
    assert_eq!(dropped_stimulation, 0);
    assert!(
        telemetry_written < n * telemetry_each,
        "the telemetry overflowed"
    );
    assert_eq!(
        dropped,
        n * telemetry_each - telemetry_written,
        "every drop is counted"
    );
    store.close().await;
}

/// The audit trail: a limit change with its old and new values, the patient's creation
/// with the limits it started with, a key's creation and revocation and the revoked
/// key's failed authentication, read through `GET /v1/audit` (admin, own clinic,
/// paginated). A stream's open and close and a manual step: `treatment_chain`.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_limit_change_is_in_the_audit_log_with_old_and_new_values() {
    let dir = TempDir::new("audit");
    let db = dir.0.join("fesarm.db");
    let admin = create_key(&db, "Clinic A", "admin", None);
    let clinician = create_key(&db, "Clinic A", "clinician", None);
    let other = create_key(&db, "Clinic B", "admin", None);
    let server = start_in_process(&dir, fesarm::service::ServiceOptions::default()).await;
    let admin = Rest::new(&format!("http://{}", server.http_addr), &admin);
    let clinician = admin.with_key(&clinician);
    let other = admin.with_key(&other);

    let patient = clinician.ok("/v1/patients", json!({"name": "p"})).await;
    let pid = text(&patient, "id");
    let old_limits = patient["safety_limits"].clone();
    let mut lowered = old_limits.clone();
    lowered["max_current_ma"] = json!(old_limits["max_current_ma"].as_f64().unwrap() - 5.0);
    let (s, changed) = clinician
        .send(
            reqwest::Method::PATCH,
            &format!("/v1/patients/{pid}"),
            Some(&json!({"safety_limits": lowered})),
        )
        .await;
    assert_eq!(s, 200, "{changed}");
    let new_limits = changed["safety_limits"].clone();
    assert_ne!(old_limits, new_limits);
    // A failed authentication of a clinic's revoked key is the clinic's entry.
    let keys = admin.get("/v1/clinics").await.1;
    let clinic = text(&keys[0], "id");
    let made = admin
        .ok(
            &format!("/v1/clinics/{clinic}/keys"),
            json!({"role": "clinician"}),
        )
        .await;
    admin
        .ok(&format!("/v1/keys/{}/revoke", text(&made, "id")), json!({}))
        .await;
    assert_eq!(
        admin
            .with_key(&text(&made, "key"))
            .get("/v1/patients")
            .await
            .0,
        401
    );

    assert_eq!(
        clinician.get("/v1/audit").await.0,
        403,
        "an admin's reading"
    );
    let (s, log) = admin.get("/v1/audit?limit=1000").await;
    assert_eq!(s, 200, "{log}");
    let entries = log.as_array().unwrap();
    let find = |action: &str| {
        entries
            .iter()
            .find(|e| e["action"] == action)
            .unwrap_or_else(|| panic!("no `{action}` in {log}"))
    };
    let update = find("patient.update");
    assert_eq!(update["target_id"], pid.as_str());
    assert_eq!(
        update["detail"]["safety_limits"]["old"], old_limits,
        "{update}"
    );
    assert_eq!(
        update["detail"]["safety_limits"]["new"], new_limits,
        "{update}"
    );
    let create = find("patient.create");
    assert_eq!(
        create["detail"]["safety_limits"]["new"], old_limits,
        "{create}"
    );
    let failure = find("auth.failure");
    assert_eq!(failure["detail"]["reason"], "revoked key", "{failure}");
    for a in ["key.create", "key.revoke"] {
        find(a);
    }
    // Newest first, and paginated by the entry id.
    let ids: Vec<i64> = entries.iter().map(|e| e["id"].as_i64().unwrap()).collect();
    assert!(ids.windows(2).all(|w| w[0] > w[1]), "{ids:?}");
    let res = admin
        .http
        .get(format!("{}/v1/audit?limit=2", admin.base))
        .bearer_auth(&admin.key)
        .send()
        .await
        .unwrap();
    let link = res.headers()["link"].to_str().unwrap().to_string();
    let first: Value = res.json().await.unwrap();
    assert_eq!(first.as_array().unwrap().len(), 2);
    let next = link.split(['<', '>']).nth(1).unwrap().to_string();
    let (s, second) = admin.get(&next).await;
    assert_eq!(s, 200, "{second}");
    assert_eq!(second[0]["id"].as_i64().unwrap(), ids[2], "{link}");
    assert_refused(&admin.get("/v1/audit?after=abc").await, 400, "after");
    // Another clinic sees none of it.
    let (s, theirs) = other.get("/v1/audit").await;
    assert_eq!(s, 200);
    assert!(
        theirs
            .as_array()
            .unwrap()
            .iter()
            .all(|e| e["target_id"] != pid.as_str()),
        "{theirs}"
    );
    server.shutdown().await;
}
