//! HDF5 label volumes read through a child process: the running executable, re-invoked as
//! `grainforce probe-labels --dataset NAME -- FILE`, opens the volume with libhdf5 and
//! writes its z-slices to a pipe; this process never calls libhdf5 on the file.
//!
//! Why: a damaged chunk can make libhdf5 crash, loop, or write past its buffer without crashing
//! (a byte-damaged gzip volume crashed the extraction every time after a whole read of the same
//! file in a child had succeeded: docs/robustness.md, "Damaged HDF5 inputs"). With the slices streamed,
//! whatever libhdf5 does to its memory happens in the child; a child killed by a signal, or that
//! stops sending for longer than the probe's timeout, makes the file damaged and the increment
//! fails alone.
//!
//! The stream: one header line `grainforce-labels-1 NZ NY NX u8|u16|u32`, then each z-slice as
//! `NY·NX` labels of that width in the machine's byte order (the child is the same executable on
//! the same machine), x fastest. A clean error of the reader (a missing
//! dataset, a negative label) is written to the child's standard error as one line,
//! `grainforce-input-error KIND<TAB>COLUMN<TAB>MESSAGE`, and the child exits 2; this process
//! reports it as the same [`InputError`].

use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, ChildStdout, Stdio};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::source::{probe_h5, H5Reader, Label, LabelType, SliceReader};
use crate::error::{InputError, InputErrorKind};
use crate::probe::{collect_stderr, probe_timeout, ChildEnd};

/// The first word of the stream's header line.
pub const STREAM_MAGIC: &str = "grainforce-labels-1";

/// The first word of the line that carries a clean error on the child's standard error.
pub const ERROR_TAG: &str = "grainforce-input-error";

fn type_name(t: LabelType) -> &'static str {
    match t {
        LabelType::U8 => "u8",
        LabelType::U16 => "u16",
        LabelType::U32 => "u32",
    }
}

fn width(t: LabelType) -> usize {
    match t {
        LabelType::U8 => 1,
        LabelType::U16 => 2,
        LabelType::U32 => 4,
    }
}

/// The child's side: streams dataset `name` of `path` to `out` (the header, then every z-slice).
pub fn write_stream(path: &Path, name: &str, out: &mut dyn Write) -> Result<(), InputError> {
    fn pump<T: Label + hdf5_metno::H5Type>(mut r: H5Reader<T>, out: &mut dyn Write, path: &Path) -> Result<(), InputError> {
        while let Some(s) = r.next_slice()? {
            // The reading side has gone (it stopped, or met an error of its own): nothing to say.
            if out.write_all(bytemuck::cast_slice(&s)).is_err() {
                return Ok(());
            }
        }
        out.flush().map_err(|e| InputError::new(InputErrorKind::Io, path, format!("writing the label stream: {e}")))
    }
    let (ds, shape, td, ty) = probe_h5(path, name)?;
    let header = format!("{STREAM_MAGIC} {} {} {} {}\n", shape[0], shape[1], shape[2], type_name(ty));
    if out.write_all(header.as_bytes()).is_err() {
        return Ok(());
    }
    match ty {
        LabelType::U8 => pump(H5Reader::<u8>::new(path, name, ds, shape, td), out, path),
        LabelType::U16 => pump(H5Reader::<u16>::new(path, name, ds, shape, td), out, path),
        LabelType::U32 => pump(H5Reader::<u32>::new(path, name, ds, shape, td), out, path),
    }
}

/// The line that carries `e` on the child's standard error (see the module's documentation).
pub fn error_record(e: &InputError) -> String {
    let flat = |s: &str| s.replace(['\t', '\n', '\r'], " ");
    format!("{ERROR_TAG} {:?}\t{}\t{}", e.kind, flat(e.column.as_deref().unwrap_or("")), flat(&e.message))
}

/// The error of [`error_record`]'s line in `stderr`, about `path`, if there is one.
fn parse_error_record(stderr: &str, path: &Path) -> Option<InputError> {
    let line = stderr.lines().rev().find_map(|l| l.strip_prefix(ERROR_TAG))?.trim_start();
    let mut parts = line.splitn(3, '\t');
    let kind = match parts.next()? {
        "Io" => InputErrorKind::Io,
        "Format" => InputErrorKind::Format,
        "Value" => InputErrorKind::Value,
        "Duplicate" => InputErrorKind::Duplicate,
        "Reference" => InputErrorKind::Reference,
        "Physics" => InputErrorKind::Physics,
        "Unit" => InputErrorKind::Unit,
        _ => InputErrorKind::Format,
    };
    let column = parts.next()?;
    let e = InputError::new(kind, path, parts.next()?);
    Some(if column.is_empty() { e } else { e.in_column(column) })
}

