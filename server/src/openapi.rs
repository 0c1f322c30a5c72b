//! The OpenAPI document, generated from the handlers and the wire types.

use axum::Json;
use serde_json::{Value, json};
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};

use autorecon_api as api;
use utoipa::{Modify, OpenApi};

struct BearerAuth;

impl Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(HttpBuilder::new().scheme(HttpAuthScheme::Bearer).build()),
        );
    }
}

#[derive(OpenApi)]
#[openapi(
    info(title = "AutoRecon API", description = "Upload a video of an object, get its background-free 3D model."),
    paths(
        crate::upload::create_job,
        crate::routes::list_jobs,
        crate::routes::get_job,
        crate::routes::cancel_job,
        crate::routes::delete_job,
        crate::routes::download_artifact,
        crate::events::job_events,
        crate::deliveries::list_deliveries,
        crate::deliveries::redeliver,
        crate::routes::healthz,
        crate::routes::readyz,
    ),
    components(schemas(
        autorecon_api::Job,
        autorecon_api::JobList,
        autorecon_api::JobTransition,
        autorecon_api::JobOptions,
        autorecon_api::Artifact,
        autorecon_api::ErrorBody,
        autorecon_api::ErrorInfo,
        autorecon_api::ErrorCode,
        autorecon_api::WebhookEvent,
        autorecon_api::EventType,
        autorecon_api::Health,
        autorecon_api::Delivery,
        autorecon_api::DeliveryAttempt,
        autorecon_api::DeliveryList,
        autorecon_api::DeliveryState,
        autorecon_api::Stage,
        crate::upload::UploadForm,
    )),
    modifiers(&BearerAuth),
    tags(
        (name = "jobs", description = "reconstruction jobs"),
        (name = "webhooks", description = "a job's webhook deliveries"),
        (name = "service", description = "health")
    )
)]
struct ApiDoc;

/// The document as JSON text.
pub fn openapi_json() -> String {
    serde_json::to_string_pretty(&document()).unwrap_or_else(|_| "{}".into())
}

pub async fn serve() -> Json<Value> {
    Json(document())
}

