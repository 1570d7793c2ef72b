//! The driver of the bridge: a Zenoh session joined from outside (a client of the hub,
//! as `ros2 bag record` joins a graph), every key under the prefix fed to the
//! [`Bridge`], and its output logged to Foxglove channels, which an MCAP file and a
//! WebSocket live view subscribe to. One run can feed both.

use std::collections::{BTreeMap, HashMap};
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, mpsc};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use foxglove::messages::{FrameTransforms, Log};
use foxglove::{
    Channel, Context, McapWriterHandle, PartialMetadata, RawChannel, Schema, WebSocketServerHandle,
};
use serde::{Deserialize, Serialize};
use thiserror::Error;
use zenoh::Wait;
use zenoh_driver::session::{Role, ZenohArgs};

use crate::bridge::{
    Bridge, EVENTS_TOPIC, Level, Output, TF_TOPIC, TRACKING_TOPIC_PREFIX, Tally, Tracking,
    URDF_TOPIC,
};
use crate::catalog::ChannelSpec;
use crate::pose::{self, ArmPose};

/// Samples queued between Zenoh's callback and the writer before the callback drops
/// (and counts) them: about 10 s of a 4-joint system at 1 kHz.
const QUEUE: usize = 1 << 18;
/// How often the queue is drained.
const DRAIN_EVERY: Duration = Duration::from_millis(10);
/// The most inputs handled between two looks at the stop conditions: about 1 s of the
/// four-joint arm.
const DRAIN_BATCH: usize = 20_000;
/// Messages the live view queues per viewer before it drops the oldest (the SDK's default
/// is 1024, about 0.8 s of one joint's samples and state: a viewer or the server's task
/// descheduled that long on a loaded machine lost samples). About 1.6 s of everything
/// the four-joint arm publishes, a few MiB per viewer.
const VIEW_BACKLOG: usize = 1 << 15;
/// The URDF is republished this often, so a viewer that connects later gets it.
const URDF_EVERY: Duration = Duration::from_secs(2);

/// Why a run could not start or end well.
#[derive(Debug, Error)]
pub enum RunError {
    #[error("{path} exists: remove it or choose another name")]
    Exists { path: PathBuf },
    #[error("creating {path}: {source}")]
    Create {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("the MCAP writer: {0}")]
    Mcap(String),
    #[error("the live view on {addr}: {reason}")]
    Listen { addr: String, reason: String },
    #[error("zenoh: {0}")]
    Zenoh(String),
    #[error("the arm's URDF: {0}")]
    Urdf(#[from] pose::PoseError),
}

/// What to run.
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// How to join the system (endpoints, prefix, TLS); the session is a tool's.
    pub zenoh: ZenohArgs,
    /// The MCAP file to write (refused if it exists).
    pub mcap: Option<PathBuf>,
    /// `host:port` of the Foxglove WebSocket live view.
    pub listen: Option<(String, u16)>,
    /// Stop after this long; `None`: until stopped or the system is lost.
    pub duration_s: Option<f64>,
    /// Once samples have arrived, none for this long means the system is gone.
    pub idle_s: f64,
    /// The URDF drawn in the 3D view (and kept in the record); `None`: no arm.
    pub urdf: Option<String>,
    /// MCAP metadata records: configuration, versions, scenario.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// MCAP attachments: name, media type, bytes (the configuration file, the URDF).
    pub attachments: Vec<(String, String, Vec<u8>)>,
    /// A progress line on stderr this often.
    pub progress_every_s: Option<f64>,
    /// Set by the caller (Ctrl-C) to end the run.
    pub stop: Arc<AtomicBool>,
    /// Transforms at most this often.
    pub tf_every_s: f64,
    /// Tag of the progress lines (`record`, `view`).
    pub tag: String,
    /// How long to wait for the system's hub to answer, s.
    pub connect_within_s: f64,
    /// Set by the run once it is subscribed: from then on it misses nothing.
    pub ready: Arc<AtomicBool>,
}