/// What the reading thread hands over.
enum Msg {
    Header(Header),
    Slice(Vec<u8>),
    /// The stream ended: cleanly after the last slice (`None`), or early, or malformed.
    End(Option<String>),
}

/// The header of a stream: `[nz, ny, nx]` and the label type.
pub type Header = ([usize; 3], LabelType);

fn parse_header(line: &str) -> Option<Header> {
    let mut w = line.split_whitespace();
    if w.next()? != STREAM_MAGIC {
        return None;
    }
    let mut n = [0usize; 3];
    for v in &mut n {
        *v = w.next()?.parse().ok()?;
    }
    let ty = match w.next()? {
        "u8" => LabelType::U8,
        "u16" => LabelType::U16,
        "u32" => LabelType::U32,
        _ => return None,
    };
    Some((n, ty))
}

/// A running child and what this process reads of it.
struct Streaming {
    child: Child,
    msgs: Receiver<Msg>,
    stdout_thread: Option<JoinHandle<()>>,
    stderr_thread: Option<JoinHandle<String>>,
}

impl Streaming {
    /// Kills the child (if still running), reaps it, and returns its standard error.
    fn stop(&mut self) -> String {
        let _ = self.child.kill();
        let _ = self.child.wait();
        // The reading thread may be blocked handing over a slice: dropping the receiver frees it.
        let (_, dead) = sync_channel(0);
        drop(std::mem::replace(&mut self.msgs, dead));
        if let Some(t) = self.stdout_thread.take() {
            let _ = t.join();
        }
        self.stderr_thread.take().and_then(|t| t.join().ok()).unwrap_or_default()
    }
}

impl Drop for Streaming {
    fn drop(&mut self) {
        self.stop();
    }
}

fn damaged(path: &Path, name: &str, detail: &str) -> InputError {
    InputError::new(InputErrorKind::Format, path, format!("damaged file: {detail}; restore it from a copy, or export the labels again")).in_column(name)
}

/// Starts the child; its stdout is read by a thread that parses the header and cuts the slices.
fn spawn(exe: &Path, path: &Path, name: &str) -> Result<Streaming, InputError> {
    let mut child = crate::probe::child_command(exe)
        .args([super::source::PROBE_LABELS_SUBCOMMAND, "--dataset", name, "--"])
        .arg(path)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .map_err(|e| InputError::new(InputErrorKind::Io, path, format!("cannot start the child process that reads HDF5 label volumes ({}): {e}", exe.display())).in_column(name))?;
    let stderr_thread = Some(collect_stderr(child.stderr.take()));
    let stdout: ChildStdout = child.stdout.take().expect("stdout is piped");
    // A bounded channel: the child runs at most a couple of slices ahead of the extraction.
    let (tx, msgs) = sync_channel::<Msg>(2);
    let stdout_thread = Some(std::thread::spawn(move || {
        let mut r = BufReader::with_capacity(1 << 20, stdout);
        let mut line = String::new();
        // The header is one short line; a stream without one is not read further.
        let header = match r.by_ref().take(256).read_line(&mut line) {
            Ok(_) => parse_header(&line),
            Err(_) => None,
        };
        let Some(header) = header else {
            let _ = tx.send(Msg::End(Some(if line.is_empty() { "no data".into() } else { "no header".into() })));
            return;
        };
        if tx.send(Msg::Header(header)).is_err() {
            return;
        }
        let ([nz, ny, nx], ty) = header;
        let bytes = ny.saturating_mul(nx).saturating_mul(width(ty));
        for k in 0..nz {
            // A damaged file's shape is checked by the child, but a slice of up to 2³² voxels
            // passes that check: past 256 MiB the buffer grows as the bytes arrive instead of
            // being sized from the header up front (which is faster, hence not always).
            let complete = if bytes <= 256 << 20 {
                let mut b = vec![0u8; bytes];
                r.read_exact(&mut b).map(|()| b).ok()
            } else {
                let mut b = Vec::with_capacity(64 << 20);
                match r.by_ref().take(bytes as u64).read_to_end(&mut b) {
                    Ok(n) if n == bytes => Some(b),
                    _ => None,
                }
            };
            let Some(buf) = complete else {
                let _ = tx.send(Msg::End(Some(format!("the stream ended after {k} of {nz} z-slices"))));
                return;
            };
            if tx.send(Msg::Slice(buf)).is_err() {
                return;
            }
        }
        let _ = tx.send(Msg::End(None));
    }));
    Ok(Streaming { child, msgs, stdout_thread, stderr_thread })
}

