//! Running COLMAP steps as supervised children: own process group, output logged to a file
//! and parsed for progress, killed (the whole group) on timeout or cancel, always reaped.

use std::collections::VecDeque;
use std::ffi::OsString;
use std::fs::File;
use std::io::{self, BufWriter, Read, Write};
use std::os::unix::process::CommandExt;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread;
use std::time::{Duration, Instant};

use nix::sys::signal::{Signal, killpg};
use nix::unistd::Pid;

use crate::SfmProgress;
use crate::error::{SfmError, io_at};
use crate::parse::{StepKind, parse_progress};

pub(crate) const COLMAP: &str = "colmap";
const POLL: Duration = Duration::from_millis(100);
const TAIL_LINES: usize = 30;

/// One COLMAP invocation.
pub(crate) struct Step<'a> {
    /// COLMAP subcommand, also the log file's name.
    pub command: &'static str,
    pub args: Vec<OsString>,
    pub kind: StepKind,
    /// Overall progress range this step covers.
    pub range: (f64, f64),
    /// Human words for progress messages, e.g. "extracting features".
    pub label: &'a str,
    /// Frames in the job (for mapping progress).
    pub frames: usize,
}

fn base_command(command: &str) -> Command {
    let mut cmd = Command::new(COLMAP);
    cmd.arg(command)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .env("QT_QPA_PLATFORM", "offscreen")
        .env("GLOG_logtostderr", "1")
        .process_group(0);
    cmd
}

fn spawn_error(step: &str, err: io::Error) -> SfmError {
    if err.kind() == io::ErrorKind::NotFound {
        SfmError::ColmapMissing
    } else {
        SfmError::Tool {
            step: step.to_string(),
            message: format!("cannot start colmap: {err}"),
        }
    }
}

/// Kills the child's whole process group and reaps the child, also on drop.
struct GroupGuard {
    child: Child,
    reaped: bool,
}

impl GroupGuard {
    fn kill(&mut self) {
        if !self.reaped {
            if let Ok(pid) = i32::try_from(self.child.id()) {
                let _ = killpg(Pid::from_raw(pid), Signal::SIGKILL);
            }
            let _ = self.child.kill();
            let _ = self.child.wait();
            self.reaped = true;
        }
    }
}

impl Drop for GroupGuard {
    fn drop(&mut self) {
        self.kill();
    }
}

/// `colmap help`'s first line, e.g. "COLMAP 3.8 (Commit Unknown on Unknown without CUDA)".
pub(crate) fn colmap_version(timeout: Duration) -> Result<String, SfmError> {
    let mut cmd = base_command("help");
    cmd.stderr(Stdio::null());
    let child = cmd.spawn().map_err(|e| spawn_error("help", e))?;
    let mut guard = GroupGuard {
        child,
        reaped: false,
    };
    let mut stdout = guard.child.stdout.take().expect("piped");
    let reader = thread::spawn(move || {
        let mut out = Vec::new();
        let _ = (&mut stdout).take(1 << 20).read_to_end(&mut out);
        out
    });
    let deadline = Instant::now() + timeout;
    let status = loop {
        if let Some(status) = guard.child.try_wait()? {
            guard.reaped = true;
            break status;
        }
        if Instant::now() >= deadline {
            guard.kill();
            return Err(SfmError::Timeout {
                step: "help".into(),
                seconds: timeout.as_secs(),
            });
        }
        thread::sleep(Duration::from_millis(10));
    };
    let out = String::from_utf8_lossy(&reader.join().unwrap_or_default()).into_owned();
    let line = out.lines().find(|l| l.contains("COLMAP")).map(str::trim);
    match line {
        Some(line) => Ok(line.to_string()),
        None if !status.success() => Err(SfmError::Tool {
            step: "help".into(),
            message: format!("exited with {status}"),
        }),
        None => Ok("COLMAP (unknown version)".into()),
    }
}

struct Shared {
    log: BufWriter<File>,
    tail: VecDeque<String>,
}

