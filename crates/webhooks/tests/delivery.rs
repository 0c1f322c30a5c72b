//! Deliveries against a raw HTTP receiver on the loopback interface.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::time::Duration;

use autorecon_webhooks::{
    AttemptOutcome, Deliverer, DeliveryRequest, UrlPolicy, generate_secret, verify,
};
use base64::Engine;
use base64::engine::general_purpose::STANDARD;
use hmac::{Hmac, Mac};
use sha2::Sha256;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::mpsc;

const BODY: &[u8] =
    br#"{"type":"job.succeeded","timestamp":"2024-01-01T00:00:00Z","data":{"id":"j1"}}"#;
const USER_AGENT: &str = "autorecon-webhooks-test/1";

#[derive(Debug)]
struct Received {
    request_line: String,
    headers: HashMap<String, Vec<String>>,
    body: Vec<u8>,
}

impl Received {
    fn header(&self, name: &str) -> &str {
        match self.headers.get(name).map(Vec::as_slice) {
            Some([value]) => value,
            other => panic!("header {name}: {other:?}"),
        }
    }
}

/// Accepts connections on 127.0.0.1, answers each request with `status`, and reports it.
async fn receiver(status: u16) -> (SocketAddr, mpsc::UnboundedReceiver<Received>) {
    receiver_with(status, "").await
}

/// [`receiver`] whose answers carry `extra` header lines (each ending in CRLF).
async fn receiver_with(
    status: u16,
    extra: &'static str,
) -> (SocketAddr, mpsc::UnboundedReceiver<Received>) {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = mpsc::unbounded_channel();
    tokio::spawn(async move {
        while let Ok((stream, _)) = listener.accept().await {
            let tx = tx.clone();
            tokio::spawn(async move {
                if let Some(received) = serve(stream, status, extra).await {
                    let _ = tx.send(received);
                }
            });
        }
    });
    (addr, rx)
}

async fn serve(mut stream: TcpStream, status: u16, extra: &str) -> Option<Received> {
    let mut buf = Vec::new();
    let head_end = loop {
        if let Some(i) = buf.windows(4).position(|w| w == b"\r\n\r\n") {
            break i;
        }
        let mut chunk = [0; 4096];
        let n = stream.read(&mut chunk).await.ok()?;
        if n == 0 {
            return None;
        }
        buf.extend_from_slice(&chunk[..n]);
    };
    let head = String::from_utf8(buf[..head_end].to_vec()).ok()?;
    let mut lines = head.split("\r\n");
    let request_line = lines.next()?.to_owned();
    let mut headers: HashMap<String, Vec<String>> = HashMap::new();
    for line in lines {
        let (name, value) = line.split_once(':')?;
        headers
            .entry(name.trim().to_ascii_lowercase())
            .or_default()
            .push(value.trim().to_owned());
    }
    let length: usize = headers.get("content-length")?.first()?.parse().ok()?;
    let mut body = buf[head_end + 4..].to_vec();
    while body.len() < length {
        let mut chunk = [0; 4096];
        let n = stream.read(&mut chunk).await.ok()?;
        if n == 0 {
            break;
        }
        body.extend_from_slice(&chunk[..n]);
    }
    let reply = "a".repeat(100_000);
    let response = format!(
        "HTTP/1.1 {status} Whatever\r\ncontent-length: {}\r\nconnection: close\r\n{extra}\r\n{reply}",
        reply.len()
    );
    let _ = stream.write_all(response.as_bytes()).await;
    let _ = stream.shutdown().await;
    Some(Received {
        request_line,
        headers,
        body,
    })
}

fn deliverer(allow: &[&str]) -> Deliverer {
    let allow: Vec<String> = allow.iter().map(|s| s.to_string()).collect();
    Deliverer::new(
        UrlPolicy::new(&allow).unwrap(),
        Duration::from_secs(5),
        USER_AGENT,
    )
}

async fn deliver(deliverer: &Deliverer, url: &str, secret: &str) -> AttemptOutcome {
    deliverer
        .deliver(DeliveryRequest {
            url,
            msg_id: "msg_2bXh4Q9yTzW",
            secrets: &[secret],
            body: BODY,
        })
        .await
}

/// HMAC-SHA256 computed here, independently of the crate's `sign`.
fn expected_signature(secret: &str, msg_id: &str, timestamp: &str, body: &[u8]) -> String {
    let key = STANDARD
        .decode(secret.strip_prefix("whsec_").unwrap())
        .unwrap();
    let mut mac = Hmac::<Sha256>::new_from_slice(&key).unwrap();
    mac.update(format!("{msg_id}.{timestamp}.").as_bytes());
    mac.update(body);
    format!("v1,{}", STANDARD.encode(mac.finalize().into_bytes()))
}