impl RunOptions {
    pub fn new(zenoh: ZenohArgs) -> Self {
        Self {
            zenoh,
            mcap: None,
            listen: None,
            duration_s: None,
            idle_s: 5.0,
            urdf: None,
            metadata: BTreeMap::new(),
            attachments: Vec::new(),
            progress_every_s: Some(1.0),
            stop: Arc::new(AtomicBool::new(false)),
            tf_every_s: 0.02,
            tag: "record".to_owned(),
            ready: Arc::new(AtomicBool::new(false)),
            connect_within_s: 60.0,
        }
    }
}

/// How a run ended.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Ended {
    /// The duration asked for passed.
    Duration,
    /// The caller stopped it (Ctrl-C, the launcher).
    Stopped,
    /// Samples stopped arriving: the system went away.
    SystemLost { idle_s: f64 },
}

/// The run's summary (printed by `exo-lab record`, read by the tests).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    pub ended: Ended,
    pub duration_s: f64,
    pub tally: Tally,
    /// Samples the recorder itself dropped because its queue was full.
    pub dropped_in_recorder: u64,
    /// Channels that could not be made and metadata that could not be written.
    pub sink_errors: u64,
    pub file: Option<PathBuf>,
    pub file_bytes: Option<u64>,
    /// The live view's address, `ws://host:port`.
    pub view: Option<String>,
}

impl RunReport {
    /// The summary's lines, for a terminal.
    pub fn lines(&self) -> Vec<String> {
        let mut lines = vec![format!(
            "{} messages on {} channels in {:.1} s ({}), {} lost by sequence number, {} dropped by the recorder, {} events, {} transforms",
            self.tally.messages(),
            self.tally.channels.len(),
            self.duration_s,
            match self.ended {
                Ended::Duration => "the duration passed".to_owned(),
                Ended::Stopped => "stopped".to_owned(),
                Ended::SystemLost { idle_s } =>
                    format!("the system was lost: no sample for {idle_s} s"),
            },
            self.tally.lost(),
            self.dropped_in_recorder,
            self.tally.events,
            self.tally.transforms,
        )];
        for (topic, c) in &self.tally.channels {
            lines.push(format!(
                "  {topic}: {} messages, {} bytes, {} lost, {} out of order{}",
                c.messages,
                c.bytes,
                c.lost,
                c.out_of_order,
                if c.restarts > 0 {
                    format!(", {} restarts", c.restarts)
                } else {
                    String::new()
                }
            ));
        }
        for (key, u) in &self.tally.unreadable {
            lines.push(format!(
                "  {key}: {} unreadable samples, the last: {}",
                u.count, u.last_error
            ));
        }
        if self.sink_errors > 0 {
            lines.push(format!(
                "  {} channels or metadata records could not be written",
                self.sink_errors
            ));
        }
        if let (Some(path), Some(bytes)) = (&self.file, self.file_bytes) {
            lines.push(format!("  file {} ({bytes} bytes)", path.display()));
        }
        lines
    }
}

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| u64::try_from(d.as_nanos()).unwrap_or(u64::MAX))
        .unwrap_or(0)
}

/// The Foxglove side: channels on one context, with the file and the server on it.
struct Sinks {
    ctx: Arc<Context>,
    channels: HashMap<String, Arc<RawChannel>>,
    tracking: HashMap<String, Arc<RawChannel>>,
    tf: Channel<FrameTransforms>,
    events: Channel<Log>,
    urdf: Option<(Arc<RawChannel>, Vec<u8>)>,
    mcap: Option<McapWriterHandle<BufWriter<std::fs::File>>>,
    server: Option<WebSocketServerHandle>,
    channel_errors: u64,
}

