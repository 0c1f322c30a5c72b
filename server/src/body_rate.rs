//! A minimum rate for request bodies: a client that sends a byte now and then, always just
//! inside the idle timeout, is cut off once a whole window passes below the rate.

use std::pin::Pin;
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use axum::body::Body;
use axum::extract::{Request, State};
use axum::middleware::Next;
use axum::response::Response;
use bytes::Bytes;
use http_body::Frame;

use crate::AppState;

/// The lowest rate a request body may keep up over each window.
#[derive(Debug, Clone, Copy)]
pub struct MinimumRate {
    pub bytes_per_second: u64,
    pub window: Duration,
}

/// A body that came in more slowly than [`MinimumRate`].
#[derive(Debug, thiserror::Error)]
#[error(
    "the request body came in at {received} bytes in {seconds:.0} s, slower than the minimum of {minimum} bytes per second"
)]
pub struct BodyTooSlow {
    pub received: u64,
    pub seconds: f64,
    pub minimum: u64,
}

pub(crate) async fn enforce_minimum_rate(
    State(state): State<AppState>,
    request: Request,
    next: Next,
) -> Response {
    let rate = state.config.min_body_rate;
    if rate.bytes_per_second == 0 {
        return next.run(request).await;
    }
    let request = request.map(|inner| {
        Body::new(RateCheckedBody {
            inner,
            rate,
            window_start: Instant::now(),
            window_bytes: 0,
        })
    });
    next.run(request).await
}

struct RateCheckedBody {
    inner: Body,
    rate: MinimumRate,
    window_start: Instant,
    window_bytes: u64,
}

impl http_body::Body for RateCheckedBody {
    type Data = Bytes;
    type Error = axum::Error;

    fn poll_frame(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        let this = &mut *self;
        let polled = Pin::new(&mut this.inner).poll_frame(cx);
        if let Poll::Ready(Some(Ok(frame))) = &polled {
            if let Some(data) = frame.data_ref() {
                this.window_bytes += data.len() as u64;
            }
            let elapsed = this.window_start.elapsed();
            if elapsed >= this.rate.window {
                let needed = (this.rate.bytes_per_second as f64 * elapsed.as_secs_f64()) as u64;
                if this.window_bytes < needed {
                    return Poll::Ready(Some(Err(axum::Error::new(BodyTooSlow {
                        received: this.window_bytes,
                        seconds: elapsed.as_secs_f64(),
                        minimum: this.rate.bytes_per_second,
                    }))));
                }
                this.window_start = Instant::now();
                this.window_bytes = 0;
            }
        }
        polled
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// The [`BodyTooSlow`] somewhere in `err`'s sources, if any.
pub(crate) fn too_slow<'a>(err: &'a (dyn std::error::Error + 'static)) -> Option<&'a BodyTooSlow> {
    let mut next = Some(err);
    while let Some(err) = next {
        if let Some(slow) = err.downcast_ref::<BodyTooSlow>() {
            return Some(slow);
        }
        next = err.source();
    }
    None
}
