//! A fault-injecting TCP relay for the network-fault tests: the kernel here has no netem
//! queueing discipline, so one-way delay, jitter, loss and partitions between two
//! processes are made by putting this relay between them (the process connects to the
//! relay's listen address instead of its peer's).
//!
//! What the faults mean on a TCP stream (the project's only transport):
//! - **delay** and **jitter**: every chunk read from one side is written to the other
//!   `delay + U(0, jitter)` after it was read, but never before the chunk before it (a
//!   byte stream cannot reorder), so jitter shows as bunching, as it does on a real link.
//! - **loss**: TCP hides a lost segment by retransmitting it; what the application sees
//!   is the stream stalling until the retransmission arrives (at least Linux's 200 ms
//!   minimum RTO), with everything behind it held too (head-of-line blocking). So a chunk
//!   is "lost" with probability `loss`, and then it and every later chunk are held for
//!   `loss_stall` more. Dropping bytes would corrupt the stream, which TCP never does.
//! - **partition**: nothing is forwarded while it lasts (chunks are held, as a kernel
//!   holds unacknowledged data on a link that is down); at the end of the partition the
//!   held chunks go out. `close` instead drops every connection (a peer that gave up).
//!
//! [`Schedule`] is the pure part (time and randomness passed in, unit-tested); [`Relay`]
//! runs it on tokio, one reader and one writer task per direction of each connection.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};

use crate::faults::SeededRng;

/// The faults in force, changeable while the relay runs.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct Impairment {
    /// Fixed one-way delay.
    pub delay: Duration,
    /// Extra delay, uniform in `[0, jitter)`.
    pub jitter: Duration,
    /// Probability that a chunk is lost (and retransmitted: see the module docs).
    pub loss: f64,
    /// How long a loss stalls the stream.
    pub loss_stall: Duration,
    /// Nothing is forwarded while set.
    pub partitioned: bool,
}

/// Linux's minimum TCP retransmission timeout: what one lost segment costs at least.
pub const LINUX_MIN_RTO: Duration = Duration::from_millis(200);

/// When each chunk of one direction goes out. Times are offsets from the relay's start.
#[derive(Debug, Clone)]
pub struct Schedule {
    rng: SeededRng,
    /// When the previous chunk goes out (order is kept).
    last_release: Duration,
    /// The stream is held until then (a loss's retransmission).
    stalled_until: Duration,
    pub losses: u64,
}

impl Schedule {
    pub fn new(seed: u64) -> Self {
        Self {
            rng: SeededRng::new(seed),
            last_release: Duration::ZERO,
            stalled_until: Duration::ZERO,
            losses: 0,
        }
    }

    /// When a chunk read at `now` is to be written, under `imp` (not partitioned: a
    /// partition is the writer holding everything, see [`Relay`]).
    pub fn release_at(&mut self, now: Duration, imp: &Impairment) -> Duration {
        let jitter = if imp.jitter.is_zero() {
            Duration::ZERO
        } else {
            imp.jitter.mul_f64(self.rng.uniform(0.0, 1.0))
        };
        let mut at = now + imp.delay + jitter;
        if imp.loss > 0.0 && self.rng.uniform(0.0, 1.0) < imp.loss {
            self.losses += 1;
            self.stalled_until = self.stalled_until.max(at + imp.loss_stall);
        }
        at = at.max(self.stalled_until).max(self.last_release);
        self.last_release = at;
        at
    }
}

/// Applies one control line of `exo-lab relay` to `current`: space-separated
/// `key=value` pairs, keys `delay_ms`, `jitter_ms`, `loss` (0..1), `stall_ms`,
/// `partitioned` (0/1, true/false); `clear` resets every fault. Unknown keys and bad
/// values are errors naming them.
pub fn parse_control(line: &str, current: Impairment) -> Result<Impairment, String> {
    let mut imp = current;
    for word in line.split_whitespace() {
        if word == "clear" {
            imp = Impairment::default();
            continue;
        }
        let (key, value) = word
            .split_once('=')
            .ok_or_else(|| format!("{word:?}: expected key=value"))?;
        let number = || -> Result<f64, String> {
            value
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite() && *v >= 0.0)
                .ok_or_else(|| format!("{key}: {value:?} is not a non-negative number"))
        };
        match key {
            "delay_ms" => imp.delay = Duration::from_secs_f64(number()? / 1e3),
            "jitter_ms" => imp.jitter = Duration::from_secs_f64(number()? / 1e3),
            "stall_ms" => imp.loss_stall = Duration::from_secs_f64(number()? / 1e3),
            "loss" => {
                let p = number()?;
                if p > 1.0 {
                    return Err(format!("loss: {p} is not a probability"));
                }
                imp.loss = p;
            }
            "partitioned" => {
                imp.partitioned = match value {
                    "1" | "true" => true,
                    "0" | "false" => false,
                    _ => return Err(format!("partitioned: {value:?} is not 0/1")),
                }
            }
            _ => return Err(format!("unknown key {key:?}")),
        }
    }
    Ok(imp)
}