impl Sinks {
    fn open(options: &RunOptions) -> Result<Self, RunError> {
        let ctx = Context::new();
        let mcap = match &options.mcap {
            Some(path) => Some(open_mcap(&ctx, path)?),
            None => None,
        };
        let server = match &options.listen {
            Some((host, port)) => Some(
                foxglove::WebSocketServer::new()
                    .name("rehabexos-control")
                    .message_backlog_size(VIEW_BACKLOG)
                    .context(&ctx)
                    .bind(host.clone(), *port)
                    .start_blocking()
                    .map_err(|e| RunError::Listen {
                        addr: format!("{host}:{port}"),
                        reason: e.to_string(),
                    })?,
            ),
            None => None,
        };
        let tf = ctx.channel_builder(TF_TOPIC).build::<FrameTransforms>();
        let events = ctx.channel_builder(EVENTS_TOPIC).build::<Log>();
        let urdf = match &options.urdf {
            Some(text) => {
                let schema = Schema::new(
                    "std_msgs/String",
                    "jsonschema",
                    br#"{"type":"object","properties":{"data":{"type":"string","description":"The arm's URDF"}},"required":["data"]}"#.to_vec(),
                );
                let channel = ctx
                    .channel_builder(URDF_TOPIC)
                    .message_encoding("json")
                    .schema(schema)
                    .build_raw()
                    .map_err(|e| RunError::Mcap(e.to_string()))?;
                let json = serde_json::to_vec(&serde_json::json!({ "data": text }))
                    .map_err(|e| RunError::Mcap(e.to_string()))?;
                Some((channel, json))
            }
            None => None,
        };
        if let Some(mcap) = &mcap {
            for (name, record) in &options.metadata {
                mcap.write_metadata(name, record.clone())
                    .map_err(|e| RunError::Mcap(e.to_string()))?;
            }
            for (name, media_type, data) in &options.attachments {
                mcap.attach(&foxglove::McapAttachment {
                    log_time: now_ns(),
                    create_time: now_ns(),
                    name: name.clone(),
                    media_type: media_type.clone(),
                    data: std::borrow::Cow::Borrowed(data),
                })
                .map_err(|e| RunError::Mcap(e.to_string()))?;
            }
        }
        Ok(Self {
            ctx,
            channels: HashMap::new(),
            tracking: HashMap::new(),
            tf,
            events,
            urdf,
            mcap,
            server,
            channel_errors: 0,
        })
    }

    fn add_channel(&mut self, spec: &ChannelSpec) {
        if self.channels.contains_key(&spec.topic) {
            return;
        }
        let mut builder = self
            .ctx
            .channel_builder(spec.topic.as_str())
            .message_encoding(spec.message_encoding)
            .metadata(spec.metadata.clone());
        if let Some(schema) = &spec.schema {
            builder = builder.schema(Schema::new(
                schema.name.clone(),
                schema.encoding,
                schema.data.clone(),
            ));
        }
        match builder.build_raw() {
            Ok(c) => {
                self.channels.insert(spec.topic.clone(), c);
            }
            Err(_) => self.channel_errors += 1,
        }
    }

    fn log(&mut self, output: Output) {
        match output {
            Output::Message {
                topic,
                new_channel,
                log_time_ns,
                json,
            } => {
                if let Some(spec) = new_channel {
                    self.add_channel(&spec);
                }
                if let Some(c) = self.channels.get(&topic) {
                    c.log_with_meta(
                        &json,
                        PartialMetadata {
                            log_time: Some(log_time_ns),
                        },
                    );
                }
            }
            Output::Transforms {
                transforms,
                log_time_ns,
            } => {
                self.tf.log_with_meta(
                    &pose::to_foxglove(&transforms, log_time_ns),
                    PartialMetadata {
                        log_time: Some(log_time_ns),
                    },
                );
            }
            Output::Tracking {
                joint,
                tracking,
                log_time_ns,
            } => {
                if !self.tracking.contains_key(&joint) {
                    let schema = Schema::new(
                        "rehabexos.Tracking",
                        "jsonschema",
                        crate::catalog::schema_json::<Tracking>(),
                    );
                    match self
                        .ctx
                        .channel_builder(format!("{TRACKING_TOPIC_PREFIX}{joint}"))
                        .message_encoding("json")
                        .schema(schema)
                        .build_raw()
                    {
                        Ok(c) => {
                            self.tracking.insert(joint.clone(), c);
                        }
                        Err(_) => self.channel_errors += 1,
                    }
                }
                if let (Some(c), Ok(json)) =
                    (self.tracking.get(&joint), serde_json::to_vec(&tracking))
                {
                    c.log_with_meta(
                        &json,
                        PartialMetadata {
                            log_time: Some(log_time_ns),
                        },
                    );
                }
            }
            Output::Event(e) => {
                use foxglove::messages::log::Level as L;
                let level = match e.level {
                    Level::Info => L::Info,
                    Level::Warning => L::Warning,
                    Level::Error => L::Error,
                };
                self.events.log_with_meta(
                    &Log {
                        timestamp: Some(pose::timestamp(e.time_ns)),
                        level: level as i32,
                        message: e.text,
                        name: e.source,
                        file: String::new(),
                        line: 0,
                    },
                    PartialMetadata {
                        log_time: Some(e.time_ns),
                    },
                );
            }
        }
    }