/// Waits for the next message, within what is left of `budget`.
fn recv(s: &Streaming, budget: Duration, waited: &mut Duration) -> Option<Msg> {
    let t0 = Instant::now();
    let left = budget.saturating_sub(*waited);
    let m = match s.msgs.recv_timeout(left) {
        Ok(m) => Some(m),
        Err(RecvTimeoutError::Timeout) => None,
        Err(RecvTimeoutError::Disconnected) => Some(Msg::End(Some("the stream ended".into()))),
    };
    *waited += t0.elapsed();
    m
}

/// How `child` ended, once its stream has: it is exiting or has exited, so it gets a moment
/// (5 s), no more; `None` if it is still running then.
fn exit_status(child: &mut Child) -> Option<std::process::ExitStatus> {
    let t0 = Instant::now();
    loop {
        match child.try_wait() {
            Ok(Some(st)) => return Some(st),
            Ok(None) if t0.elapsed() < Duration::from_secs(5) => std::thread::sleep(Duration::from_millis(2)),
            _ => return None,
        }
    }
}

/// Why the stream failed: the child's clean error, or the file damaged (a crash, a timeout, a
/// malformed stream). `timed_out`: the child stopped sending within the budget.
fn failure(s: &mut Streaming, path: &Path, name: &str, budget: Duration, timed_out: bool, what: Option<String>) -> InputError {
    if timed_out {
        s.stop();
        return damaged(path, name, &crate::probe::timed_out("HDF5", budget));
    }
    let status = exit_status(&mut s.child);
    let stderr = s.stop();
    let Some(status) = status else {
        return damaged(path, name, &format!("the child process reading it stopped sending ({}) but did not exit", what.unwrap_or_default()));
    };
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = status.signal() {
            return damaged(path, name, &format!("the HDF5 library crashed reading it, {}", ChildEnd::signal_name(sig)));
        }
    }
    if let Some(e) = parse_error_record(&stderr, path) {
        return e;
    }
    let line = crate::probe::error_line(&stderr);
    damaged(
        path,
        name,
        &format!(
            "the child process reading it failed (exit {}{}){}",
            status.code().map_or("?".to_string(), |c| c.to_string()),
            what.map_or(String::new(), |w| format!(", {w}")),
            if line.is_empty() { String::new() } else { format!(": {line}") }
        ),
    )
}

/// Starts the child and waits (within `budget`, counted in `waited`) for its header.
fn start(exe: &Path, path: &Path, name: &str, budget: Duration, waited: &mut Duration) -> Result<(Streaming, Header), InputError> {
    let mut s = spawn(exe, path, name)?;
    match recv(&s, budget, waited) {
        Some(Msg::Header(h)) => Ok((s, h)),
        None => Err(failure(&mut s, path, name, budget, true, None)),
        Some(Msg::End(what)) => Err(failure(&mut s, path, name, budget, false, what)),
        Some(Msg::Slice(_)) => Err(failure(&mut s, path, name, budget, false, Some("no header".into()))),
    }
}

/// Opens dataset `name` of the HDF5 volume `path` through a child process of the executable
/// given to [`crate::probe::enable`] (`None` if it was not called: the caller reads in-process).
/// Returns the volume's shape and label type, and the running stream for [`StreamReader::new`].
pub fn open(path: &Path, name: &str) -> Option<Result<(Opened, Header), InputError>> {
    let exe = crate::probe::exe()?.to_path_buf();
    let bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    let budget = probe_timeout(bytes);
    let mut waited = Duration::ZERO;
    Some(start(&exe, path, name, budget, &mut waited).map(|(run, h)| (Opened { exe, run, budget, waited }, h)))
}

