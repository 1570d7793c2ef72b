//! The black box in the agent process: its flags, the control thread's side ([`Shell`]:
//! hands the node's finished dumps over and takes the buffers back, never blocks) and the
//! named writer thread that encodes and writes the files: the part of the black box that
//! does I/O, kept out of the library (the node records into its [`Recorder`]).

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{Receiver, RecvTimeoutError, SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use anyhow::Context;
use joint_agent::blackbox;
use protocol::JointId;
use protocol::status::agent::{DumpFailed, DumpOutcome, DumpWritten, json_text};
use zenoh::Wait;
use zenoh::query::Query;
use zenoh_driver::qos::json_encoding;
use zenoh_driver::runner::QueryHandler;

use joint_agent::blackbox::format::{Identity, encode_dump};
use joint_agent::blackbox::{
    DEFAULT_WINDOW_S, Dump, DumpBuffer, DumpReason, Recorder, RecorderError,
};

/// The black box's flags of `joint-agent run`.
#[derive(Debug, Clone, clap::Args)]
pub struct BlackboxArgs {
    /// Seconds of full-rate history the black box keeps (0: no black box).
    #[arg(long = "blackbox-s", value_name = "S", default_value_t = DEFAULT_WINDOW_S)]
    pub window_s: f64,
    /// Where dumps are written [default: <temp dir>/rehabexos-blackbox; give a
    /// persistent directory on a real rig].
    #[arg(long = "blackbox-dir", value_name = "DIR")]
    pub dir: Option<PathBuf>,
    /// At most this many fault dumps per run (one per fault episode); operator requests
    /// are not counted.
    #[arg(long = "blackbox-max-dumps", value_name = "N", default_value_t = 8)]
    pub max_fault_dumps: u32,
}

impl BlackboxArgs {
    pub fn dir(&self) -> PathBuf {
        self.dir
            .clone()
            .unwrap_or_else(|| std::env::temp_dir().join("rehabexos-blackbox"))
    }
}

/// The control thread's side of the hand-off (no allocation, no blocking).
#[derive(Debug)]
pub struct Shell {
    dumps: SyncSender<Dump>,
    buffers: Receiver<DumpBuffer>,
    requests: Arc<AtomicU64>,
}

impl Shell {
    /// Once per loop: takes requests and returned buffers, progresses a dump of
    /// `recorder`, hands a finished one to the writer.
    pub fn service(&mut self, recorder: &mut Recorder) {
        if let Ok(buffer) = self.buffers.try_recv() {
            recorder.give_back(buffer);
        }
        if self.requests.swap(0, Ordering::Relaxed) > 0 {
            recorder.request();
        }
        if let Some(dump) = recorder.poll() {
            match self.dumps.try_send(dump) {
                Ok(()) => {}
                // The writer holds the only other buffer, so this cannot be full; if the
                // writer is gone, keep the buffer.
                Err(TrySendError::Full(dump) | TrySendError::Disconnected(dump)) => {
                    recorder.give_back(dump.into_buffer());
                }
            }
        }
    }

    /// At exit: finishes a dump in progress (waiting up to `timeout` for the writer to
    /// return its buffer).
    pub fn finish(&mut self, recorder: &mut Recorder, timeout: Duration) {
        let give_up = Instant::now() + timeout;
        while recorder.busy() && Instant::now() < give_up {
            self.service(recorder);
            if recorder.busy() {
                std::thread::sleep(Duration::from_millis(1));
            }
        }
    }
}

/// The writer thread's handles.
#[derive(Debug)]
pub struct Writer {
    pub thread: JoinHandle<()>,
    /// Outcomes of request dumps (for the query that asked).
    pub request_outcomes: Receiver<DumpOutcome>,
    /// Count a request here; the control thread picks it up.
    pub requests: Arc<AtomicU64>,
}

/// Builds the recorder for `rate_hz` and starts the writer thread. `None` when
/// `--blackbox-s 0`.
pub fn start(
    args: &BlackboxArgs,
    rate_hz: f64,
    identity: Identity,
) -> Result<Option<(Recorder, Shell, Writer)>, StartError> {
    if args.window_s == 0.0 {
        return Ok(None);
    }
    let recorder = Recorder::new(args.window_s, rate_hz, args.max_fault_dumps)?;
    let identity = Identity {
        capacity_records: recorder.capacity() as u64,
        ..identity
    };
    let dir = args.dir();
    std::fs::create_dir_all(&dir).map_err(|source| StartError::Dir {
        dir: dir.clone(),
        source,
    })?;
    let (dump_tx, dump_rx) = sync_channel::<Dump>(1);
    let (buffer_tx, buffer_rx) = sync_channel::<DumpBuffer>(1);
    let (outcome_tx, outcome_rx) = sync_channel::<DumpOutcome>(4);
    let requests = Arc::new(AtomicU64::new(0));
    let joint = identity.joint;
    let thread = std::thread::Builder::new()
        .name(format!("blackbox-{joint}"))
        .spawn(move || write_loop(&dir, &identity, &dump_rx, &buffer_tx, &outcome_tx))
        .map_err(StartError::Thread)?;
    Ok(Some((
        recorder,
        Shell {
            dumps: dump_tx,
            buffers: buffer_rx,
            requests: Arc::clone(&requests),
        },
        Writer {
            thread,
            request_outcomes: outcome_rx,
            requests,
        },
    )))
}

/// Why the black box did not start.
#[derive(Debug, thiserror::Error)]
pub enum StartError {
    #[error(transparent)]
    Size(#[from] RecorderError),
    #[error("creating the black-box directory {dir:?}")]
    Dir {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("starting the black-box writer thread")]
    Thread(#[source] std::io::Error),
}

fn unix_ns() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
}

/// Writes one dump; returns what to tell about it.
pub fn write_dump(dir: &Path, identity: &Identity, dump: &Dump, serial: u64) -> DumpOutcome {
    let started = Instant::now();
    let now = unix_ns();
    let name = format!(
        "blackbox-{}-{}-{serial:03}-{}.rxbb",
        identity.joint,
        now / 1_000_000,
        dump.reason.name()
    );
    let path = dir.join(name);
    let faults: Vec<&str> = match dump.reason {
        DumpReason::Fault(f) => f.names().collect(),
        DumpReason::Request => Vec::new(),
    };
    let identity = Identity {
        trigger_faults: faults.iter().map(|s| (*s).to_owned()).collect(),
        ..identity.clone()
    };
    let result = encode_dump(dump, &identity, now)
        .map_err(|e| e.to_string())
        .and_then(|bytes| {
            let tmp = path.with_extension("rxbb.part");
            std::fs::write(&tmp, &bytes)
                .and_then(|()| std::fs::rename(&tmp, &path))
                .map(|()| bytes.len())
                .map_err(|e| format!("writing {}: {e}", path.display()))
        });
    let write_ms = started.elapsed().as_secs_f64() * 1e3;
    let records = dump.end - dump.start;
    match result {
        Ok(bytes) => DumpOutcome::Written(DumpWritten {
            joint: identity.joint,
            file: path,
            reason: dump.reason.name().to_owned(),
            trigger_faults: identity.trigger_faults,
            records,
            first_index: dump.start,
            trigger_index: dump.trigger_index,
            checkpoints: dump.checkpoints().len() as u64,
            bytes: bytes as u64,
            write_ms,
        }),
        Err(error) => DumpOutcome::Failed(DumpFailed {
            error,
            joint: Some(identity.joint),
            reason: Some(dump.reason.name().to_owned()),
        }),
    }
}

fn write_loop(
    dir: &Path,
    identity: &Identity,
    dumps: &Receiver<Dump>,
    buffers: &SyncSender<DumpBuffer>,
    outcomes: &SyncSender<DumpOutcome>,
) {
    let mut serial = 0;
    // Ends when the control thread drops its sender.
    while let Ok(dump) = dumps.recv() {
        serial += 1;
        let outcome = write_dump(dir, identity, &dump, serial);
        eprintln!(
            "joint-agent {}: black box: {}",
            identity.joint,
            outcome_text(&outcome)
        );
        if dump.reason == DumpReason::Request {
            // Nobody waiting (the query timed out): fine.
            let _ = outcomes.try_send(outcome);
        }
        if buffers.send(dump.into_buffer()).is_err() {
            return;
        }
    }
}

/// The outcome as the agent answers and logs it (keys sorted). A file name that is not
/// UTF-8 (under a `--blackbox-dir` that is not) has no JSON form: then it says so.
pub fn outcome_text(outcome: &DumpOutcome) -> String {
    json_text(outcome).unwrap_or_else(|e| {
        let failed = DumpOutcome::failed(format!("the dump's outcome has no JSON form: {e}"));
        json_text(&failed)
            .unwrap_or_else(|_| r#"{"error":"the dump's outcome has no JSON form"}"#.to_owned())
    })
}

/// Waits for the outcome of a request dump (the query thread's side).
pub fn wait_outcome(outcomes: &Receiver<DumpOutcome>, timeout: Duration) -> DumpOutcome {
    match outcomes.recv_timeout(timeout) {
        Ok(outcome) => outcome,
        Err(RecvTimeoutError::Timeout) => {
            DumpOutcome::failed(format!("no dump written within {} ms", timeout.as_millis()))
        }
        Err(RecvTimeoutError::Disconnected) => {
            DumpOutcome::failed("the black box has stopped".to_owned())
        }
    }
}

/// The black box's threads, joined at exit.
pub struct BlackboxThreads {
    pub writer: Writer,
    pub query_thread: std::thread::JoinHandle<()>,
}

/// Starts the recorder, its writer thread and the thread that answers `<joint>/blackbox`
/// (it counts each query the returned handler hands it as a request and answers with the
/// dump's outcome).
pub fn start_with_query(
    args: &crate::cli::RunArgs,
    keys: &protocol::Keys,
    joint: JointId,
    actuator: &protocol::ActuatorConfig,
    params: &joint_agent::AgentParams,
    done: &Arc<AtomicBool>,
) -> anyhow::Result<Option<(Recorder, Shell, BlackboxThreads, QueryHandler)>> {
    let identity = blackbox::format::Identity {
        joint,
        agent_version: env!("CARGO_PKG_VERSION").to_owned(),
        actuator: actuator.clone(),
        params: blackbox::format::ReplayParams::of(params),
        capacity_records: 0,
        trigger_faults: Vec::new(),
    };
    let Some((recorder, shell, writer)) =
        start(&args.blackbox, 1.0 / params.period_s, identity).context("starting the black box")?
    else {
        eprintln!("joint-agent {joint}: black box off (--blackbox-s 0)");
        return Ok(None);
    };
    eprintln!(
        "joint-agent {joint}: black box: {} records ({} s at {:.0} Hz, {} per period), {:.1} MiB, dumps to {}",
        recorder.capacity(),
        args.blackbox.window_s,
        1.0 / params.period_s,
        blackbox::RECORDS_PER_PERIOD,
        recorder.memory_bytes() as f64 / (1024.0 * 1024.0),
        args.blackbox.dir().display()
    );
    let key = keys.blackbox(joint);
    let (query_tx, queries) = sync_channel::<Query>(4);
    let handler = QueryHandler(Arc::new(move |query| {
        if query_tx.try_send(query).is_err() {
            eprintln!("joint-agent {joint}: black-box query dropped: too many waiting");
        }
    }));
    let requests = Arc::clone(&writer.requests);
    let outcomes = writer.request_outcomes;
    let writer = Writer {
        request_outcomes: sync_channel(1).1,
        ..writer
    };
    let done = Arc::clone(done);
    let query_thread = std::thread::Builder::new()
        .name(format!("blackbox-query-{joint}"))
        .spawn(move || {
            while !done.load(Ordering::Relaxed) {
                match queries.recv_timeout(Duration::from_millis(100)) {
                    Ok(query) => {
                        requests.fetch_add(1, Ordering::Relaxed);
                        let answer = wait_outcome(&outcomes, Duration::from_secs(5));
                        // A failed reply only affects the tool that asked.
                        let _ = query
                            .reply(key.clone(), outcome_text(&answer))
                            .encoding(json_encoding())
                            .wait();
                    }
                    Err(RecvTimeoutError::Timeout) => {}
                    Err(RecvTimeoutError::Disconnected) => return,
                }
            }
        })
        .context("starting the black-box query thread")?;
    Ok(Some((
        recorder,
        shell,
        BlackboxThreads {
            writer,
            query_thread,
        },
        handler,
    )))
}
