//! The OpenAPI document, generated from the handlers and the wire types.

use axum::Json;
use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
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
    ApiDoc::openapi()
        .to_pretty_json()
        .unwrap_or_else(|_| "{}".into())
}

pub async fn serve() -> Json<utoipa::openapi::OpenApi> {
    Json(ApiDoc::openapi())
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
        let formats = schemas["TextureFormat"]["enum"].to_string();
        assert!(
            formats.contains("png") && formats.contains("jpeg"),
            "{formats}"
        );
    }
}