/// Counts of what the relay did.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct RelayStats {
    pub connections: u64,
    pub chunks: u64,
    pub bytes: u64,
    pub losses: u64,
    /// Connections dropped by [`Relay::close_all`] or an error.
    pub closed: u64,
}

/// `exo-lab relay`'s answer to one control line: `ok`, and what the line did (the
/// impairment now in force, the counts, the connections closed) or why it was refused.
/// Fields in key order, so the line reads as the `json!` answers it replaced.
#[derive(Debug, Clone, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct ControlReply {
    /// `close`: the connections were dropped.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub closed: Option<bool>,
    /// A refused line: why.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
    /// An impairment line: the faults now in force.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub impairment: Option<Impairment>,
    pub ok: bool,
    /// `stats`: the counts so far.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stats: Option<RelayStats>,
}

#[derive(Debug, Default)]
struct Shared {
    imp: Impairment,
    stats: RelayStats,
    /// Bumped by close_all: connections of an older generation end.
    generation: u64,
}

/// A running relay: listens on one address and forwards each connection to `upstream`.
/// Dropping it stops it (its runtime and every connection).
#[derive(Debug)]
pub struct Relay {
    pub listen: SocketAddr,
    shared: Arc<Mutex<Shared>>,
    runtime: Option<tokio::runtime::Runtime>,
}

impl Relay {
    /// Starts a relay on `listen` (port 0: any free one) to `upstream`.
    pub fn start(listen: SocketAddr, upstream: SocketAddr, seed: u64) -> std::io::Result<Relay> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .thread_name("relay")
            .enable_all()
            .build()?;
        let listener = runtime.block_on(TcpListener::bind(listen))?;
        let bound = listener.local_addr()?;
        let shared = Arc::new(Mutex::new(Shared::default()));
        let start = Instant::now();
        let state = Arc::clone(&shared);
        runtime.spawn(async move {
            let mut n = 0u64;
            while let Ok((inbound, _)) = listener.accept().await {
                n += 1;
                let state = Arc::clone(&state);
                tokio::spawn(async move {
                    if let Ok(outbound) = TcpStream::connect(upstream).await {
                        serve(inbound, outbound, state, start, seed.wrapping_add(n)).await;
                    }
                });
            }
        });
        Ok(Relay {
            listen: bound,
            shared,
            runtime: Some(runtime),
        })
    }

    /// Changes the faults in force (for chunks read from now on).
    pub fn set(&self, imp: Impairment) {
        if let Ok(mut s) = self.shared.lock() {
            s.imp = imp;
        }
    }

    pub fn impairment(&self) -> Impairment {
        self.shared.lock().map(|s| s.imp).unwrap_or_default()
    }

    /// Drops every open connection (new ones are still accepted).
    pub fn close_all(&self) {
        if let Ok(mut s) = self.shared.lock() {
            s.generation += 1;
        }
    }

    pub fn stats(&self) -> RelayStats {
        self.shared.lock().map(|s| s.stats).unwrap_or_default()
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        if let Some(rt) = self.runtime.take() {
            rt.shutdown_timeout(Duration::from_millis(200));
        }
    }
}

