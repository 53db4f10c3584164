//! Issue 21 acceptance, key lifecycle, on a real server on loopback (REST through reqwest,
//! gRPC through the generated client, the CLI through the real binary, a real SQLite
//! file): a revoked key, an expired key and a closed session's device key get 401 from
//! their next request on, over REST and gRPC, also after a burst of requests that shared
//! their key lookups; revocation is audited once.

use crate::service_common::*;
use fesarm::api::grpc::pb;
use serde_json::{Value, json};
use std::time::Duration;

/// A gRPC call that any authenticated key may make: a session that does not exist is
/// NOT_FOUND once the key is accepted, UNAUTHENTICATED when it is not.
async fn grpc_code(grpc_addr: &str, key: &str) -> tonic::Code {
    let mut client = grpc_client(grpc_addr, key).await;
    match client
        .get_session(pb::GetSessionRequest {
            session_id: "ses_none".into(),
        })
        .await
    {
        Ok(_) => tonic::Code::Ok,
        Err(e) => e.code(),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn revoked_expired_and_closed_session_keys_get_401_from_the_next_request() {
    let dir = TempDir::new("keys");
    let db = dir.0.join("fesarm.db");
    let admin_key = create_key(&db, "Clinic A", "admin", None);
    let admin_b_key = create_key(&db, "Clinic B", "admin", None);
    let operator_key = create_key(&db, "Platform", "operator", None);
    let server = start_in_process(&dir, fesarm::service::ServiceOptions::default()).await;
    let base = format!("http://{}", server.http_addr);
    let grpc = server.grpc_addr.to_string();
    let admin = Rest::new(&base, &admin_key);
    let admin_b = admin.with_key(&admin_b_key);
    let operator = admin.with_key(&operator_key);
    let clinic_a = text(&admin.get("/v1/clinics").await.1[0], "id");
    let keys_a = format!("/v1/clinics/{clinic_a}/keys");

    // A clinician key works over REST and gRPC.
    let made = admin.ok(&keys_a, json!({"role": "clinician"})).await;
    assert!(
        made["revoked_at"].is_null() && made["expires_at"].is_null(),
        "{made}"
    );
    let (key_id, key) = (text(&made, "id"), text(&made, "key"));
    let clinician = admin.with_key(&key);
    assert_eq!(clinician.get("/v1/patients").await.0, 200);
    assert_eq!(grpc_code(&grpc, &key).await, tonic::Code::NotFound);
    // A burst with the one key (a device opening its streams) shares the lookups in
    // flight: every request is answered, and nothing of them outlives the burst (the
    // revocation below holds from the next request on).
    let burst: Vec<_> = (0..64)
        .map(|_| {
            let c = clinician.clone();
            tokio::spawn(async move { c.get("/v1/patients").await.0 })
        })
        .collect();
    for request in burst {
        assert_eq!(request.await.unwrap(), 200);
    }

    // Another clinic's admin cannot revoke it (not found), and it still works.
    let revoke = format!("/v1/keys/{key_id}/revoke");
    let (s, v) = admin_b.post(&revoke, json!({})).await;
    assert_eq!(s, 404, "{v}");
    let (s, v) = clinician.post(&revoke, json!({})).await;
    assert_eq!(s, 403, "a clinician revokes no key: {v}");
    assert_eq!(clinician.get("/v1/patients").await.0, 200);

    // Its admin revokes it: the next request fails, on REST and on gRPC.
    let revoked = admin.ok(&revoke, json!({})).await;
    let revoked_at = text(&revoked, "revoked_at");
    assert!(
        revoked.get("key").is_none(),
        "the key itself is never shown again"
    );
    let (s, v) = clinician.get("/v1/patients").await;
    assert_eq!(s, 401, "{v}");
    assert_eq!(grpc_code(&grpc, &key).await, tonic::Code::Unauthenticated);
    // Revoking again changes nothing; the list shows the time; one audit entry.
    assert_eq!(
        text(&admin.ok(&revoke, json!({})).await, "revoked_at"),
        revoked_at
    );
    let listed = admin.get(&keys_a).await.1;
    let row = listed
        .as_array()
        .unwrap()
        .iter()
        .find(|k| k["id"] == key_id.as_str())
        .unwrap();
    assert_eq!(text(row, "revoked_at"), revoked_at);
    let (s, v) = admin.post("/v1/keys/key_none/revoke", json!({})).await;
    assert_eq!(s, 404, "{v}");

    // An expiring key: bad lifetimes name the field; a 1 s key works, then fails.
    for bad in [json!(0), json!(400_000_000u64), json!(-1), json!("1")] {
        let res = admin
            .post(&keys_a, json!({"role": "clinician", "expires_in_s": bad}))
            .await;
        assert_refused(&res, 400, "expires_in_s");
    }
    let short = admin
        .ok(&keys_a, json!({"role": "clinician", "expires_in_s": 1}))
        .await;
    assert!(short["expires_at"].is_string(), "{short}");
    let short_key = text(&short, "key");
    assert_eq!(admin.with_key(&short_key).get("/v1/patients").await.0, 200);
    tokio::time::sleep(Duration::from_millis(1300)).await;
    assert_eq!(admin.with_key(&short_key).get("/v1/patients").await.0, 401);
    assert_eq!(
        grpc_code(&grpc, &short_key).await,
        tonic::Code::Unauthenticated
    );

    // A device key stops working when its session closes, and a closed session gets no
    // new device key.
    let pid = text(&admin.ok("/v1/patients", json!({"name": "p"})).await, "id");
    let session = admin
        .ok(
            &format!("/v1/patients/{pid}/sessions"),
            json!({"identification": small_ident()}),
        )
        .await;
    let sid = text(&session, "id");
    let device_key = text(
        &admin
            .ok(&keys_a, json!({"role": "device", "session_id": sid}))
            .await,
        "key",
    );
    let device = admin.with_key(&device_key);
    assert_eq!(device.get(&format!("/v1/sessions/{sid}")).await.0, 200);
    admin
        .ok(&format!("/v1/sessions/{sid}/close"), json!({}))
        .await;
    let (s, v) = device.get(&format!("/v1/sessions/{sid}")).await;
    assert_eq!(s, 401, "{v}");
    assert_eq!(
        grpc_code(&grpc, &device_key).await,
        tonic::Code::Unauthenticated
    );
    let res = admin
        .post(&keys_a, json!({"role": "device", "session_id": sid}))
        .await;
    assert_refused(&res, 400, "session_id");

    // The operator revokes any clinic's key; `fesarm admin revoke-key` revokes a
    // bootstrap key while the server runs.
    let other = admin.ok(&keys_a, json!({"role": "clinician"})).await;
    operator
        .ok(
            &format!("/v1/keys/{}/revoke", text(&other, "id")),
            json!({}),
        )
        .await;
    assert_eq!(
        admin
            .with_key(&text(&other, "key"))
            .get("/v1/patients")
            .await
            .0,
        401
    );
    let clinic_b = text(&admin_b.get("/v1/clinics").await.1[0], "id");
    let b_keys = admin_b.get(&format!("/v1/clinics/{clinic_b}/keys")).await.1;
    let bootstrap_id = text(&b_keys[0], "id");
    let db_arg = db.to_str().unwrap();
    let out = run_bin(["admin", "revoke-key", "--db", db_arg, "--id", &bootstrap_id]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_eq!(admin_b.get("/v1/clinics").await.0, 401);
    let out = run_bin(["admin", "revoke-key", "--db", db_arg, "--id", "key_none"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("no such key"));

    // Each revocation is audited once, under the clinic of whoever revoked: the admin's
    // in clinic A, the operator's in the platform's clinic, the CLI's (no key) in B.
    let store = fesarm::store::Store::open(&db).await.unwrap();
    let revocations = |audit: &[fesarm::store::AuditRow]| -> Vec<(Option<String>, Option<String>)> {
        audit
            .iter()
            .filter(|a| a.action == "key.revoke")
            .map(|a| (a.target_id.clone(), a.key_id.clone()))
            .collect()
    };
    let audit = store.audit_log(&clinic_a, 100).await.unwrap();
    let admin_id = text(&admin.get(&keys_a).await.1[0], "id");
    assert_eq!(
        revocations(&audit),
        [(Some(key_id.clone()), Some(admin_id))]
    );
    let platform = store.clinic_by_name("Platform").await.unwrap().unwrap();
    let by_operator = revocations(&store.audit_log(&platform.id, 100).await.unwrap());
    assert_eq!(by_operator.len(), 1);
    assert_eq!(
        by_operator[0].0.as_deref(),
        Some(text(&other, "id").as_str())
    );
    let by_cli = revocations(&store.audit_log(&clinic_b, 100).await.unwrap());
    assert_eq!(by_cli, [(Some(bootstrap_id.clone()), None)]);
    let closes: Vec<_> = audit
        .iter()
        .filter(|a| a.action == "session.close")
        .collect();
    assert!(
        closes[0].detail_json.contains("\"device_keys_revoked\":1"),
        "{closes:?}"
    );
    store.close().await;
    server.shutdown().await;
}

/// Issue 21, no leaks: an internal error (here a store that refuses every new patient
/// with the text of a constraint) answers 500 with a correlation id and no SQL; a
/// made-up HTTP method is counted as `other`, so it cannot grow the metrics.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_internal_error_shows_a_correlation_id_and_no_sql() {
    let dir = TempDir::new("leak");
    let db = dir.0.join("fesarm.db");
    let admin_key = create_key(&db, "Clinic A", "admin", None);
    let server = start_in_process(&dir, fesarm::service::ServiceOptions::default()).await;
    let base = format!("http://{}", server.http_addr);
    let admin = Rest::new(&base, &admin_key);
    let options = sqlx::sqlite::SqliteConnectOptions::new().filename(&db);
    let pool = sqlx::SqlitePool::connect_with(options).await.unwrap();
    sqlx::query(
        "CREATE TRIGGER refuse_patients BEFORE INSERT ON patients BEGIN \
         SELECT RAISE(ABORT, 'UNIQUE constraint failed: patients.name'); END",
    )
    .execute(&pool)
    .await
    .unwrap();
    let (s, v) = admin.post("/v1/patients", json!({"name": "p"})).await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (500, Some("internal")),
        "{v}"
    );
    let body = v.to_string();
    assert!(body.contains("correlation id"), "{body}");
    for leak in ["UNIQUE", "constraint", "patients.name", "SQL"] {
        assert!(!body.contains(leak), "`{leak}` in {body}");
    }
    // Nothing half-done: the clinic still has no patient.
    assert_eq!(admin.get("/v1/patients").await.1, json!([]));
    pool.close().await;

    let odd = reqwest::Method::from_bytes(b"FROBNICATE").unwrap();
    let (s, _) = admin.send(odd, "/v1/patients", None).await;
    assert!(s == 405 || s == 404, "{s}");
    let metrics = reqwest::get(format!("{base}/metrics"))
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(!metrics.contains("FROBNICATE"), "the method is a label");
    assert!(metrics.contains("method=\"other\""), "{metrics}");
    server.shutdown().await;
}

/// A TCP relay to `target` that can freeze: from then on it forwards nothing either way
/// and closes nothing, as a device that lost power or radio (no FIN, no RST).
async fn freezable_relay(
    target: std::net::SocketAddr,
) -> (
    std::net::SocketAddr,
    std::sync::Arc<std::sync::atomic::AtomicBool>,
) {
    use std::sync::atomic::{AtomicBool, Ordering};
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let frozen = std::sync::Arc::new(AtomicBool::new(false));
    let flag = frozen.clone();
    tokio::spawn(async move {
        while let Ok((client, _)) = listener.accept().await {
            let server = tokio::net::TcpStream::connect(target).await.unwrap();
            let (cr, cw) = client.into_split();
            let (sr, sw) = server.into_split();
            for (mut from, mut to) in [(cr, sw), (sr, cw)] {
                let frozen = flag.clone();
                tokio::spawn(async move {
                    let mut buf = vec![0u8; 16 * 1024];
                    loop {
                        let n = match from.read(&mut buf).await {
                            Ok(0) | Err(_) => break,
                            Ok(n) => n,
                        };
                        if frozen.load(Ordering::SeqCst) {
                            // Hold both halves open for ever: nothing through, no close.
                            std::future::pending::<()>().await;
                            drop((from, to));
                            break;
                        }
                        if to.write_all(&buf[..n]).await.is_err() {
                            break;
                        }
                    }
                });
            }
        }
    });
    (addr, frozen)
}

/// A server with one identified session of clinic A and a device key for it.
struct DeviceSession {
    _dir: TempDir,
    server: fesarm::api::Running,
    /// Clinic A's admin.
    admin: Rest,
    sid: String,
    /// The device key as created (`id`, `key`).
    device: Value,
}

async fn device_session(tag: &str) -> DeviceSession {
    let dir = TempDir::new(tag);
    let admin_key = create_key(&dir.0.join("fesarm.db"), "Clinic A", "admin", None);
    let server = start_in_process(&dir, fesarm::service::ServiceOptions::default()).await;
    let admin = Rest::new(&format!("http://{}", server.http_addr), &admin_key);
    let clinic = text(&admin.get("/v1/clinics").await.1[0], "id");
    let pid = text(&admin.ok("/v1/patients", json!({"name": "p"})).await, "id");
    let sid = open_identified_session(&admin, &pid).await;
    let device = admin
        .ok(
            &format!("/v1/clinics/{clinic}/keys"),
            json!({"role": "device", "session_id": sid}),
        )
        .await;
    DeviceSession {
        _dir: dir,
        server,
        admin,
        sid,
        device,
    }
}

/// Issue 21, timeouts: a device that vanishes mid-stream without closing its connection
/// frees its session within the gRPC keepalive (2 s + 3 s), and a replacement streams.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_vanished_grpc_client_frees_its_session_for_a_new_stream() {
    let DeviceSession {
        _dir,
        server,
        sid,
        device,
        ..
    } = device_session("vanish").await;
    let key = text(&device, "key");
    let (relay, frozen) = freezable_relay(server.grpc_addr).await;
    let mut src = EmgSource::new(8, 3);

    // The first device streams through the relay, then vanishes.
    let EmgStream {
        tx,
        mut updates,
        client: _first,
    } = emg_stream(&relay.to_string(), &key, 16).await;
    for _ in 0..10 {
        tx.send(src.frame(&sid, 40, 0.05)).await.unwrap();
    }
    let u = updates.message().await.unwrap().unwrap();
    assert_eq!(u.reason, pb::UpdateReason::Control as i32, "{u:?}");
    frozen.store(true, std::sync::atomic::Ordering::SeqCst);
    let vanished = std::time::Instant::now();

    // A replacement connects directly: refused while the old stream holds the session,
    // then accepted once the keepalive has closed the dead connection.
    let mut refused = 0;
    let freed_after = loop {
        assert!(
            vanished.elapsed() < Duration::from_secs(20),
            "the session is still held after {:?}",
            vanished.elapsed()
        );
        let EmgStream {
            tx: tx2,
            updates: mut updates2,
            client: _second,
        } = emg_stream(&server.grpc_addr.to_string(), &key, 16).await;
        for _ in 0..2 {
            // A refused stream may be closed before its frames are all sent; its status
            // says why.
            if tx2.send(src.frame(&sid, 40, 0.05)).await.is_err() {
                break;
            }
        }
        match updates2.message().await {
            Ok(Some(u)) if u.reason == pb::UpdateReason::Control as i32 => {
                break vanished.elapsed();
            }
            Err(e) if e.code() == tonic::Code::Aborted => {
                refused += 1;
                tokio::time::sleep(Duration::from_millis(250)).await;
            }
            other => panic!("unexpected answer to the replacement: {other:?}"),
        }
    };
    eprintln!(
        "a vanished device's session freed after {freed_after:?} ({refused} refusals before)"
    );
    assert!(refused > 0, "the old stream held the session at first");
    assert!(freed_after <= Duration::from_secs(8), "{freed_after:?}");
    drop((tx, updates));
    server.shutdown().await;
}

/// A stream outlives the key check of its request: it re-checks its key, and a device
/// key revoked mid-stream ends the stream (UNAUTHENTICATED, stimulation stopped) within
/// about a second.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_key_revoked_mid_stream_ends_the_stream() {
    let DeviceSession {
        _dir,
        server,
        admin,
        sid,
        device,
    } = device_session("revoke-stream").await;
    let EmgStream {
        tx,
        mut updates,
        client: _client,
    } = emg_stream(&server.grpc_addr.to_string(), &text(&device, "key"), 16).await;
    let mut src = EmgSource::new(8, 5);
    let feed = {
        let sid = sid.clone();
        tokio::spawn(async move {
            // Real time: 40 samples (20 ms) every 20 ms, until the stream is gone.
            loop {
                if tx.send(src.frame(&sid, 40, 0.05)).await.is_err() {
                    return;
                }
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        })
    };
    let u = updates.message().await.unwrap().unwrap();
    assert_eq!(u.reason, pb::UpdateReason::Control as i32, "{u:?}");
    admin
        .ok(
            &format!("/v1/keys/{}/revoke", text(&device, "id")),
            json!({}),
        )
        .await;
    let revoked = std::time::Instant::now();
    let ended = loop {
        match tokio::time::timeout(Duration::from_secs(5), updates.message()).await {
            Err(_) => panic!(
                "the stream ran on {:?} after its key was revoked",
                revoked.elapsed()
            ),
            Ok(Ok(Some(_))) => continue,
            Ok(Ok(None)) => panic!("the stream ended without a status"),
            Ok(Err(e)) => break e,
        }
    };
    eprintln!(
        "a revoked key's stream ended {:?} after the revocation: {ended:?}",
        revoked.elapsed()
    );
    assert_eq!(ended.code(), tonic::Code::Unauthenticated, "{ended:?}");
    assert!(
        revoked.elapsed() < Duration::from_secs(3),
        "{:?}",
        revoked.elapsed()
    );
    feed.abort();
    // The session's stimulation was stopped (the stimulation log's last entry), and the
    // close is audited with how it ended.
    let log = admin
        .get(&format!("/v1/sessions/{sid}/stimulation-log"))
        .await
        .1;
    let last = log.as_array().unwrap().last().cloned().unwrap_or_default();
    assert_eq!(last["reason"], "disconnect", "{last}");
    let mut closed = None;
    for _ in 0..100 {
        let log = admin.get("/v1/audit?limit=100").await.1;
        closed = log
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["action"] == "stream.close" && e["target_id"] == sid.as_str())
            .cloned();
        if closed.is_some() {
            break;
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let closed = closed.expect("the stream's close is audited");
    assert_eq!(closed["detail"]["ended_by"], "disconnect", "{closed}");
    server.shutdown().await;
}
