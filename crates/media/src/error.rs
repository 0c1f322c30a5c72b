use std::io;

/// Everything that can go wrong while probing or ingesting media.
#[derive(Debug, thiserror::Error)]
pub enum MediaError {
    /// The input cannot be used; the message tells a person what is wrong and what to do.
    #[error("{0}")]
    Invalid(String),
    #[error(
        "only {found} usable frames, at least {needed} are needed: record a longer video or upload more images"
    )]
    TooFewFrames { found: usize, needed: usize },
    #[error("{tool} not found on PATH: install the debian package {package}")]
    ToolMissing {
        tool: &'static str,
        package: &'static str,
    },
    #[error("{tool} did not finish within {seconds} s")]
    Timeout { tool: &'static str, seconds: u64 },
    #[error("canceled")]
    Canceled,
    /// A tool failed in a way the input does not explain.
    #[error("{tool} failed: {message}")]
    Tool { tool: &'static str, message: String },
    #[error("i/o error: {0}")]
    Io(#[from] io::Error),
    #[error("image error: {0}")]
    Image(String),
}

impl MediaError {
    /// Whether the person who uploaded the input can fix this, as opposed to the service.
    pub fn is_user_error(&self) -> bool {
        matches!(self, Self::Invalid(_) | Self::TooFewFrames { .. })
    }

    pub(crate) fn invalid(message: impl Into<String>) -> Self {
        Self::Invalid(message.into())
    }
}

/// Another library's message made to read like ours: starting lowercase.
pub(crate) fn lowercase_first(message: &str) -> String {
    let mut chars = message.chars();
    match chars.next() {
        Some(first) => first.to_lowercase().chain(chars).collect(),
        None => String::new(),
    }
}