    fn write_metadata(&mut self, name: &str, record: BTreeMap<String, String>) {
        if let Some(mcap) = &self.mcap
            && mcap.write_metadata(name, record).is_err()
        {
            self.channel_errors += 1;
        }
    }

    fn flush(&self) -> Result<(), RunError> {
        match &self.mcap {
            Some(mcap) => mcap
                .flush()
                .map_err(|e| RunError::Mcap(format!("writing the file: {e}"))),
            None => Ok(()),
        }
    }

    fn log_urdf(&self, time_ns: u64) {
        if let Some((channel, json)) = &self.urdf {
            channel.log_with_meta(
                json,
                PartialMetadata {
                    log_time: Some(time_ns),
                },
            );
        }
    }

    fn close(self) -> Result<(), RunError> {
        if let Some(server) = self.server {
            // Dropping the shutdown handle lets it finish on its own.
            drop(server.stop());
        }
        if let Some(mcap) = self.mcap {
            mcap.close().map_err(|e| RunError::Mcap(e.to_string()))?;
        }
        Ok(())
    }
}

fn open_mcap(
    ctx: &Arc<Context>,
    path: &Path,
) -> Result<McapWriterHandle<BufWriter<std::fs::File>>, RunError> {
    let file = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(path)
        .map_err(|source| {
            if source.kind() == std::io::ErrorKind::AlreadyExists {
                RunError::Exists {
                    path: path.to_owned(),
                }
            } else {
                RunError::Create {
                    path: path.to_owned(),
                    source,
                }
            }
        })?;
    // lz4: a record is mostly JSON, which compresses about fivefold at little CPU.
    let write_options = foxglove::McapWriteOptions::new().compression(Some(mcap::Compression::Lz4));
    foxglove::McapWriter::with_options(write_options)
        .context(ctx)
        .create(BufWriter::new(file))
        .map_err(|e| RunError::Mcap(e.to_string()))
}

enum Input {
    Sample {
        key: String,
        payload: Vec<u8>,
        at_ns: u64,
    },
    Liveliness {
        key: String,
        alive: bool,
        at_ns: u64,
    },
    /// The plant's info document, asked for when its token appears.
    PlantInfo(Box<protocol::status::plant::PlantInfo>),
}

/// The plant's run as MCAP metadata: scenario, seed, period, pacing.
fn plant_metadata(info: &protocol::status::plant::PlantInfo) -> BTreeMap<String, String> {
    BTreeMap::from([
        ("scenario".to_owned(), info.scenario.clone()),
        ("description".to_owned(), info.description.clone()),
        ("seed".to_owned(), info.seed.to_string()),
        ("period_s".to_owned(), info.period_s.to_string()),
        ("duration_s".to_owned(), info.duration_s.to_string()),
        ("pacing".to_owned(), format!("{:?}", info.mode)),
        ("joints".to_owned(), info.joints.join(" ")),
    ])
}