/// A stream whose header has been read ([`open`]).
pub struct Opened {
    exe: PathBuf,
    run: Streaming,
    budget: Duration,
    waited: Duration,
}

/// An HDF5 label volume's z-slices from a child process ([`open`]).
pub struct StreamReader<T: Label> {
    path: PathBuf,
    name: String,
    exe: PathBuf,
    header: Header,
    run: Option<Streaming>,
    next: usize,
    /// How long one pass may wait for the child in all: [`probe_timeout`] of the file's size.
    /// Only the waits count, not the time the extraction spends on the slices.
    budget: Duration,
    waited: Duration,
    _t: std::marker::PhantomData<T>,
}

impl<T: Label> StreamReader<T> {
    /// The reader of an opened stream; `T` must be the header's label type.
    pub fn new(path: &Path, name: &str, opened: Opened, header: Header) -> Self {
        debug_assert_eq!(std::mem::size_of::<T>(), width(header.1), "the reader's type is the header's");
        let Opened { exe, run, budget, waited } = opened;
        StreamReader { path: path.to_path_buf(), name: name.to_string(), exe, header, run: Some(run), next: 0, budget, waited, _t: Default::default() }
    }

    fn decode(&self, bytes: &[u8]) -> Vec<T> {
        // `T` has the header's width ([`StreamReader::new`]), and the stream is in this
        // machine's byte order (the child is this executable, on this machine).
        bytemuck::pod_collect_to_vec(bytes)
    }
}

impl<T: Label> SliceReader<T> for StreamReader<T> {
    fn shape(&self) -> [usize; 3] {
        self.header.0
    }
    fn file(&self) -> &Path {
        &self.path
    }
    fn next_slice(&mut self) -> Result<Option<Vec<T>>, InputError> {
        let Some(run) = self.run.as_mut() else { return Ok(None) };
        let nz = self.header.0[0];
        let m = recv(run, self.budget, &mut self.waited);
        if let Some(Msg::Slice(b)) = &m {
            if self.next < nz {
                self.next += 1;
                return Ok(Some(self.decode(b)));
            }
        }
        // The stream is over, well or not: this pass's child is done with.
        let mut r = self.run.take().expect("running");
        let (path, name, budget) = (&self.path, &self.name, self.budget);
        match m {
            // The child has sent everything; it must also have finished well.
            Some(Msg::End(None)) if self.next == nz => {
                if exit_status(&mut r.child).is_some_and(|s| s.success()) {
                    r.stop();
                    return Ok(None);
                }
                Err(failure(&mut r, path, name, budget, false, None))
            }
            None => Err(failure(&mut r, path, name, budget, true, None)),
            Some(Msg::End(what)) => Err(failure(&mut r, path, name, budget, false, what)),
            Some(_) => Err(failure(&mut r, path, name, budget, false, Some("a malformed stream".into()))),
        }
    }
    fn rewind(&mut self) -> Result<(), InputError> {
        if let Some(mut r) = self.run.take() {
            r.stop();
        }
        self.next = 0;
        self.waited = Duration::ZERO;
        let (s, h) = start(&self.exe, &self.path, &self.name, self.budget, &mut self.waited)?;
        if h != self.header {
            return Err(damaged(&self.path, &self.name, &format!("it changed while it was read (shape and type {:?}, then {:?})", self.header, h)));
        }
        self.run = Some(s);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_and_error_records_round_trip() {
        let h = ([3, 4, 5], LabelType::U16);
        assert_eq!(parse_header(&format!("{STREAM_MAGIC} 3 4 5 u16\n")), Some(h));
        assert_eq!(parse_header("grainforce-labels-2 3 4 5 u16\n"), None);
        assert_eq!(parse_header(&format!("{STREAM_MAGIC} 3 4 u16\n")), None);
        let e = InputError::new(InputErrorKind::Reference, "v.h5", "no dataset '/x'\tin the file").in_column("/x");
        let text = format!("some noise\n{}\nerror: v.h5: …\n", error_record(&e));
        let back = parse_error_record(&text, Path::new("v.h5")).unwrap();
        assert_eq!((back.kind, back.column.as_deref(), back.message.as_str()), (InputErrorKind::Reference, Some("/x"), "no dataset '/x' in the file"));
        assert!(parse_error_record("error: something else", Path::new("v.h5")).is_none());
    }
}