fn unix_now() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_secs() as i64
}

#[tokio::test]
async fn delivers_signed_request() {
    let (addr, mut rx) = receiver(204).await;
    let secret = generate_secret();
    let url = format!("http://{addr}/hooks/recon?token=abc");
    let before = unix_now();
    let outcome = deliver(&deliverer(&["127.0.0.1"]), &url, &secret).await;
    assert_eq!(outcome.status, Some(204), "{outcome:?}");
    assert!(outcome.error.is_none());
    assert!(outcome.is_success());
    assert!(!outcome.is_gone());
    assert!(outcome.timestamp >= before && outcome.timestamp <= unix_now());

    let got = rx.recv().await.unwrap();
    assert_eq!(got.request_line, "POST /hooks/recon?token=abc HTTP/1.1");
    assert_eq!(got.body, BODY);
    assert_eq!(got.header("content-type"), "application/json");
    assert_eq!(got.header("content-length"), BODY.len().to_string());
    assert_eq!(got.header("user-agent"), USER_AGENT);
    assert_eq!(got.header("webhook-id"), "msg_2bXh4Q9yTzW");
    assert_eq!(
        got.header("webhook-timestamp"),
        outcome.timestamp.to_string()
    );
    assert!(!got.headers.contains_key("transfer-encoding"));
    let signature = got.header("webhook-signature");
    assert_eq!(
        signature,
        expected_signature(
            &secret,
            "msg_2bXh4Q9yTzW",
            got.header("webhook-timestamp"),
            BODY
        )
    );
    verify(
        &secret,
        got.header("webhook-id"),
        outcome.timestamp,
        &got.body,
        signature,
        unix_now(),
        300,
    )
    .unwrap();
}

#[tokio::test]
async fn during_a_rotation_both_secrets_sign_and_either_verifies() {
    let (addr, mut rx) = receiver(200).await;
    let (new, old) = (generate_secret(), generate_secret());
    let outcome = deliverer(&["127.0.0.1"])
        .deliver(DeliveryRequest {
            url: &format!("http://{addr}/"),
            msg_id: "msg_rotation",
            secrets: &[&new, &old],
            body: BODY,
        })
        .await;
    assert_eq!(outcome.status, Some(200), "{outcome:?}");
    let got = rx.recv().await.unwrap();
    let timestamp = got.header("webhook-timestamp");
    let signature = got.header("webhook-signature");
    assert_eq!(
        signature,
        format!(
            "{} {}",
            expected_signature(&new, "msg_rotation", timestamp, BODY),
            expected_signature(&old, "msg_rotation", timestamp, BODY)
        )
    );
    for secret in [&new, &old] {
        verify(
            secret,
            "msg_rotation",
            outcome.timestamp,
            BODY,
            signature,
            unix_now(),
            300,
        )
        .unwrap();
    }
    assert!(
        verify(
            &generate_secret(),
            "msg_rotation",
            outcome.timestamp,
            BODY,
            signature,
            unix_now(),
            300
        )
        .is_err()
    );
}

#[tokio::test]
async fn a_busy_receiver_s_retry_after_is_reported() {
    let (addr, _rx) = receiver_with(429, "retry-after: 120\r\n").await;
    let outcome = deliver(
        &deliverer(&["127.0.0.1"]),
        &format!("http://{addr}/"),
        &generate_secret(),
    )
    .await;
    assert_eq!(outcome.status, Some(429));
    assert_eq!(outcome.retry_after, Some(Duration::from_secs(120)));
    let (addr, _rx) = receiver_with(500, "retry-after: 120\r\n").await;
    let outcome = deliver(
        &deliverer(&["127.0.0.1"]),
        &format!("http://{addr}/"),
        &generate_secret(),
    )
    .await;
    assert_eq!(outcome.retry_after, None, "only 429 and 503 ask to wait");
}

#[tokio::test]
async fn localhost_host_entry_allows_delivery_by_name() {
    let (addr, mut rx) = receiver(200).await;
    let url = format!("http://localhost:{}/", addr.port());
    let outcome = deliver(&deliverer(&["localhost"]), &url, &generate_secret()).await;
    // localhost may resolve to ::1 first, where nothing listens; the v4 address must be tried too.
    assert_eq!(outcome.status, Some(200), "{outcome:?}");
    assert_eq!(rx.recv().await.unwrap().body, BODY);
}