/// Runs the bridge until the duration passes, `options.stop` is set, or the system is
/// lost; the file is closed valid in every case.
pub fn run(options: &RunOptions) -> Result<RunReport, RunError> {
    let arm = options
        .urdf
        .as_deref()
        .map(ArmPose::from_urdf_str)
        .transpose()?;
    let keys = options
        .zenoh
        .keys()
        .map_err(|e| RunError::Zenoh(e.to_string()))?;
    let mut with_run = options.clone();
    with_run
        .metadata
        .entry(crate::file::RUN_METADATA.to_owned())
        .or_default()
        .extend([
            ("prefix".to_owned(), keys.prefix().to_owned()),
            (
                "recorder".to_owned(),
                format!("foxglove-bridge {}", env!("CARGO_PKG_VERSION")),
            ),
            ("started_unix_ns".to_owned(), now_ns().to_string()),
            ("endpoints".to_owned(), options.zenoh.connect.join(" ")),
        ]);
    // A recorder may start before the system it records: it waits for the hub.
    let give_up = Instant::now() + Duration::from_secs_f64(options.connect_within_s);
    let mut said = false;
    let session = loop {
        match options.zenoh.open(Role::Tool) {
            Ok(s) => break s,
            Err(e) if Instant::now() >= give_up || options.stop.load(Ordering::Relaxed) => {
                return Err(RunError::Zenoh(e.to_string()));
            }
            Err(e) => {
                if !said {
                    eprintln!("[{}] waiting for the system: {e}", options.tag);
                    said = true;
                }
                std::thread::sleep(Duration::from_millis(500));
            }
        }
    };
    // The file last: a run that cannot start leaves none behind.
    let mut sinks = match Sinks::open(&with_run) {
        Ok(sinks) => sinks,
        Err(e) => {
            zenoh_driver::session::close_within(session, Duration::from_secs(2), &options.tag);
            return Err(e);
        }
    };
    let view = sinks.server.as_ref().map(|s| {
        format!(
            "ws://{}:{}",
            options
                .listen
                .as_ref()
                .map_or("127.0.0.1", |l| l.0.as_str()),
            s.port()
        )
    });
    let (tx, rx) = mpsc::sync_channel::<Input>(QUEUE);
    let dropped = Arc::new(AtomicU64::new(0));
    let subscriber = {
        let tx = tx.clone();
        let dropped = Arc::clone(&dropped);
        session
            .declare_subscriber(format!("{}/**", keys.prefix()))
            .callback(move |sample| {
                // A delete carries no message: nothing to record.
                if sample.kind() == zenoh::sample::SampleKind::Delete {
                    return;
                }
                let input = Input::Sample {
                    key: sample.key_expr().as_str().to_owned(),
                    payload: sample.payload().to_bytes().into_owned(),
                    at_ns: now_ns(),
                };
                if tx.try_send(input).is_err() {
                    dropped.fetch_add(1, Ordering::Relaxed);
                }
            })
            .wait()
            .map_err(|e| RunError::Zenoh(format!("subscribing to {}/**: {e}", keys.prefix())))?
    };
    let alive = {
        let tx = tx.clone();
        let asker = session.clone();
        let info_key = keys.plant_info();
        let plant_token = format!("{}/alive/{}", keys.prefix(), protocol::keys::PLANT_PROCESS);
        let asked = Arc::new(AtomicBool::new(false));
        session
            .liveliness()
            .declare_subscriber(format!("{}/alive/**", keys.prefix()))
            .history(true)
            .callback(move |sample| {
                let key = sample.key_expr().as_str().to_owned();
                let alive = sample.kind() == zenoh::sample::SampleKind::Put;
                // The plant's own account of its run, once: asked off Zenoh's thread.
                if alive && key == plant_token && !asked.swap(true, Ordering::Relaxed) {
                    let (session, info_key, tx) = (asker.clone(), info_key.clone(), tx.clone());
                    std::thread::spawn(move || {
                        let answer = zenoh_driver::session::ask_json(
                            &session,
                            &info_key,
                            None,
                            Duration::from_secs(5),
                            Duration::from_secs(1),
                            "the plant",
                        );
                        if let Ok(info) = answer.map(serde_json::from_value) {
                            match info {
                                Ok(info) => {
                                    let _ = tx.try_send(Input::PlantInfo(Box::new(info)));
                                }
                                Err(e) => eprintln!("[record] the plant's info does not read: {e}"),
                            }
                        }
                    });
                }
                let _ = tx.try_send(Input::Liveliness {
                    key,
                    alive,
                    at_ns: now_ns(),
                });
            })
            .wait()
            .map_err(|e| RunError::Zenoh(format!("subscribing to the liveliness tokens: {e}")))?
    };
    drop(tx);
    options.ready.store(true, Ordering::Relaxed);
    eprintln!("[{}] subscribed to {}/**", options.tag, keys.prefix());

    let mut bridge = Bridge::new(arm, (options.tf_every_s * 1e9) as u64);
    let started = Instant::now();
    let mut last_sample: Option<Instant> = None;
    let mut next_progress = options
        .progress_every_s
        .map(|s| started + Duration::from_secs_f64(s));
    let mut next_urdf = started;
    let mut out = Vec::new();
    let ended = loop {
        if options.stop.load(Ordering::Relaxed) {
            break Ended::Stopped;
        }
        if options
            .duration_s
            .is_some_and(|d| started.elapsed().as_secs_f64() >= d)
        {
            break Ended::Duration;
        }
        if let Some(last) = last_sample
            && last.elapsed().as_secs_f64() >= options.idle_s
        {
            break Ended::SystemLost {
                idle_s: options.idle_s,
            };
        }
        let now = Instant::now();
        if now >= next_urdf {
            sinks.log_urdf(now_ns());
            // A full disk shows now, not only when the file is closed.
            sinks.flush()?;
            next_urdf = now + URDF_EVERY;
        }
        if let Some(at) = next_progress
            && now >= at
        {
            next_progress = options
                .progress_every_s
                .map(|s| at + Duration::from_secs_f64(s));
            let t = bridge.tally();
            eprintln!(
                "[{}] {:.0} s: {} messages on {} channels, {} lost, {} dropped by the recorder, {} events",
                options.tag,
                started.elapsed().as_secs_f64(),
                t.messages(),
                t.channels.len(),
                t.lost(),
                dropped.load(Ordering::Relaxed),
                t.events
            );
        }
        // Drained in batches: a sleeping reader costs Zenoh's callback no wake-up per
        // sample (about 20 000 a second for four joints at 1 kHz).
        std::thread::sleep(DRAIN_EVERY);
        // At most a bounded batch per pass, so a recorder that is behind still sees
        // Ctrl-C, the duration and the idle time.
        for _ in 0..DRAIN_BATCH {
            match rx.try_recv() {
                Ok(Input::Sample {
                    key,
                    payload,
                    at_ns,
                }) => {
                    last_sample = Some(Instant::now());
                    bridge.on_sample(&key, &payload, at_ns, &mut out);
                }
                Ok(Input::Liveliness { key, alive, at_ns }) => {
                    bridge.on_liveliness(&key, alive, at_ns, &mut out);
                }
                Ok(Input::PlantInfo(info)) => sinks.write_metadata("plant", plant_metadata(&info)),
                Err(mpsc::TryRecvError::Empty) => break,
                Err(mpsc::TryRecvError::Disconnected) => break,
            }
            for o in out.drain(..) {
                sinks.log(o);
            }
        }
    };
    // What is still queued belongs to the record.
    drop(subscriber);
    drop(alive);
    while let Ok(input) = rx.try_recv() {
        match input {
            Input::Sample {
                key,
                payload,
                at_ns,
            } => bridge.on_sample(&key, &payload, at_ns, &mut out),
            Input::Liveliness { key, alive, at_ns } => {
                bridge.on_liveliness(&key, alive, at_ns, &mut out)
            }
            Input::PlantInfo(info) => sinks.write_metadata("plant", plant_metadata(&info)),
        }
        for o in out.drain(..) {
            sinks.log(o);
        }
    }
    zenoh_driver::session::close_within(session, Duration::from_secs(2), &options.tag);
    let sink_errors = sinks.channel_errors;
    sinks.close()?;
    let file_bytes = options
        .mcap
        .as_ref()
        .and_then(|p| std::fs::metadata(p).ok())
        .map(|m| m.len());
    Ok(RunReport {
        ended,
        duration_s: started.elapsed().as_secs_f64(),
        tally: bridge.tally().clone(),
        dropped_in_recorder: dropped.load(Ordering::Relaxed),
        sink_errors,
        file: options.mcap.clone(),
        file_bytes,
        view,
    })
}
