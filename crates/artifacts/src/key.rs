//! Artifact keys: the rules they follow and their translation to object store paths.

use object_store::path::Path as ObjectPath;

use crate::ArtifactError;

/// Longest accepted key, in bytes (S3's limit).
pub const MAX_KEY_LEN: usize = 1024;

/// Checks that `key` is a valid artifact key.
///
/// A key is a relative, `/`-separated path of at most [`MAX_KEY_LEN`] bytes: not empty, no
/// leading `/`, no empty, `.` or `..` segments (so no trailing or doubled `/`), no backslash,
/// no control characters, and no `#` (the local filesystem backend names its staging files
/// `<path>#<n>`).
pub fn validate_key(key: &str) -> Result<(), ArtifactError> {
    let invalid = |why: &str| {
        let shown: String = key.chars().take(80).collect();
        Err(ArtifactError::InvalidKey(format!("{shown:?}: {why}")))
    };
    if key.is_empty() {
        return invalid("empty key");
    }
    if key.len() > MAX_KEY_LEN {
        return invalid(&format!("longer than {MAX_KEY_LEN} bytes"));
    }
    if key.starts_with('/') {
        return invalid("keys are relative and must not start with '/'");
    }
    if key.contains('\\') {
        return invalid("backslash is not allowed");
    }
    if key.contains('#') {
        return invalid("'#' is not allowed");
    }
    if key.chars().any(char::is_control) {
        return invalid("control characters are not allowed");
    }
    for segment in key.split('/') {
        match segment {
            "" => return invalid("empty path segment"),
            "." | ".." => return invalid(&format!("{segment:?} segment is not allowed")),
            _ => {}
        }
    }
    Ok(())
}

/// The object path of `key`, once validated.
pub(crate) fn location(key: &str) -> Result<ObjectPath, ArtifactError> {
    validate_key(key)?;
    parse_path(key)
}

pub(crate) fn parse_path(key: &str) -> Result<ObjectPath, ArtifactError> {
    ObjectPath::parse(key).map_err(|source| ArtifactError::MalformedKey {
        key: key.to_owned(),
        source,
    })
}

/// A prefix without its trailing `/`, validated like a key; `""` stays `""` (the whole store).
pub(crate) fn normalize_prefix(prefix: &str) -> Result<String, ArtifactError> {
    let prefix = prefix.strip_suffix('/').unwrap_or(prefix);
    if !prefix.is_empty() {
        validate_key(prefix)?;
    }
    Ok(prefix.to_owned())
}

pub(crate) fn join_key(prefix: &str, relative: &str) -> String {
    if prefix.is_empty() {
        relative.to_owned()
    } else {
        format!("{prefix}/{relative}")
    }
}