/// Both directions of one connection, until either side closes or the connection's
/// generation is closed.
async fn serve(
    inbound: TcpStream,
    outbound: TcpStream,
    shared: Arc<Mutex<Shared>>,
    start: Instant,
    seed: u64,
) {
    let _ = inbound.set_nodelay(true);
    let _ = outbound.set_nodelay(true);
    let generation = match shared.lock() {
        Ok(mut s) => {
            s.stats.connections += 1;
            s.generation
        }
        Err(_) => return,
    };
    let (in_r, in_w) = inbound.into_split();
    let (out_r, out_w) = outbound.into_split();
    let a = tokio::spawn(pump(
        in_r,
        out_w,
        Arc::clone(&shared),
        start,
        seed,
        generation,
    ));
    let b = tokio::spawn(pump(
        out_r,
        in_w,
        Arc::clone(&shared),
        start,
        seed ^ 0xffff,
        generation,
    ));
    // One direction ending ends the connection (both halves drop).
    tokio::select! {
        _ = a => {}
        _ = b => {}
    }
    if let Ok(mut s) = shared.lock() {
        s.stats.closed += 1;
    }
}

/// One direction: reads chunks, schedules each, and a writer task sends them on time.
async fn pump(
    mut from: tokio::net::tcp::OwnedReadHalf,
    mut to: tokio::net::tcp::OwnedWriteHalf,
    shared: Arc<Mutex<Shared>>,
    start: Instant,
    seed: u64,
    generation: u64,
) {
    // Bounded: a peer that is held back (partition) stops being read once this fills,
    // which is TCP's own back-pressure.
    let (tx, mut rx) = tokio::sync::mpsc::channel::<(Duration, Vec<u8>)>(1024);
    let writer_shared = Arc::clone(&shared);
    let writer = tokio::spawn(async move {
        while let Some((at, bytes)) = rx.recv().await {
            let due = start + at;
            tokio::time::sleep_until(due.into()).await;
            // Held while partitioned; ends when the connection's generation is closed.
            loop {
                let (partitioned, current) = match writer_shared.lock() {
                    Ok(s) => (s.imp.partitioned, s.generation),
                    Err(_) => return,
                };
                if current != generation {
                    return;
                }
                if !partitioned {
                    break;
                }
                tokio::time::sleep(Duration::from_millis(1)).await;
            }
            if to.write_all(&bytes).await.is_err() {
                return;
            }
        }
    });
    let mut schedule = Schedule::new(seed);
    let mut buf = vec![0u8; 64 * 1024];
    loop {
        let read = tokio::select! {
            r = from.read(&mut buf) => r,
            () = generation_closed(Arc::clone(&shared), generation) => break,
        };
        let n = match read {
            Ok(0) | Err(_) => break,
            Ok(n) => n,
        };
        let (imp, ok) = match shared.lock() {
            Ok(s) => (s.imp, s.generation == generation),
            Err(_) => break,
        };
        if !ok {
            break;
        }
        let losses_before = schedule.losses;
        let at = schedule.release_at(start.elapsed(), &imp);
        if let Ok(mut s) = shared.lock() {
            s.stats.chunks += 1;
            s.stats.bytes += n as u64;
            s.stats.losses += schedule.losses - losses_before;
        }
        if tx.send((at, buf[..n].to_vec())).await.is_err() {
            break;
        }
    }
    drop(tx);
    writer.abort();
}

