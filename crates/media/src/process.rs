//! Running ffmpeg and ffprobe as children that are always reaped: on success, on error, on
//! timeout and on cancel.

use std::ffi::OsString;
use std::io::{self, Read};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, ChildStdout, Command, ExitStatus, Stdio};
use std::sync::mpsc::{self, RecvTimeoutError};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use crate::error::lowercase_first;
use crate::{MediaError, Progress};

pub(crate) const FFMPEG: &str = "ffmpeg";
pub(crate) const FFPROBE: &str = "ffprobe";
const PACKAGE: &str = "ffmpeg";

/// How long the supervising loop sleeps at most before it looks at the clock and the cancel flag.
const POLL: Duration = Duration::from_millis(50);
const STDERR_TAIL_BYTES: usize = 16 * 1024;
const STDOUT_MAX_BYTES: u64 = 64 * 1024 * 1024;

pub(crate) fn command(tool: &'static str) -> Command {
    let mut cmd = Command::new(tool);
    cmd.stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .process_group(0);
    cmd
}

/// The input argument for ffmpeg and ffprobe: the explicit `file:` protocol, so that a name
/// such as `concat:a|b` or `x:y.mp4` is never read as another protocol.
pub(crate) fn file_url(path: &Path) -> OsString {
    let mut url = OsString::from("file:");
    url.push(path.as_os_str());
    url
}

/// A running tool that is killed and reaped when dropped.
pub(crate) struct ChildGuard {
    child: Child,
    tool: &'static str,
    timeout: Duration,
    deadline: Instant,
    reaped: bool,
}

impl ChildGuard {
    pub(crate) fn spawn(
        cmd: &mut Command,
        tool: &'static str,
        timeout: Duration,
    ) -> Result<Self, MediaError> {
        tracing::debug!(tool, command = ?cmd, "spawning");
        let child = cmd.spawn().map_err(|err| spawn_error(tool, err))?;
        Ok(Self {
            child,
            tool,
            timeout,
            deadline: Instant::now() + timeout,
            reaped: false,
        })
    }

    pub(crate) fn take_stdout(&mut self) -> Option<ChildStdout> {
        self.child.stdout.take()
    }

    /// Starts draining stderr so that a chatty tool never blocks on a full pipe.
    pub(crate) fn take_stderr_tail(&mut self) -> StderrTail {
        StderrTail(self.child.stderr.take().map(|stderr| {
            thread::spawn(move || {
                let mut tail = Vec::new();
                let mut reader = stderr;
                let mut buf = [0u8; 4096];
                loop {
                    match reader.read(&mut buf) {
                        Ok(0) | Err(_) => break,
                        Ok(n) => {
                            tail.extend_from_slice(&buf[..n]);
                            if tail.len() > 2 * STDERR_TAIL_BYTES {
                                tail.drain(..tail.len() - STDERR_TAIL_BYTES);
                            }
                        }
                    }
                }
                String::from_utf8_lossy(&tail).into_owned()
            })
        }))
    }

    pub(crate) fn timed_out(&self) -> bool {
        Instant::now() >= self.deadline
    }

    pub(crate) fn timeout_error(&self) -> MediaError {
        MediaError::Timeout {
            tool: self.tool,
            seconds: self.timeout.as_secs(),
        }
    }

    pub(crate) fn remaining(&self) -> Duration {
        self.deadline.saturating_duration_since(Instant::now())
    }

    pub(crate) fn kill(&mut self) {
        if !self.reaped {
            // The child may have exited on its own already; kill then fails harmlessly.
            let _ = self.child.kill();
            let _ = self.child.wait();
            self.reaped = true;
        }
    }

    /// Waits for the child to exit, killing it when the deadline passes.
    pub(crate) fn wait(&mut self) -> Result<ExitStatus, MediaError> {
        loop {
            if let Some(status) = self.child.try_wait()? {
                self.reaped = true;
                return Ok(status);
            }
            if self.timed_out() {
                self.kill();
                return Err(self.timeout_error());
            }
            thread::sleep(self.remaining().min(Duration::from_millis(10)));
        }
    }
}

impl Drop for ChildGuard {
    fn drop(&mut self) {
        self.kill();
    }
}

pub(crate) struct StderrTail(Option<JoinHandle<String>>);

impl StderrTail {
    /// The last few KiB the tool wrote to stderr; call after the child has exited.
    pub(crate) fn collect(self) -> String {
        self.0
            .and_then(|handle| handle.join().ok())
            .unwrap_or_default()
    }
}

fn spawn_error(tool: &'static str, err: io::Error) -> MediaError {
    if err.kind() == io::ErrorKind::NotFound {
        MediaError::ToolMissing {
            tool,
            package: PACKAGE,
        }
    } else {
        MediaError::Tool {
            tool,
            message: format!("cannot start: {err}"),
        }
    }
}

pub(crate) struct Captured {
    pub status: ExitStatus,
    pub stdout: Vec<u8>,
    pub stderr: String,
}

