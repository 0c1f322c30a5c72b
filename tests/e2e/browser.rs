//! What a web page meets: CORS, request ids and the one error body, links that work without
//! a header, live progress as Server-Sent Events, the webhook delivery log, and the OpenAPI
//! document as a validator reads it (idempotency keys are in `jobs`).

use std::time::{Duration, Instant};

use reqwest::StatusCode;
use serde_json::Value;

use crate::common::{Receiver, Service, make_blank_video};
use crate::webdriver::Browser;

const PAGE: &str = "http://tools.test:3000";

fn header<'a>(response: &'a reqwest::Response, name: &str) -> &'a str {
    response
        .headers()
        .get(name)
        .unwrap_or_else(|| panic!("no {name} header: {:?}", response.headers()))
        .to_str()
        .unwrap()
}

#[tokio::test]
async fn a_page_on_a_listed_origin_can_call_the_api_and_every_answer_names_its_request() {
    let service = Service::start("server", &[("AUTORECON_CORS_ORIGINS", PAGE)]);
    let client = &service.client;

    let preflight = client
        .request(reqwest::Method::OPTIONS, service.url("/v1/jobs"))
        .header("origin", PAGE)
        .header("access-control-request-method", "POST")
        .header(
            "access-control-request-headers",
            "authorization,idempotency-key,content-type",
        )
        .send()
        .await
        .unwrap();
    assert!(preflight.status().is_success(), "{}", preflight.status());
    assert_eq!(header(&preflight, "access-control-allow-origin"), PAGE);
    let allowed = header(&preflight, "access-control-allow-headers").to_lowercase();
    for name in ["authorization", "idempotency-key", "content-type"] {
        assert!(allowed.contains(name), "{name} not in {allowed}");
    }
    assert!(header(&preflight, "access-control-allow-methods").contains("POST"));
    assert_eq!(header(&preflight, "access-control-max-age"), "3600");

    let listing = client
        .get(service.url("/v1/jobs"))
        .bearer_auth(&service.key)
        .header("origin", PAGE)
        .send()
        .await
        .unwrap();
    assert_eq!(listing.status(), StatusCode::OK);
    assert_eq!(header(&listing, "access-control-allow-origin"), PAGE);
    let exposed = header(&listing, "access-control-expose-headers").to_lowercase();
    for name in [
        "location",
        "idempotent-replayed",
        "retry-after",
        "x-request-id",
        "ratelimit-remaining",
    ] {
        assert!(exposed.contains(name), "{name} not in {exposed}");
    }
    assert_eq!(header(&listing, "ratelimit-limit"), "100");
    let remaining: u32 = header(&listing, "ratelimit-remaining").parse().unwrap();
    assert!(remaining < 100, "{remaining}");
    let generated = header(&listing, "x-request-id");
    assert!(uuid::Uuid::parse_str(generated).is_ok(), "{generated}");

    let elsewhere = client
        .get(service.url("/v1/jobs"))
        .bearer_auth(&service.key)
        .header("origin", "http://elsewhere.test")
        .send()
        .await
        .unwrap();
    assert!(
        !elsewhere
            .headers()
            .contains_key("access-control-allow-origin")
    );

    // Every refusal, axum's own included, is the one error body with the request's id.
    let refusals = [
        (reqwest::Method::GET, "/v1/nowhere", StatusCode::NOT_FOUND),
        (
            reqwest::Method::DELETE,
            "/v1/jobs",
            StatusCode::METHOD_NOT_ALLOWED,
        ),
        (
            reqwest::Method::GET,
            "/v1/jobs?limit=many",
            StatusCode::BAD_REQUEST,
        ),
        (
            reqwest::Method::GET,
            "/v1/jobs/not-a-job",
            StatusCode::NOT_FOUND,
        ),
    ];
    for (i, (method, path, status)) in refusals.into_iter().enumerate() {
        let id = format!("page-trace-{i}");
        let response = client
            .request(method.clone(), service.url(path))
            .bearer_auth(&service.key)
            .header("x-request-id", &id)
            .send()
            .await
            .unwrap();
        assert_eq!(response.status(), status, "{method} {path}");
        assert_eq!(header(&response, "x-request-id"), id);
        let body: Value = response.json().await.unwrap();
        assert_eq!(body["error"]["request_id"], id, "{method} {path}: {body}");
        assert!(body["error"]["code"].is_string() && body["error"]["message"].is_string());
    }
    let unusable = client
        .get(service.url("/healthz"))
        .header("x-request-id", "x".repeat(500))
        .send()
        .await
        .unwrap();
    assert!(uuid::Uuid::parse_str(header(&unusable, "x-request-id")).is_ok());

    // One access line per request, in the request's span.
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        let log = service.process.log_text();
        let line = log
            .lines()
            .find(|line| line.contains("page-trace-1") && line.contains("status=405"));
        if line.is_some() {
            break;
        }
        assert!(Instant::now() < deadline, "no access line:\n{log}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The events of a job's stream, as (event, id, data), until the server closes it.
pub(crate) async fn read_events(mut response: reqwest::Response) -> Vec<(String, String, Value)> {
    assert_eq!(response.status(), StatusCode::OK);
    assert!(header(&response, "content-type").starts_with("text/event-stream"));
    let mut text = String::new();
    let deadline = Instant::now() + Duration::from_secs(600);
    while let Some(chunk) = tokio::time::timeout_at(deadline.into(), response.chunk())
        .await
        .expect("the stream ends with the job")
        .unwrap()
    {
        text.push_str(&String::from_utf8_lossy(&chunk));
    }
    text.split("\n\n")
        .filter_map(|block| {
            let field = |name: &str| {
                block
                    .lines()
                    .find_map(|line| line.strip_prefix(&format!("{name}:")))
                    .map(|value| value.trim().to_string())
            };
            let event = field("event")?;
            let id = field("id").unwrap_or_default();
            let data = serde_json::from_str(&field("data")?).unwrap();
            Some((event, id, data))
        })
        .collect()
}

#[tokio::test]
async fn a_job_s_progress_streams_live_its_links_work_without_a_header_and_its_deliveries_are_logged()
 {
    let receiver = Receiver::start(&[500, 204]).await;
    let service = Service::start(
        "serve",
        &[
            ("AUTORECON_WEBHOOK_ALLOW", "127.0.0.1"),
            ("AUTORECON_LINK_SECONDS", "4"),
        ],
    );
    let clip = make_blank_video(service.data());
    let id = service
        .submit(
            &clip,
            &format!(
                r#"{{"webhook_url":"{}","webhook_events":["job.stage_completed"]}}"#,
                receiver.url
            ),
        )
        .await;

    let events = service
        .client
        .get(service.url(&format!("/v1/jobs/{id}/events")))
        .bearer_auth(&service.key)
        .send()
        .await
        .unwrap();
    let events = read_events(events).await;
    let (last, last_id, job) = events.last().expect("events").clone();
    assert_eq!(last, "end", "{events:?}");
    assert_eq!(job["state"], "failed", "{job}");
    assert!(
        events[..events.len() - 1]
            .iter()
            .all(|(e, ..)| e == "job" || e == "transition"),
        "{events:?}"
    );
    let ids: Vec<i64> = events
        .iter()
        .map(|(_, id, _)| id.parse().unwrap())
        .collect();
    assert!(
        ids.windows(2).all(|w| w[0] <= w[1]),
        "in time order: {ids:?}"
    );
    let states: Vec<&str> = events
        .iter()
        .map(|(_, _, job)| job["state"].as_str().unwrap())
        .collect();
    assert!(
        events.len() >= 2 && states.contains(&"running"),
        "the stream saw the job run: {states:?}"
    );
    let resume = |last_event_id: String| {
        let request = service
            .client
            .get(service.url(&format!("/v1/jobs/{id}/events")))
            .bearer_auth(&service.key)
            .header("last-event-id", last_event_id);
        async move { read_events(request.send().await.unwrap()).await }
    };
    let resumed = resume(last_id.clone()).await;
    assert_eq!(resumed.len(), 1, "only the end again: {resumed:?}");
    assert_eq!(resumed[0].0, "end");

    // The job's history: all of it from 0, and a reconnect after any event loses no step.
    let steps = |events: &[(String, String, Value)], after: i64| -> Vec<(i64, Value)> {
        events
            .iter()
            .filter(|(e, id, _)| e == "transition" && id.parse::<i64>().unwrap() > after)
            .map(|(_, id, step)| (id.parse().unwrap(), step.clone()))
            .collect()
    };
    let replayed = resume("0".into()).await;
    let history = steps(&replayed, 0);
    let messages: Vec<&str> = history
        .iter()
        .map(|(_, step)| step["message"].as_str().unwrap())
        .collect();
    println!(
        "history {messages:?}; the live stream had {} of its steps",
        steps(&events, 0).len()
    );
    assert_eq!(history[0].1["state"], "queued", "{messages:?}");
    assert!(
        messages.iter().any(|m| m.starts_with("claimed by")) && messages.contains(&"stage started"),
        "{messages:?}"
    );
    assert_eq!(history.last().unwrap().1["state"], "failed", "{messages:?}");
    assert_eq!(replayed.last().unwrap().0, "end");
    let live = steps(&events, 0);
    assert_eq!(
        live,
        history[history.len() - live.len()..],
        "the live stream lost no step"
    );
    for (_, after, _) in &events {
        let after: i64 = after.parse().unwrap();
        let again = resume(after.to_string()).await;
        assert_eq!(steps(&again, 0), steps(&replayed, after), "after {after}");
        assert_eq!(again.last().unwrap().0, "end");
    }

    // Links a browser can follow without a header.
    let job = service.get_json(&format!("/v1/jobs/{id}")).await;
    let log = job["artifacts"]
        .as_array()
        .unwrap()
        .iter()
        .find(|a| a["name"].as_str().unwrap().starts_with("logs/"))
        .unwrap_or_else(|| panic!("a failed job keeps its logs: {job}"))
        .clone();
    let url = log["url"].as_str().unwrap();
    assert!(
        url.contains("expires=") && url.contains("signature="),
        "{url}"
    );
    let plain = reqwest::Client::new();
    let fetched = plain.get(service.url(url)).send().await.unwrap();
    assert_eq!(fetched.status(), StatusCode::OK);
    let etag = header(&fetched, "etag").to_string();
    assert!(header(&fetched, "cache-control").contains("immutable"));
    assert!(header(&fetched, "content-disposition").starts_with("attachment; filename="));
    assert_eq!(
        fetched.bytes().await.unwrap().len() as u64,
        log["size"].as_u64().unwrap()
    );
    let again = plain
        .get(service.url(url))
        .header("if-none-match", &etag)
        .send()
        .await
        .unwrap();
    assert_eq!(again.status(), StatusCode::NOT_MODIFIED);
    assert_eq!(header(&again, "etag"), etag);

    let (path, query) = url.split_once('?').unwrap();
    let signature = query.split("signature=").nth(1).unwrap();
    let flipped = format!(
        "{path}?{}{}",
        &query[..query.len() - 1],
        if signature.ends_with('A') { 'B' } else { 'A' }
    );
    let other_name = format!("/v1/jobs/{id}/artifacts/logs/other.log?{query}");
    let other_job = format!(
        "/v1/jobs/{}/artifacts/{}?{query}",
        uuid::Uuid::now_v7(),
        log["name"].as_str().unwrap()
    );
    let expires_only = format!("{path}?{}", query.split('&').next().unwrap());
    for tampered in [&flipped, &other_name, &other_job, &expires_only] {
        let response = plain.get(service.url(tampered)).send().await.unwrap();
        assert_eq!(response.status(), StatusCode::FORBIDDEN, "{tampered}");
        let body: Value = response.json().await.unwrap();
        assert_eq!(body["error"]["code"], "link_invalid", "{tampered}: {body}");
    }
    assert_eq!(
        plain.get(service.url(path)).send().await.unwrap().status(),
        StatusCode::UNAUTHORIZED,
        "without a signature the key is needed"
    );

    // The delivery log: a stage's event and the end, the first attempt failed and its retry
    // went through.
    let deadline = Instant::now() + Duration::from_secs(30);
    let deliveries = loop {
        let deliveries = service.get_json(&format!("/v1/jobs/{id}/deliveries")).await;
        let all = deliveries["deliveries"].as_array().unwrap();
        if all.len() >= 2 && all.iter().all(|d| d["state"] == "delivered") {
            break deliveries;
        }
        assert!(Instant::now() < deadline, "deliveries: {deliveries}");
        tokio::time::sleep(Duration::from_millis(200)).await;
    };
    let all = deliveries["deliveries"].as_array().unwrap();
    assert_eq!(all.last().unwrap()["type"], "job.failed", "{deliveries}");
    assert!(
        all[..all.len() - 1]
            .iter()
            .all(|d| d["type"] == "job.stage_completed")
    );
    let statuses: Vec<Vec<u64>> = all
        .iter()
        .map(|d| {
            d["attempts"]
                .as_array()
                .unwrap()
                .iter()
                .map(|a| a["status_code"].as_u64().unwrap())
                .collect()
        })
        .collect();
    assert_eq!(
        statuses.iter().filter(|s| **s == [500, 204]).count(),
        1,
        "{statuses:?}"
    );
    assert_eq!(
        statuses.iter().filter(|s| **s == [204]).count(),
        all.len() - 1
    );
    for attempt in all.iter().flat_map(|d| d["attempts"].as_array().unwrap()) {
        assert!(attempt["duration_ms"].is_u64() && attempt["at"].is_string());
    }
    let hooks = receiver.all();
    let bodies: Vec<Value> = hooks
        .iter()
        .map(|h| serde_json::from_slice(&h.body).unwrap())
        .collect();
    assert!(
        bodies
            .iter()
            .any(|b| b["type"] == "job.stage_completed" && b["stage"] == "ingest"),
        "no event for the ingest stage"
    );
    let ended = bodies.iter().find(|b| b["type"] == "job.failed").unwrap();
    let hooked_url = ended["data"]["artifacts"][0]["url"].as_str().unwrap();
    assert!(hooked_url.contains("signature="), "{hooked_url}");
    let delivery = all.last().unwrap();
    let sent = hooks.len();
    let delivery_id = delivery["id"].as_str().unwrap();
    let redelivered = service
        .post(&format!("/v1/jobs/{id}/deliveries/{delivery_id}/redeliver"))
        .await;
    assert_eq!(redelivered.status(), StatusCode::ACCEPTED);
    let hooks = receiver.wait_for(sent + 1, Duration::from_secs(30)).await;
    assert_eq!(hooks[sent].headers["webhook-id"], delivery_id);
    let unknown = service
        .post(&format!("/v1/jobs/{id}/deliveries/msg_unknown/redeliver"))
        .await;
    assert_eq!(unknown.status(), StatusCode::NOT_FOUND);

    // And the link runs out.
    let expires: u64 = query
        .split('&')
        .find_map(|pair| pair.strip_prefix("expires="))
        .unwrap()
        .parse()
        .unwrap();
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs();
    tokio::time::sleep(Duration::from_secs(expires.saturating_sub(now) + 2)).await;
    let expired = plain.get(service.url(url)).send().await.unwrap();
    assert_eq!(expired.status(), StatusCode::FORBIDDEN);
    let body: Value = expired.json().await.unwrap();
    assert_eq!(body["error"]["code"], "link_expired", "{body}");
}

#[test]
fn the_openapi_document_passes_a_real_validator() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("openapi.json");
    std::fs::write(&path, crate::common::autorecon_ok(&["openapi"])).unwrap();
    let output = std::process::Command::new("python3")
        .args(["-m", "openapi_spec_validator"])
        .arg(&path)
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "openapi-spec-validator (run scripts/setup.sh if it is missing):\n{}{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    let doc: Value = serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    assert_eq!(doc["openapi"], "3.1.0");
    for event in [
        "job.succeeded",
        "job.failed",
        "job.canceled",
        "job.stage_completed",
    ] {
        assert!(doc["webhooks"][event]["post"].is_object(), "{event}");
    }
    let responses = &doc["paths"]["/v1/jobs/{id}"]["get"]["responses"];
    for status in ["200", "401", "404", "429", "500"] {
        assert!(
            responses[status]["headers"]["X-Request-Id"].is_object(),
            "{status}: {responses}"
        );
    }
}

#[tokio::test]
async fn a_page_on_another_origin_in_chromium_reaches_the_api_only_when_listed() {
    // A tool's page, served on its own port; the server lists it as `localhost` only, so the
    // same page reached as `127.0.0.1` is another origin.
    let pages = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let port = pages.local_addr().unwrap().port();
    let page = axum::Router::new().route(
        "/",
        axum::routing::get(|| async {
            axum::response::Html("<!doctype html><title>a tool</title>")
        }),
    );
    tokio::spawn(async move { axum::serve(pages, page).await });
    let allowed = format!("http://localhost:{port}");
    let service = Service::start("server", &[("AUTORECON_CORS_ORIGINS", &allowed)]);

    let browser = Browser::start().await;
    let mut seen = serde_json::Map::new();
    for (name, origin) in [
        ("allowed", allowed.clone()),
        ("other", format!("http://127.0.0.1:{port}")),
    ] {
        browser.client.goto(&format!("{origin}/")).await.unwrap();
        let result = browser
            .client
            .execute_async(
                "const [base, key, done] = arguments;
                 fetch(`${base}/v1/jobs`, { headers: { Authorization: `Bearer ${key}` } })
                   .then(async (r) => done({ origin: location.origin, status: r.status,
                     jobs: Array.isArray((await r.json()).jobs), request_id: r.headers.get('x-request-id') }))
                   .catch((err) => done({ origin: location.origin, error: String(err) }));",
                vec![service.base.clone().into(), service.key.clone().into()],
            )
            .await
            .unwrap();
        seen.insert(name.to_string(), result);
    }
    let blocked_in_console = browser.errors().await;
    browser.close().await;
    let result = Value::Object(seen);
    assert_eq!(result["allowed"]["origin"], allowed.as_str(), "{result}");
    assert_eq!(result["allowed"]["status"], 200, "{result}");
    assert_eq!(result["allowed"]["jobs"], true, "{result}");
    assert!(
        result["allowed"]["request_id"].is_string(),
        "exposed: {result}"
    );
    assert!(
        result["other"]["error"]
            .as_str()
            .is_some_and(|e| e.contains("TypeError")),
        "a page on an unlisted origin is blocked: {result}"
    );
    assert!(
        blocked_in_console.iter().any(|e| e.contains("CORS")),
        "Chromium names CORS as the reason: {blocked_in_console:?}"
    );
}