/// The generated document with what every answer has in common: a description, the
/// `X-Request-Id` header, the rate-limit headers and refusals of the routes that take a key,
/// the 500 any route may give; and the webhook events as OpenAPI 3.1 `webhooks`.
fn document() -> Value {
    let mut doc = serde_json::to_value(ApiDoc::openapi()).unwrap_or_else(|_| json!({}));
    let error = |description: &str| {
        json!({
            "description": description,
            "headers": {"X-Request-Id": {"$ref": "#/components/headers/RequestId"}},
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
        })
    };
    if let Some(paths) = doc["paths"].as_object_mut() {
        for operation in paths.values_mut().filter_map(Value::as_object_mut) {
            for (_, op) in operation.iter_mut() {
                let keyed = op.get("security").is_some_and(|s| {
                    s.as_array()
                        .is_some_and(|alts| alts.iter().any(|a| a.get("bearer").is_some()))
                });
                let responses = op["responses"].as_object_mut();
                let Some(responses) = responses else { continue };
                if keyed {
                    responses
                        .entry("401")
                        .or_insert_with(|| error("missing, unknown or revoked api key"));
                    responses.entry("429").or_insert_with(|| {
                        let mut refused = error(
                            "over the key's request rate; Retry-After says when to try again",
                        );
                        refused["headers"]["Retry-After"] =
                            json!({"$ref": "#/components/headers/RetryAfter"});
                        refused
                    });
                }
                responses
                    .entry("500")
                    .or_insert_with(|| error("internal error: try again later"));
                for (status, response) in responses.iter_mut() {
                    if response.get("description").is_none() {
                        response["description"] = json!(default_description(status));
                    }
                    let headers = response
                        .as_object_mut()
                        .map(|r| r.entry("headers").or_insert_with(|| json!({})));
                    if let Some(headers) = headers.and_then(Value::as_object_mut) {
                        headers
                            .entry("X-Request-Id")
                            .or_insert_with(|| json!({"$ref": "#/components/headers/RequestId"}));
                        if keyed && status.starts_with('2') {
                            for name in
                                ["RateLimit-Limit", "RateLimit-Remaining", "RateLimit-Reset"]
                            {
                                headers.entry(name).or_insert_with(|| {
                                    json!({"$ref": format!("#/components/headers/{}", name.replace('-', ""))})
                                });
                            }
                        }
                    }
                }
            }
        }
    }
    if let Some(post) = doc.pointer_mut("/paths/~1v1~1jobs/post/responses/201/headers") {
        post["Location"] = json!({"description": "the job's URL", "schema": {"type": "string"}});
        post["Idempotent-Replayed"] = json!({
            "description": "true when an earlier request with the same Idempotency-Key made the job",
            "schema": {"type": "string"}
        });
    }
    let integer =
        |description: &str| json!({"description": description, "schema": {"type": "integer"}});
    doc["components"]["headers"] = json!({
        "RequestId": {"description": "the request's id: the caller's X-Request-Id when usable, else a new one; also in error bodies and the server's log", "schema": {"type": "string"}},
        "RetryAfter": integer("seconds to wait before trying again"),
        "RateLimitLimit": integer("requests the key may make at once"),
        "RateLimitRemaining": integer("requests left now"),
        "RateLimitReset": integer("seconds until the key's allowance is full again"),
    });
    let mut webhooks = serde_json::Map::new();
    for event in [
        api::EventType::JobSucceeded,
        api::EventType::JobFailed,
        api::EventType::JobCanceled,
        api::EventType::JobStageCompleted,
    ] {
        webhooks.insert(
            event.as_str().to_string(),
            json!({"post": {
                "summary": format!("{} to the job's webhook_url", event.as_str()),
                "description": "Signed as Standard Webhooks: webhook-id, webhook-timestamp and webhook-signature (v1,<base64 HMAC-SHA256 of id.timestamp.body> with the key's secret; two entries for a day after a rotation). Answer 2xx to acknowledge, 410 to stop further attempts; 429 or 503 with Retry-After delays the next one.",
                "parameters": [
                    {"name": "webhook-id", "in": "header", "required": true, "schema": {"type": "string"}},
                    {"name": "webhook-timestamp", "in": "header", "required": true, "schema": {"type": "integer"}},
                    {"name": "webhook-signature", "in": "header", "required": true, "schema": {"type": "string"}}
                ],
                "requestBody": {"required": true, "content": {"application/json": {"schema": {"$ref": "#/components/schemas/WebhookEvent"}}}},
                "responses": {
                    "2XX": {"description": "received"},
                    "410": {"description": "no further events for this job"}
                }
            }}),
        );
    }
    doc["webhooks"] = Value::Object(webhooks);
    doc
}

fn default_description(status: &str) -> &'static str {
    match status {
        "200" => "ok",
        "201" => "created",
        "202" => "accepted",
        "204" => "no content",
        "304" => "not modified",
        "400" => "malformed request",
        "401" => "missing or wrong api key",
        "403" => "forbidden",
        "404" => "not found",
        "409" => "conflict with the job's state",
        "413" => "too large",
        "415" => "unsupported media type",
        "416" => "range not satisfiable",
        "422" => "cannot be used as sent",
        "429" => "too many requests",
        "503" => "unavailable",
        _ => "see the error body",
    }
}

#[cfg(test)]
mod tests {
    use serde_json::Value;

    #[test]
    fn the_document_describes_the_export_options_and_the_browser_routes() {
        let doc: Value = serde_json::from_str(&super::openapi_json()).unwrap();
        let schemas = &doc["components"]["schemas"];
        let options = &schemas["JobOptions"]["properties"];
        for field in ["target_faces", "texture_format", "scale"] {
            assert!(options[field].is_object(), "JobOptions.{field}: {options}");
        }
        let size = &schemas["KnownSize"]["properties"];
        assert!(size["height_m"].is_object() && size["longest_side_m"].is_object());
        for path in [
            "/v1/jobs/{id}/events",
            "/v1/jobs/{id}/deliveries",
            "/v1/jobs/{id}/deliveries/{delivery_id}/redeliver",
        ] {
            assert!(doc["paths"][path].is_object(), "{path}");
        }
        let codes = schemas["ErrorCode"]["enum"].to_string();
        for code in ["link_invalid", "link_expired", "idempotency_key_reused"] {
            assert!(codes.contains(code), "{code}: {codes}");
        }
        assert!(doc["webhooks"]["job.stage_completed"]["post"].is_object());
        let formats = schemas["TextureFormat"]["enum"].to_string();
        assert!(
            formats.contains("png") && formats.contains("jpeg"),
            "{formats}"
        );
    }
}