/// Runs a tool to completion under a time limit and returns what it printed.
pub(crate) fn run_capture(
    cmd: &mut Command,
    tool: &'static str,
    timeout: Duration,
) -> Result<Captured, MediaError> {
    let mut guard = ChildGuard::spawn(cmd, tool, timeout)?;
    let stderr = guard.take_stderr_tail();
    let stdout = guard.take_stdout().map(|stdout| {
        thread::spawn(move || {
            let mut out = Vec::new();
            let mut limited = stdout.take(STDOUT_MAX_BYTES);
            let _ = limited.read_to_end(&mut out);
            let _ = io::copy(&mut limited.into_inner(), &mut io::sink());
            out
        })
    });
    let status = guard.wait()?;
    let stdout = stdout
        .and_then(|handle| handle.join().ok())
        .unwrap_or_default();
    Ok(Captured {
        status,
        stdout,
        stderr: stderr.collect(),
    })
}

enum Chunk<T> {
    Frame(T),
    /// The stream ended in the middle of a frame.
    Partial,
}

/// The result of streaming a tool's raw frames.
pub(crate) struct Streamed {
    pub partial: bool,
    pub status: ExitStatus,
    pub stderr: String,
}

/// Reads fixed-size raw frames from a running tool's stdout, one at a time.
///
/// `map` runs on a reader thread (so it overlaps with the tool and with `on_frame`);
/// `on_frame` runs on the calling thread. The cancel flag and the deadline are checked
/// between frames and while waiting for one; either kills the tool.
pub(crate) fn stream_frames<T, M>(
    mut guard: ChildGuard,
    frame_len: usize,
    progress: &mut dyn Progress,
    map: M,
    on_frame: &mut dyn FnMut(T, &mut dyn Progress) -> Result<(), MediaError>,
) -> Result<Streamed, MediaError>
where
    T: Send + 'static,
    M: Fn(Vec<u8>) -> T + Send + 'static,
{
    let stderr = guard.take_stderr_tail();
    let mut stdout = guard.take_stdout().ok_or_else(|| MediaError::Tool {
        tool: guard.tool,
        message: "no stdout pipe".into(),
    })?;
    let (tx, rx) = mpsc::sync_channel::<io::Result<Chunk<T>>>(2);
    thread::spawn(move || {
        loop {
            let mut buf = vec![0u8; frame_len];
            let chunk = match read_full(&mut stdout, &mut buf) {
                Ok(0) => break,
                Ok(n) if n < frame_len => Ok(Chunk::Partial),
                Ok(_) => Ok(Chunk::Frame(map(buf))),
                Err(err) => Err(err),
            };
            let last = !matches!(chunk, Ok(Chunk::Frame(_)));
            if tx.send(chunk).is_err() || last {
                break;
            }
        }
    });

    let mut partial = false;
    loop {
        if progress.canceled() {
            guard.kill();
            return Err(MediaError::Canceled);
        }
        if guard.timed_out() {
            guard.kill();
            return Err(guard.timeout_error());
        }
        match rx.recv_timeout(guard.remaining().min(POLL)) {
            Ok(Ok(Chunk::Frame(frame))) => {
                on_frame(frame, progress)?;
            }
            Ok(Ok(Chunk::Partial)) => partial = true,
            Ok(Err(err)) => return Err(err.into()),
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
    }
    let status = guard.wait()?;
    Ok(Streamed {
        partial,
        status,
        stderr: stderr.collect(),
    })
}

/// Fills `buf` unless the stream ends first; returns how many bytes were read.
fn read_full(reader: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut filled = 0;
    while filled < buf.len() {
        match reader.read(&mut buf[filled..]) {
            Ok(0) => break,
            Ok(n) => filled += n,
            Err(err) if err.kind() == io::ErrorKind::Interrupted => {}
            Err(err) => return Err(err),
        }
    }
    Ok(filled)
}

/// The last thing a tool wrote to stderr, without the input's path (which is the service's
/// business, not the uploader's) and starting lowercase, for error messages.
pub(crate) fn reason(stderr: &str, url: &str) -> String {
    let line = stderr
        .lines()
        .rev()
        .map(str::trim)
        .find(|line| !line.is_empty())
        .unwrap_or("no message");
    let line = line.replace(url, "input");
    lowercase_first(line.strip_prefix("input: ").unwrap_or(&line))
}

/// Checks that ffmpeg and ffprobe can be started.
pub fn check_tools() -> Result<(), MediaError> {
    for tool in [FFMPEG, FFPROBE] {
        let mut cmd = command(tool);
        cmd.arg("-version");
        let out = run_capture(&mut cmd, tool, Duration::from_secs(10))?;
        if !out.status.success() {
            return Err(MediaError::Tool {
                tool,
                message: format!("`{tool} -version` exited with {}", out.status),
            });
        }
    }
    Ok(())
}
