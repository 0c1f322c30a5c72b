//! The viewer page at `/`: the reference frontend, built on the public API alone. Its files
//! and the three.js it uses (vendored from npm at a pinned version, with its licence) are
//! embedded in the binary, so the page works offline and without a CDN.

use axum::extract::Path;
use axum::http::{HeaderValue, header};
use axum::response::{IntoResponse, Response};

use crate::error::ApiError;

/// (path under `/viewer/`, content type, bytes).
const FILES: &[(&str, &str, &[u8])] = &[
    (
        "app.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../viewer/app.js"),
    ),
    (
        "style.css",
        "text/css; charset=utf-8",
        include_bytes!("../viewer/style.css"),
    ),
    (
        "vendor/three/three.module.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../viewer/vendor/three/three.module.js"),
    ),
    (
        "vendor/three/three.core.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../viewer/vendor/three/three.core.js"),
    ),
    (
        "vendor/three/addons/controls/OrbitControls.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../viewer/vendor/three/addons/controls/OrbitControls.js"),
    ),
    (
        "vendor/three/addons/loaders/GLTFLoader.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../viewer/vendor/three/addons/loaders/GLTFLoader.js"),
    ),
    (
        "vendor/three/addons/utils/BufferGeometryUtils.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../viewer/vendor/three/addons/utils/BufferGeometryUtils.js"),
    ),
    (
        "vendor/three/addons/utils/SkeletonUtils.js",
        "text/javascript; charset=utf-8",
        include_bytes!("../viewer/vendor/three/addons/utils/SkeletonUtils.js"),
    ),
    (
        "vendor/three/LICENSE",
        "text/plain; charset=utf-8",
        include_bytes!("../viewer/vendor/three/LICENSE"),
    ),
];

const INDEX: &[u8] = include_bytes!("../viewer/index.html");

/// Scripts only from here, data only from the API itself (artifact links included).
const CONTENT_SECURITY_POLICY: &str = "default-src 'self'; script-src 'self' \
    'sha256-Pvy40goH+9N6anWg2Moe6YbyLd259F/guJqIVtYSHzw='; img-src 'self' blob: data:; \
    connect-src 'self' blob: data:; style-src 'self'; object-src 'none'; base-uri 'none'; \
    frame-ancestors 'none'";

fn file_response(
    content_type: &'static str,
    bytes: &'static [u8],
    cache: &'static str,
) -> Response {
    let mut response = bytes.into_response();
    let headers = response.headers_mut();
    headers.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static(cache));
    headers.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    response
}

pub async fn index() -> Response {
    let mut response = file_response("text/html; charset=utf-8", INDEX, "no-cache");
    response.headers_mut().insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CONTENT_SECURITY_POLICY),
    );
    response
}

pub async fn file(Path(path): Path<String>) -> Result<Response, ApiError> {
    let (_, content_type, bytes) = FILES
        .iter()
        .find(|(name, ..)| *name == path)
        .ok_or_else(|| ApiError::not_found("viewer file"))?;
    // The vendored library is pinned; the page's own files change with the binary.
    let cache = if path.starts_with("vendor/") {
        "public, max-age=86400"
    } else {
        "no-cache"
    };
    Ok(file_response(content_type, bytes, cache))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_s_inline_import_map_is_the_one_the_policy_allows() {
        use base64::Engine;
        use sha2::{Digest, Sha256};
        let page = std::str::from_utf8(INDEX).unwrap();
        let start = page.find("<script type=\"importmap\">").unwrap() + 25;
        let end = start + page[start..].find("</script>").unwrap();
        let digest = Sha256::digest(&page.as_bytes()[start..end]);
        let hash = base64::engine::general_purpose::STANDARD.encode(digest);
        assert!(
            CONTENT_SECURITY_POLICY.contains(&format!("'sha256-{hash}'")),
            "the import map's hash is {hash}"
        );
    }

    #[test]
    fn every_file_the_page_imports_is_served() {
        for script in ["/viewer/app.js", "/viewer/style.css"] {
            let page = std::str::from_utf8(INDEX).unwrap();
            assert!(page.contains(script), "{script}");
        }
        for (name, _, bytes) in FILES {
            let text = String::from_utf8_lossy(bytes);
            for line in text
                .lines()
                .filter(|l| l.contains("from '") && l.trim_start().starts_with(['}', 'i']))
            {
                let target = line
                    .split("from '")
                    .nth(1)
                    .unwrap()
                    .split('\'')
                    .next()
                    .unwrap();
                let resolved = match target {
                    "three" => "vendor/three/three.module.js".to_string(),
                    t if t.starts_with("three/addons/") => {
                        format!("vendor/three/addons/{}", &t["three/addons/".len()..])
                    }
                    t if t.starts_with("./") || t.starts_with("../") => {
                        let base: Vec<&str> = name.split('/').collect();
                        let mut parts: Vec<&str> = base[..base.len() - 1].to_vec();
                        for part in t.split('/') {
                            match part {
                                "." => {}
                                ".." => {
                                    parts.pop();
                                }
                                p => parts.push(p),
                            }
                        }
                        parts.join("/")
                    }
                    _ => continue,
                };
                assert!(
                    FILES.iter().any(|(n, ..)| *n == resolved),
                    "{name} imports {target}, not served"
                );
            }
        }
    }
}