#[tokio::test]
async fn gone_and_server_error_statuses() {
    let (addr, _rx) = receiver(410).await;
    let outcome = deliver(
        &deliverer(&["127.0.0.0/8"]),
        &format!("http://{addr}/"),
        &generate_secret(),
    )
    .await;
    assert_eq!(outcome.status, Some(410));
    assert!(outcome.is_gone());
    assert!(!outcome.is_success());
    assert!(outcome.error.is_none());

    let (addr, _rx) = receiver(500).await;
    let outcome = deliver(
        &deliverer(&["127.0.0.0/8"]),
        &format!("http://{addr}/"),
        &generate_secret(),
    )
    .await;
    assert_eq!(outcome.status, Some(500));
    assert!(!outcome.is_success());
    assert!(!outcome.is_gone());
}

#[tokio::test]
async fn redirects_are_not_followed() {
    let (addr, mut rx) = receiver(302).await;
    let outcome = deliver(
        &deliverer(&["127.0.0.1"]),
        &format!("http://{addr}/"),
        &generate_secret(),
    )
    .await;
    assert_eq!(outcome.status, Some(302));
    assert!(!outcome.is_success());
    rx.recv().await.unwrap();
    assert!(rx.try_recv().is_err());
}

#[tokio::test]
async fn connection_refused_is_an_error() {
    let port = {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        listener.local_addr().unwrap().port()
    };
    let secret = generate_secret();
    let url = format!("http://127.0.0.1:{port}/?token=sekrit");
    let outcome = deliver(&deliverer(&["127.0.0.1"]), &url, &secret).await;
    assert_eq!(outcome.status, None);
    let error = outcome.error.unwrap();
    assert!(error.starts_with("connection failed"), "{error}");
    assert_eq!(error, error.to_lowercase());
    assert!(
        !error.contains("sekrit") && !error.contains(&secret),
        "{error}"
    );
}

#[tokio::test]
async fn forbidden_target_gets_nothing() {
    let (addr, mut rx) = receiver(200).await;
    for url in [
        format!("http://{addr}/"),
        format!("http://localhost:{}/", addr.port()),
    ] {
        let outcome = deliver(&deliverer(&[]), &url, &generate_secret()).await;
        assert_eq!(outcome.status, None);
        let error = outcome.error.unwrap();
        assert!(error.contains("loopback address"), "{error}");
        assert!(error.contains("AUTORECON_WEBHOOK_ALLOW"), "{error}");
    }
    tokio::time::sleep(Duration::from_millis(100)).await;
    assert!(rx.try_recv().is_err());
}

#[tokio::test]
async fn invalid_inputs_become_errors() {
    let d = deliverer(&["127.0.0.1"]);
    let outcome = deliver(&d, "ftp://127.0.0.1/", &generate_secret()).await;
    assert!(outcome.error.unwrap().starts_with("invalid webhook url"));
    let outcome = deliver(&d, "http://127.0.0.1:1/", "whsec_!!").await;
    assert!(outcome.error.unwrap().starts_with("invalid webhook secret"));
    let outcome = d
        .deliver(DeliveryRequest {
            url: "http://127.0.0.1:1/",
            msg_id: "bad\nid",
            secrets: &[&generate_secret()],
            body: BODY,
        })
        .await;
    assert!(outcome.error.is_some());
}

#[tokio::test]
async fn slow_receiver_times_out() {
    let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move {
        let (_stream, _) = listener.accept().await.unwrap();
        tokio::time::sleep(Duration::from_secs(30)).await;
    });
    let d = Deliverer::new(
        UrlPolicy::new(&["127.0.0.1".to_string()]).unwrap(),
        Duration::from_millis(300),
        USER_AGENT,
    );
    let outcome = deliver(&d, &format!("http://{addr}/"), &generate_secret()).await;
    assert_eq!(outcome.status, None);
    assert!(outcome.error.unwrap().contains("timed out"));
    assert!(outcome.duration < Duration::from_secs(5));
}

#[tokio::test]
async fn each_attempt_is_signed_afresh() {
    let (addr, mut rx) = receiver(500).await;
    let secret = generate_secret();
    let d = deliverer(&["127.0.0.1"]);
    let url = format!("http://{addr}/");
    let first = deliver(&d, &url, &secret).await;
    tokio::time::sleep(Duration::from_millis(1100)).await;
    let second = deliver(&d, &url, &secret).await;
    assert!(second.timestamp > first.timestamp);

    let mut signatures = Vec::new();
    for outcome in [&first, &second] {
        let got = rx.recv().await.unwrap();
        let timestamp = got.header("webhook-timestamp");
        assert_eq!(timestamp, outcome.timestamp.to_string());
        let signature = got.header("webhook-signature").to_owned();
        assert_eq!(
            signature,
            expected_signature(&secret, got.header("webhook-id"), timestamp, &got.body)
        );
        signatures.push(signature);
    }
    assert_ne!(signatures[0], signatures[1]);
}