/// Resolves once `close_all` has been called for `generation`.
async fn generation_closed(shared: Arc<Mutex<Shared>>, generation: u64) {
    loop {
        match shared.lock() {
            Ok(s) if s.generation == generation => {}
            _ => return,
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// `exo-lab relay` as a child process (e.g. inside a network namespace), driven by
/// control lines on its stdin; killed when dropped.
#[derive(Debug)]
pub struct RelayProcess {
    child: std::process::Child,
    stdin: Option<std::process::ChildStdin>,
    lines: std::sync::mpsc::Receiver<String>,
    /// The address it listens on, as it printed it.
    pub listen: String,
}

impl RelayProcess {
    /// Spawns `cmd` (an `exo-lab relay ...` command line) and waits (at most `timeout`)
    /// for its listen line.
    pub fn spawn(mut cmd: std::process::Command, timeout: Duration) -> Result<Self, String> {
        use std::io::BufRead;
        use std::process::Stdio;
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .map_err(|e| format!("cannot start the relay: {e}"))?;
        let stdin = child.stdin.take();
        let stdout = child.stdout.take().ok_or("the relay has no stdout")?;
        let (tx, lines) = std::sync::mpsc::channel();
        std::thread::Builder::new()
            .name("relay-stdout".into())
            .spawn(move || {
                for line in std::io::BufReader::new(stdout)
                    .lines()
                    .map_while(Result::ok)
                {
                    if tx.send(line).is_err() {
                        break;
                    }
                }
            })
            .map_err(|e| e.to_string())?;
        let mut relay = RelayProcess {
            child,
            stdin,
            lines,
            listen: String::new(),
        };
        let first = relay
            .lines
            .recv_timeout(timeout)
            .map_err(|_| String::from("the relay printed no listen line"))?;
        relay.listen = first
            .strip_prefix("relay: listening on ")
            .ok_or(format!("unexpected first line from the relay: {first}"))?
            .to_owned();
        Ok(relay)
    }

    /// Sends one control line and returns the relay's answer.
    pub fn control(&mut self, line: &str) -> Result<ControlReply, String> {
        use std::io::Write;
        let stdin = self.stdin.as_mut().ok_or("the relay's stdin is closed")?;
        writeln!(stdin, "{line}").map_err(|e| e.to_string())?;
        stdin.flush().map_err(|e| e.to_string())?;
        let answer = self
            .lines
            .recv_timeout(Duration::from_secs(5))
            .map_err(|_| format!("no answer from the relay to {line:?}"))?;
        let reply: ControlReply =
            serde_json::from_str(&answer).map_err(|e| format!("{answer}: {e}"))?;
        if reply.ok {
            Ok(reply)
        } else {
            Err(format!("the relay refused {line:?}: {answer}"))
        }
    }
}

impl Drop for RelayProcess {
    fn drop(&mut self) {
        drop(self.stdin.take());
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn a_fixed_delay_shifts_every_chunk_and_keeps_the_order() {
        let mut s = Schedule::new(1);
        let imp = Impairment {
            delay: 5 * MS,
            ..Impairment::default()
        };
        assert_eq!(s.release_at(MS, &imp), 6 * MS);
        assert_eq!(s.release_at(2 * MS, &imp), 7 * MS);
        // A chunk read "earlier" (clock quirks) never overtakes the one before.
        assert_eq!(s.release_at(MS, &imp), 7 * MS);
    }

    #[test]
    fn jitter_stays_within_its_bound_and_never_reorders() {
        let mut s = Schedule::new(7);
        let imp = Impairment {
            delay: 2 * MS,
            jitter: 3 * MS,
            ..Impairment::default()
        };
        let mut last = Duration::ZERO;
        let mut spread = (Duration::MAX, Duration::ZERO);
        for k in 0..2000u32 {
            let now = k * MS;
            let at = s.release_at(now, &imp);
            assert!(at >= last, "reordered at chunk {k}");
            assert!(at >= now + 2 * MS);
            // Bunching behind a late chunk can add at most one jitter.
            assert!(at < now + 2 * MS + 3 * MS + 3 * MS, "{at:?} for {now:?}");
            spread = (spread.0.min(at - now), spread.1.max(at - now));
            last = at;
        }
        assert!(
            spread.0 < 2 * MS + MS / 2 && spread.1 > 4 * MS,
            "{spread:?}"
        );
    }

    #[test]
    fn a_loss_stalls_the_stream_behind_it_for_the_retransmission() {
        let mut s = Schedule::new(3);
        let imp = Impairment {
            loss: 1.0,
            loss_stall: LINUX_MIN_RTO,
            ..Impairment::default()
        };
        let first = s.release_at(Duration::ZERO, &imp);
        assert_eq!(first, LINUX_MIN_RTO);
        // Lossless afterwards: what follows waits for the retransmission.
        let clean = Impairment::default();
        assert_eq!(s.release_at(10 * MS, &clean), LINUX_MIN_RTO);
        assert_eq!(s.release_at(300 * MS, &clean), 300 * MS);
        assert_eq!(s.losses, 1);
        // About the configured fraction is lost.
        let mut s = Schedule::new(5);
        let imp = Impairment {
            loss: 0.1,
            loss_stall: MS,
            ..Impairment::default()
        };
        for k in 0..10_000u32 {
            s.release_at(k * 10 * MS, &imp);
        }
        assert!((800..1200).contains(&s.losses), "{}", s.losses);
    }

    #[test]
    fn control_lines_set_the_faults_and_name_what_is_wrong() {
        let imp =
            parse_control("delay_ms=5 jitter_ms=1.5 loss=0.01", Impairment::default()).unwrap();
        assert_eq!(imp.delay, 5 * MS);
        assert_eq!(imp.jitter, Duration::from_micros(1500));
        assert_eq!(imp.loss, 0.01);
        let imp = parse_control("partitioned=1 stall_ms=200", imp).unwrap();
        assert!(imp.partitioned && imp.delay == 5 * MS && imp.loss_stall == LINUX_MIN_RTO);
        assert_eq!(parse_control("clear", imp).unwrap(), Impairment::default());
        for bad in [
            "delay=5",
            "delay_ms=-1",
            "loss=2",
            "partitioned=maybe",
            "five",
        ] {
            let err = parse_control(bad, imp).unwrap_err();
            assert!(!err.is_empty(), "{bad}");
        }
    }

    #[test]
    fn the_relay_forwards_delays_and_partitions_a_tcp_stream() {
        use std::io::{Read, Write};
        let upstream = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let up_addr = upstream.local_addr().unwrap();
        let relay = Relay::start("127.0.0.1:0".parse().unwrap(), up_addr, 1).unwrap();
        let mut client = std::net::TcpStream::connect(relay.listen).unwrap();
        client.set_nodelay(true).unwrap();
        let (mut server, _) = upstream.accept().unwrap();
        server
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        let mut buf = [0u8; 5];
        // Clean: through at once.
        client.write_all(b"hello").unwrap();
        server.read_exact(&mut buf).unwrap();
        assert_eq!(&buf, b"hello");
        // 50 ms of delay, measured one way.
        relay.set(Impairment {
            delay: 50 * MS,
            ..Impairment::default()
        });
        let sent = Instant::now();
        client.write_all(b"later").unwrap();
        server.read_exact(&mut buf).unwrap();
        let took = sent.elapsed();
        assert!(took >= 50 * MS && took < 2000 * MS, "{took:?}");
        // Partitioned: nothing arrives; healed: the held bytes do.
        relay.set(Impairment {
            partitioned: true,
            ..Impairment::default()
        });
        client.write_all(b"held!").unwrap();
        server
            .set_read_timeout(Some(Duration::from_millis(200)))
            .unwrap();
        assert!(
            server.read_exact(&mut buf).is_err(),
            "forwarded while partitioned"
        );
        relay.set(Impairment::default());
        server
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        server.read_exact(&mut buf).unwrap();
        assert_eq!(&buf, b"held!");
        // The other direction too.
        server.write_all(b"back!").unwrap();
        client
            .set_read_timeout(Some(Duration::from_secs(5)))
            .unwrap();
        client.read_exact(&mut buf).unwrap();
        assert_eq!(&buf, b"back!");
        // Closed: the client sees its connection end.
        relay.close_all();
        let mut rest = Vec::new();
        assert!(
            client.read_to_end(&mut rest).is_ok(),
            "the connection did not end"
        );
        let stats = relay.stats();
        assert_eq!(stats.connections, 1);
        assert!(stats.chunks >= 3 && stats.bytes >= 15, "{stats:?}");
    }

    /// The answers `exo-lab relay` prints (through a JSON value, keys sorted) read back
    /// as the [`ControlReply`] they were written from.
    #[test]
    fn control_replies_read_back() {
        let imp = parse_control("delay_ms=5 loss=0.5", Impairment::default()).unwrap();
        let replies = [
            ControlReply {
                ok: true,
                impairment: Some(imp),
                ..ControlReply::default()
            },
            ControlReply {
                ok: true,
                closed: Some(true),
                ..ControlReply::default()
            },
            ControlReply {
                ok: true,
                stats: Some(RelayStats {
                    chunks: 3,
                    ..RelayStats::default()
                }),
                ..ControlReply::default()
            },
            ControlReply {
                ok: false,
                error: Some("no such control".to_owned()),
                ..ControlReply::default()
            },
        ];
        for reply in replies {
            let line = serde_json::to_value(&reply).unwrap().to_string();
            assert_eq!(serde_json::from_str::<ControlReply>(&line).unwrap(), reply);
        }
        let closed = ControlReply {
            ok: true,
            closed: Some(true),
            ..ControlReply::default()
        };
        assert_eq!(
            serde_json::to_value(&closed).unwrap().to_string(),
            r#"{"closed":true,"ok":true}"#
        );
    }
}
