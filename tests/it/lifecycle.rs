//! Issue 20 acceptance, in one server process per test: tenancy (a clinic's admin manages
//! its own clinic, an operator the platform), an honest lifecycle (a session without a
//! model is `needs_model` and refuses a stream at open), pagination that returns every
//! row once, archived patients readable and read-only, 415 for a body not declared JSON,
//! and gRPC reflection in both versions. The enum-versus-CHECK comparison is in
//! `store_states`.

use crate::service_common::*;
use serde_json::{Value, json};

async fn start(dir: &TempDir) -> fesarm::api::Running {
    start_in_process(dir, fesarm::service::ServiceOptions::default()).await
}

fn id(v: &Value) -> String {
    v["id"].as_str().unwrap().to_string()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_clinic_admin_manages_its_own_clinic_and_an_operator_the_platform() {
    let dir = TempDir::new("tenancy");
    let db = dir.0.join("fesarm.db");
    let operator_key = create_key(&db, "Platform", "operator", None);
    let admin_a_key = create_key(&db, "Clinic A", "admin", None);
    let server = start(&dir).await;
    let base = format!("http://{}", server.http_addr);
    let operator = Rest::new(&base, &operator_key);
    let admin_a = operator.with_key(&admin_a_key);

    // The operator makes clinic B and its first admin; only the CLI mints operators.
    let clinic_b = id(&operator
        .ok("/v1/clinics", json!({"name": "Clinic B"}))
        .await);
    let admin_b = operator
        .ok(
            &format!("/v1/clinics/{clinic_b}/keys"),
            json!({"role": "admin"}),
        )
        .await;
    let admin_b = operator.with_key(admin_b["key"].as_str().unwrap());
    for who in [&operator, &admin_b] {
        let (s, v) = who
            .post(
                &format!("/v1/clinics/{clinic_b}/keys"),
                json!({"role": "operator"}),
            )
            .await;
        assert_eq!(
            (s, v["error"]["field"].as_str()),
            (400, Some("role")),
            "{v}"
        );
    }
    let all = operator.get("/v1/clinics").await.1;
    assert_eq!(all.as_array().unwrap().len(), 3, "{all}");

    // Clinic A's admin: its own clinic only. Another clinic is not found, as for every
    // other resource, and making clinics needs the operator.
    let own = admin_a.get("/v1/clinics").await.1;
    let clinic_a = own[0]["id"].as_str().unwrap().to_string();
    assert_eq!(own.as_array().unwrap().len(), 1, "{own}");
    assert_eq!(own[0]["name"], "Clinic A");
    let (s, v) = admin_a.post("/v1/clinics", json!({"name": "C"})).await;
    assert_eq!(s, 403, "{v}");
    let keys_b_before = admin_b.get(&format!("/v1/clinics/{clinic_b}/keys")).await.1;
    let (s, v) = admin_a
        .post(
            &format!("/v1/clinics/{clinic_b}/keys"),
            json!({"role": "clinician"}),
        )
        .await;
    assert_eq!(
        (s, v["error"]["code"].as_str()),
        (404, Some("not_found")),
        "{v}"
    );
    let (s, _) = admin_a.get(&format!("/v1/clinics/{clinic_b}/keys")).await;
    assert_eq!(s, 404);
    assert_eq!(
        admin_b.get(&format!("/v1/clinics/{clinic_b}/keys")).await.1,
        keys_b_before,
        "the refused request made no key"
    );
    let clinician_a = admin_a
        .ok(
            &format!("/v1/clinics/{clinic_a}/keys"),
            json!({"role": "clinician"}),
        )
        .await;
    assert_eq!(clinician_a["clinic_id"], clinic_a.as_str());

    // Clinic B's patient is not found for clinic A's admin; the operator reads no
    // patients at all.
    let patient_b = id(&admin_b.ok("/v1/patients", json!({"name": "b1"})).await);
    for path in [
        format!("/v1/patients/{patient_b}"),
        format!("/v1/patients/{patient_b}/sessions"),
        format!("/v1/patients/{patient_b}/model-versions"),
    ] {
        let (s, v) = admin_a.get(&path).await;
        assert_eq!(s, 404, "{path}: {v}");
    }
    let (s, _) = admin_a
        .send(
            reqwest::Method::PATCH,
            &format!("/v1/patients/{patient_b}"),
            Some(&json!({"name": "taken"})),
        )
        .await;
    assert_eq!(s, 404);
    let (s, _) = operator.get("/v1/patients").await;
    assert_eq!(s, 403, "an operator reads no clinic's patients");
    server.shutdown().await;
}

/// Follow `Link: rel="next"` from `path`; every row's id, page by page.
async fn every_page(rest: &Rest, path: &str) -> Vec<Vec<String>> {
    let mut pages = Vec::new();
    let mut next = Some(path.to_string());
    while let Some(p) = next.take() {
        let res = rest
            .http
            .get(format!("{}{p}", rest.base))
            .bearer_auth(&rest.key)
            .send()
            .await
            .unwrap();
        assert_eq!(res.status(), 200, "{p}");
        next = res
            .headers()
            .get("link")
            .map(|v| v.to_str().unwrap().to_string())
            .map(|l| {
                assert!(l.ends_with(r#">; rel="next""#), "{l}");
                l[1..l.find('>').unwrap()].to_string()
            });
        let rows: Vec<Value> = res.json().await.unwrap();
        pages.push(rows.iter().map(id).collect());
        assert!(pages.len() < 100, "the pages do not end");
    }
    pages
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn pages_return_every_row_once_and_an_archived_patient_stays_readable() {
    let dir = TempDir::new("pages");
    let db = dir.0.join("fesarm.db");
    let key = create_key(&db, "Clinic", "clinician", None);
    let server = start(&dir).await;
    let rest = Rest::new(&format!("http://{}", server.http_addr), &key);

    let mut made = Vec::new();
    for k in 0..7 {
        made.push(id(&rest
            .ok("/v1/patients", json!({"name": format!("p{k}")}))
            .await));
    }
    let pages = every_page(&rest, "/v1/patients?limit=3").await;
    assert_eq!(
        pages.iter().map(Vec::len).collect::<Vec<_>>(),
        vec![3, 3, 1],
        "{pages:?}"
    );
    // One page holds them all in the list's order (creation time, then id).
    let whole = every_page(&rest, "/v1/patients").await;
    assert_eq!(whole.len(), 1);
    assert_eq!(
        pages.concat(),
        whole[0],
        "every row once, in the list's order"
    );
    let mut sorted = whole[0].clone();
    sorted.sort();
    let mut expected = made.clone();
    expected.sort();
    assert_eq!(sorted, expected);
    for (path, field) in [
        ("/v1/patients?limit=0", "limit"),
        ("/v1/patients?limit=1001", "limit"),
        ("/v1/patients?after=pat_nosuch", "after"),
        ("/v1/patients?page=2", "page"),
    ] {
        let (s, v) = rest.get(path).await;
        assert_eq!(s, 400, "{path}: {v}");
        assert!(
            v["error"]["message"].as_str().unwrap().contains(field),
            "{path}: {v}"
        );
    }

    // A session whose first identification is cancelled has no model: `needs_model`
    // with the reason, and a stream is refused at open, naming it.
    let pid = made[0].clone();
    let session = rest
        .ok(
            &format!("/v1/patients/{pid}/sessions"),
            json!({"identification": {"targets": 512}}),
        )
        .await;
    let sid = id(&session);
    let job = session["identification_job_id"]
        .as_str()
        .unwrap()
        .to_string();
    rest.ok(&format!("/v1/identifications/{job}/cancel"), json!({}))
        .await;
    let s = rest.get(&format!("/v1/sessions/{sid}")).await.1;
    assert_eq!(s["status"], "needs_model", "{s}");
    assert!(s["model_version_id"].is_null(), "{s}");
    assert!(
        s["fault"].as_str().unwrap().contains("cancelled"),
        "the reason is kept: {s}"
    );
    let mut client = grpc_client(&server.grpc_addr.to_string(), &key).await;
    let frame = EmgSource::new(8, 1).frame(&sid, 66, 0.05);
    let opened = client.stream_emg(tokio_stream::iter(vec![frame])).await;
    let refused = match opened {
        Err(status) => status,
        Ok(res) => {
            let mut inbound = res.into_inner();
            match inbound.message().await {
                Err(status) => status,
                Ok(m) => panic!("a stream to a needs_model session was served: {m:?}"),
            }
        }
    };
    assert_eq!(
        refused.code(),
        tonic::Code::FailedPrecondition,
        "{refused:?}"
    );
    assert!(refused.message().contains("needs_model"), "{refused:?}");
    let log = rest
        .get(&format!("/v1/sessions/{sid}/stimulation-log"))
        .await
        .1;
    assert!(
        log.as_array()
            .is_none_or(|l| l.iter().all(|r| r["reason"] != "control")),
        "nothing stimulated: {log}"
    );

    // A second session (its identification cancelled too), to page the sessions.
    rest.ok(&format!("/v1/sessions/{sid}/close"), json!({}))
        .await;
    let second = rest
        .ok(
            &format!("/v1/patients/{pid}/sessions"),
            json!({"identification": {"targets": 512}}),
        )
        .await;
    let second_job = second["identification_job_id"].as_str().unwrap();
    rest.ok(
        &format!("/v1/identifications/{second_job}/cancel"),
        json!({}),
    )
    .await;
    rest.ok(&format!("/v1/sessions/{}/close", id(&second)), json!({}))
        .await;
    let sessions = every_page(&rest, &format!("/v1/patients/{pid}/sessions?limit=1")).await;
    assert_eq!(sessions, vec![vec![sid.clone()], vec![id(&second)]]);

    // Archived: read-only, and still readable with their history.
    let (s, _) = rest
        .send(
            reqwest::Method::DELETE,
            &format!("/v1/patients/{pid}"),
            None,
        )
        .await;
    assert_eq!(s, 204);
    let p = rest.get(&format!("/v1/patients/{pid}")).await;
    assert_eq!(p.0, 200, "{}", p.1);
    assert!(p.1["archived_at"].is_string(), "{}", p.1);
    let history = rest.get(&format!("/v1/patients/{pid}/sessions")).await;
    assert_eq!(history.0, 200);
    assert_eq!(history.1.as_array().unwrap().len(), 2, "{}", history.1);
    assert_eq!(
        rest.get(&format!("/v1/patients/{pid}/model-versions"))
            .await,
        (200, json!([]))
    );
    assert_eq!(rest.get(&format!("/v1/sessions/{sid}")).await.0, 200);
    let (s, v) = rest
        .send(
            reqwest::Method::PATCH,
            &format!("/v1/patients/{pid}"),
            Some(&json!({"name": "renamed"})),
        )
        .await;
    assert_eq!(s, 409, "{v}");
    let (s, v) = rest
        .post(
            &format!("/v1/patients/{pid}/sessions"),
            json!({"identify": true}),
        )
        .await;
    assert_eq!(s, 409, "{v}");
    assert_eq!(
        rest.get(&format!("/v1/patients/{pid}")).await.1,
        p.1,
        "unchanged"
    );
    let listed = every_page(&rest, "/v1/patients").await.concat();
    assert!(
        !listed.contains(&pid),
        "archived patients are listed only on request"
    );
    let listed = every_page(&rest, "/v1/patients?include_archived=true")
        .await
        .concat();
    assert_eq!(listed, whole[0]);
    server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_not_declared_json_is_415_and_reflection_answers_both_versions() {
    let dir = TempDir::new("media");
    let db = dir.0.join("fesarm.db");
    let key = create_key(&db, "Clinic", "clinician", None);
    let server = start(&dir).await;
    let rest = Rest::new(&format!("http://{}", server.http_addr), &key);
    for content_type in [
        Some("text/plain"),
        Some("application/x-www-form-urlencoded"),
        None,
    ] {
        let mut req = rest
            .http
            .post(format!("{}/v1/patients", rest.base))
            .bearer_auth(&rest.key)
            .body(r#"{"name": "x"}"#);
        if let Some(t) = content_type {
            req = req.header("content-type", t);
        }
        let res = req.send().await.unwrap();
        assert_eq!(res.status(), 415, "{content_type:?}");
        let v: Value = res.json().await.unwrap();
        assert_eq!(v["error"]["code"], "unsupported_media_type", "{v}");
    }
    let res = rest
        .http
        .post(format!("{}/v1/patients", rest.base))
        .bearer_auth(&rest.key)
        .header("content-type", "application/json; charset=utf-8")
        .body(r#"{"name": "x"}"#)
        .send()
        .await
        .unwrap();
    assert_eq!(res.status(), 200, "JSON with a charset is JSON");
    assert_eq!(
        rest.get("/v1/patients").await.1.as_array().unwrap().len(),
        1
    );

    let channel = tonic::transport::Endpoint::from_shared(format!("http://{}", server.grpc_addr))
        .unwrap()
        .connect()
        .await
        .unwrap();
    // The same request in both protocol versions: the service list names ours.
    macro_rules! listed_services {
        ($version:ident) => {{
            use tonic_reflection::pb::$version::{
                ServerReflectionRequest, server_reflection_client::ServerReflectionClient,
                server_reflection_request::MessageRequest,
                server_reflection_response::MessageResponse,
            };
            let req = ServerReflectionRequest {
                host: String::new(),
                message_request: Some(MessageRequest::ListServices(String::new())),
            };
            let mut rx = ServerReflectionClient::new(channel.clone())
                .server_reflection_info(tokio_stream::iter(vec![req]))
                .await
                .unwrap()
                .into_inner();
            let res = rx.message().await.unwrap().unwrap();
            let Some(MessageResponse::ListServicesResponse(l)) = res.message_response else {
                panic!("{res:?}");
            };
            l.service.into_iter().map(|s| s.name).collect::<Vec<_>>()
        }};
    }
    for names in [listed_services!(v1alpha), listed_services!(v1)] {
        assert!(names.iter().any(|n| n == "fesarm.v1.FesArm"), "{names:?}");
    }
    server.shutdown().await;
}