fn pump(
    mut source: impl Read + Send + 'static,
    shared: Arc<Mutex<Shared>>,
    events: mpsc::Sender<String>,
) -> thread::JoinHandle<()> {
    thread::spawn(move || {
        let mut buf = [0u8; 8192];
        let mut pending: Vec<u8> = Vec::new();
        let flush_line = |bytes: &[u8]| {
            let line = String::from_utf8_lossy(bytes).trim_end().to_string();
            if line.is_empty() {
                return;
            }
            if let Ok(mut s) = shared.lock() {
                let _ = writeln!(s.log, "{line}");
                if s.tail.len() == TAIL_LINES {
                    s.tail.pop_front();
                }
                s.tail.push_back(line.clone());
            }
            let _ = events.send(line);
        };
        loop {
            match source.read(&mut buf) {
                Ok(0) | Err(_) => break,
                Ok(n) => {
                    for &b in &buf[..n] {
                        if b == b'\n' || b == b'\r' {
                            flush_line(&pending);
                            pending.clear();
                        } else if pending.len() < 64 * 1024 {
                            pending.push(b);
                        }
                    }
                }
            }
        }
        flush_line(&pending);
    })
}

/// Runs one step to completion. Progress goes to `progress` mapped into `step.range`.
pub(crate) fn run_step(
    step: &Step<'_>,
    logs_dir: &Path,
    timeout: Duration,
    progress: &mut dyn SfmProgress,
) -> Result<(), SfmError> {
    if progress.should_stop() {
        return Err(SfmError::Canceled);
    }
    let log_path = logs_dir.join(format!("{}.log", step.command));
    let mut log = BufWriter::new(File::create(&log_path).map_err(|e| io_at(&log_path, e))?);
    let mut cmd = base_command(step.command);
    cmd.args(&step.args);
    let shown: Vec<String> = step
        .args
        .iter()
        .map(|a| a.to_string_lossy().into_owned())
        .collect();
    writeln!(log, "$ colmap {} {}", step.command, shown.join(" "))
        .map_err(|e| io_at(&log_path, e))?;
    tracing::debug!(command = step.command, args = ?shown, "running colmap");
    progress.report(step.range.0, step.label);

    let child = cmd.spawn().map_err(|e| spawn_error(step.command, e))?;
    let mut guard = GroupGuard {
        child,
        reaped: false,
    };
    let shared = Arc::new(Mutex::new(Shared {
        log,
        tail: VecDeque::new(),
    }));
    let (tx, rx) = mpsc::channel();
    let pumps = [
        pump(
            guard.child.stdout.take().expect("piped"),
            shared.clone(),
            tx.clone(),
        ),
        pump(
            guard.child.stderr.take().expect("piped"),
            shared.clone(),
            tx,
        ),
    ];
    let started = Instant::now();
    let deadline = started + timeout;
    let mut last_reported = step.range.0;
    let mut handle = |line: String, progress: &mut dyn SfmProgress| {
        if let Some((done, total)) = parse_progress(step.kind, &line, step.frames) {
            let f = step.range.0 + (step.range.1 - step.range.0) * done as f64 / total as f64;
            if f > last_reported {
                last_reported = f;
                progress.report(f, &format!("{} ({done}/{total})", step.label));
            }
        }
    };
    let outcome = loop {
        match rx.recv_timeout(POLL) {
            Ok(line) => {
                handle(line, progress);
                while let Ok(line) = rx.try_recv() {
                    handle(line, progress);
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            // Both pipes closed: the child has exited or is about to.
            Err(mpsc::RecvTimeoutError::Disconnected) => thread::sleep(Duration::from_millis(10)),
        }
        match guard.child.try_wait() {
            Ok(Some(status)) => {
                guard.reaped = true;
                break Ok(status);
            }
            Ok(None) => {}
            Err(e) => break Err(SfmError::Io(e)),
        }
        if progress.should_stop() {
            guard.kill();
            break Err(SfmError::Canceled);
        }
        if Instant::now() >= deadline {
            guard.kill();
            break Err(SfmError::Timeout {
                step: step.command.to_string(),
                seconds: timeout.as_secs(),
            });
        }
    };
    // Kill any grandchild that holds the pipes, then drain what is left.
    guard.kill();
    for p in pumps {
        let _ = p.join();
    }
    for line in rx.try_iter() {
        handle(line, progress);
    }
    let tail = {
        let mut s = shared.lock().expect("pump threads have finished");
        let _ = writeln!(
            s.log,
            "# finished after {:.1} s: {outcome:?}",
            started.elapsed().as_secs_f64()
        );
        let _ = s.log.flush();
        s.tail.iter().cloned().collect::<Vec<_>>()
    };
    let status = outcome?;
    if !status.success() {
        let start = tail.len().saturating_sub(8);
        tracing::warn!(
            command = step.command,
            %status,
            tail = tail[start..].join(" | "),
            "colmap step failed"
        );
        return Err(SfmError::Exited {
            step: step.command.to_string(),
            status: status.to_string(),
            log_tail: tail[start..].to_vec(),
        });
    }
    progress.report(step.range.1, step.label);
    Ok(())
}
