//! A monitor of the machine's own stalls, for the real-time tests: one thread per CPU,
//! pinned to it, that sleeps one millisecond at a time at a real-time priority above the
//! system's where that is permitted, and records every wake-up that came late, with the
//! hypervisor's steal time on that CPU (`/proc/stat`) around it. A thread at that
//! priority is late only when nothing of the system could run on its CPU either: the host
//! descheduled that virtual CPU (steal) or the kernel held it. A real-time deadline
//! missed inside such a stall is the machine's, not the system's, and a test can tell the
//! two apart (docs/findings.md: a 20 ms steal of one CPU on a shared host stopped the arm
//! in the network-fault test; a monitor on the other CPU saw nothing).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use zenoh_driver::realtime::{self, CpuList};

/// The monitor's sleep.
const SLEEP: Duration = Duration::from_millis(1);
/// Wake-ups later than this are recorded.
pub const RECORDED_FROM: Duration = Duration::from_millis(2);
/// At most this many stalls are kept (the worst are kept when there are more).
const KEPT_MAX: usize = 4096;
/// `/proc/stat` is read every this many wake-ups (and after every late one), so a
/// stall's steal is the steal since at most this many sleeps before it.
const STAT_EVERY: u32 = 10;
/// A stall's steal is read again this many wake-ups after it: the guest books a stolen
/// interval at its next scheduler tick on that CPU, which may come after the wake-up.
const STEAL_SETTLE: u32 = 20;
/// `/proc/stat` counts in USER_HZ ticks, 100 per second in Linux's ABI.
const STAT_TICK: Duration = Duration::from_millis(10);

/// One late wake-up of one CPU's monitor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stall {
    pub cpu: u32,
    /// When the sleep that overran began; the stall lies within `[at, at + 1 ms + late]`.
    pub at: Instant,
    /// How much later than its 1 ms the sleep returned.
    pub late: Duration,
    /// The host's steal of this CPU from the last reading before the sleep (at most 10
    /// wake-ups before it) to 20 wake-ups after the stall (`None` without `/proc/stat`).
    pub steal: Option<Duration>,
}

impl std::fmt::Display for Stall {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{:.1} ms on CPU {}",
            self.late.as_secs_f64() * 1e3,
            self.cpu
        )?;
        if let Some(steal) = self.steal {
            write!(
                f,
                " (the host's steal of it meanwhile: {:.0} ms)",
                steal.as_secs_f64() * 1e3
            )?;
        }
        Ok(())
    }
}

/// The stalls seen so far: the pure part of the monitor.
#[derive(Debug, Default)]
pub struct StallLog {
    stalls: Vec<Stall>,
    dropped: u64,
}

impl StallLog {
    /// Records `stall`; beyond [`KEPT_MAX`] the mildest stall goes.
    pub fn push(&mut self, stall: Stall) {
        if self.stalls.len() >= KEPT_MAX {
            self.dropped += 1;
            if let Some((i, mildest)) = self.stalls.iter().enumerate().min_by_key(|(_, s)| s.late)
                && mildest.late < stall.late
            {
                self.stalls[i] = stall;
            }
            return;
        }
        self.stalls.push(stall);
    }

    /// Replaces the steal of `cpu`'s stall that began `at` with a later reading.
    pub fn settle_steal(&mut self, cpu: u32, at: Instant, steal: Option<Duration>) {
        if let Some(stall) = self
            .stalls
            .iter_mut()
            .rev()
            .find(|s| s.cpu == cpu && s.at == at)
        {
            stall.steal = steal;
        }
    }

    /// The longest stall that overlaps `[from, to]`.
    pub fn worst_between(&self, from: Instant, to: Instant) -> Option<Stall> {
        self.stalls
            .iter()
            .filter(|s| s.at <= to && s.at + SLEEP + s.late >= from)
            .max_by_key(|s| s.late)
            .copied()
    }

    /// The longest stall of all.
    pub fn worst(&self) -> Option<Stall> {
        self.stalls.iter().max_by_key(|s| s.late).copied()
    }

    /// How many stalls were recorded, those beyond the kept ones included.
    pub fn count(&self) -> u64 {
        self.stalls.len() as u64 + self.dropped
    }
}

/// The steal on the line named `line` of a `/proc/stat` text (`cpu` for every CPU
/// together, `cpuN` for one; the line's eighth number), in USER_HZ ticks.
pub fn steal_ticks(proc_stat: &str, line: &str) -> Option<u64> {
    let fields = proc_stat
        .lines()
        .find(|l| l.split_whitespace().next() == Some(line))?;
    fields.split_whitespace().nth(8)?.parse().ok()
}

fn read_steal_ticks(line: &str) -> Option<u64> {
    steal_ticks(&std::fs::read_to_string("/proc/stat").ok()?, line)
}

fn ticks_to_duration(ticks: u64) -> Duration {
    STAT_TICK * u32::try_from(ticks).unwrap_or(u32::MAX)
}

/// The host's steal of this machine's CPUs since it booted, all of them together (`None`
/// without `/proc/stat`): for a run's share, the difference of two readings.
pub fn total_steal() -> Option<Duration> {
    read_steal_ticks("cpu").map(ticks_to_duration)
}

/// The CPUs this process may run on (`Cpus_allowed_list` of `/proc/self/status`).
fn allowed_cpus() -> Result<CpuList, String> {
    let status = std::fs::read_to_string("/proc/self/status")
        .map_err(|e| format!("reading /proc/self/status: {e}"))?;
    let list = status
        .lines()
        .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
        .ok_or("no Cpus_allowed_list in /proc/self/status")?;
    list.trim()
        .parse()
        .map_err(|e| format!("Cpus_allowed_list {list:?}: {e}"))
}

/// The running monitor; it stops when dropped.
#[derive(Debug)]
pub struct FreezeMonitor {
    log: Arc<Mutex<StallLog>>,
    /// Wake-ups of each CPU's thread, in the order of `cpus`.
    wakes: Arc<Vec<AtomicU64>>,
    stop: Arc<AtomicBool>,
    threads: Vec<JoinHandle<()>>,
    /// The SCHED_FIFO priority it runs at (`None`: ordinary scheduling).
    pub priority: Option<u8>,
    /// The CPUs watched, one thread each.
    pub cpus: CpuList,
}

impl FreezeMonitor {
    /// Starts one thread on each CPU this process may use, under SCHED_FIFO at
    /// `priority` when given (an error, naming the CPU, when that or the pinning is
    /// refused).
    pub fn start(priority: Option<u8>) -> Result<FreezeMonitor, String> {
        let cpus = allowed_cpus()?;
        let mut monitor = FreezeMonitor {
            log: Arc::new(Mutex::new(StallLog::default())),
            wakes: Arc::new(cpus.cpus().map(|_| AtomicU64::new(0)).collect()),
            stop: Arc::new(AtomicBool::new(false)),
            threads: Vec::new(),
            priority,
            cpus,
        };
        for (index, cpu) in cpus.cpus().enumerate() {
            let (started_tx, started_rx) = std::sync::mpsc::channel();
            let (log, wakes, stop) = (
                Arc::clone(&monitor.log),
                Arc::clone(&monitor.wakes),
                Arc::clone(&monitor.stop),
            );
            let thread = std::thread::Builder::new()
                .name(format!("freeze-cpu{cpu}"))
                .spawn(move || {
                    let scheduled = pin_and_schedule(cpu, priority);
                    let ok = scheduled.is_ok();
                    let _ = started_tx.send(scheduled);
                    if ok {
                        watch(cpu, &log, &wakes[index], &stop);
                    }
                })
                .map_err(|e| format!("starting the freeze monitor's thread for CPU {cpu}: {e}"))?;
            monitor.threads.push(thread);
            started_rx.recv().map_err(|_| {
                format!("the freeze monitor's thread for CPU {cpu} ended at its start")
            })??;
        }
        Ok(monitor)
    }

    /// The longest stall on any CPU that overlaps `[from, to]`.
    pub fn worst_between(&self, from: Instant, to: Instant) -> Option<Stall> {
        self.log.lock().ok()?.worst_between(from, to)
    }

    /// The longest stall so far and how many were recorded.
    pub fn worst(&self) -> (Option<Stall>, u64) {
        self.log
            .lock()
            .map(|l| (l.worst(), l.count()))
            .unwrap_or((None, 0))
    }

    /// How many times each CPU's thread has woken up.
    pub fn wakes(&self) -> Vec<(u32, u64)> {
        self.cpus
            .cpus()
            .zip(self.wakes.iter())
            .map(|(cpu, n)| (cpu, n.load(Ordering::Relaxed)))
            .collect()
    }
}

impl Drop for FreezeMonitor {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        for thread in self.threads.drain(..) {
            let _ = thread.join();
        }
    }
}

/// Pins the calling thread to `cpu` and, with a priority, puts it under SCHED_FIFO.
fn pin_and_schedule(cpu: u32, priority: Option<u8>) -> Result<(), String> {
    let only: CpuList = cpu.to_string().parse()?;
    realtime::set_thread_affinity(only).map_err(|e| format!("CPU {cpu}: {e}"))?;
    if let Some(priority) = priority {
        realtime::set_thread_fifo(priority).map_err(|e| format!("CPU {cpu}: {e}"))?;
    }
    Ok(())
}

/// The monitor's loop on `cpu`.
fn watch(cpu: u32, log: &Mutex<StallLog>, wakes: &AtomicU64, stop: &AtomicBool) {
    let line = format!("cpu{cpu}");
    let mut steal_before = read_steal_ticks(&line);
    let mut since_stat = 0;
    // The stall whose steal is still to be read again: (its start, the reading before it,
    // wake-ups since).
    let mut settling: Option<(Instant, Option<u64>, u32)> = None;
    while !stop.load(Ordering::Relaxed) {
        let at = Instant::now();
        std::thread::sleep(SLEEP);
        let late = at.elapsed().saturating_sub(SLEEP);
        wakes.fetch_add(1, Ordering::Relaxed);
        since_stat += 1;
        if late >= RECORDED_FROM {
            let steal_now = read_steal_ticks(&line);
            if let Ok(mut log) = log.lock() {
                log.push(Stall {
                    cpu,
                    at,
                    late,
                    steal: steal_between(steal_before, steal_now),
                });
            }
            // A stall inside another's settling: the earlier keeps its first reading,
            // the later's settled one counts from before the earlier.
            settling =
                Some(settling.map_or((at, steal_before, 0), |(_, before, _)| (at, before, 0)));
            continue;
        }
        if let Some((stall_at, before, waited)) = settling {
            if waited + 1 < STEAL_SETTLE {
                settling = Some((stall_at, before, waited + 1));
                continue;
            }
            settling = None;
            let steal_now = read_steal_ticks(&line);
            if let Ok(mut log) = log.lock() {
                log.settle_steal(cpu, stall_at, steal_between(before, steal_now));
            }
            steal_before = steal_now;
            since_stat = 0;
            continue;
        }
        if since_stat >= STAT_EVERY {
            steal_before = read_steal_ticks(&line);
            since_stat = 0;
        }
    }
}

/// The steal between two readings of `/proc/stat`.
fn steal_between(before: Option<u64>, after: Option<u64>) -> Option<Duration> {
    let (before, after) = before.zip(after)?;
    Some(ticks_to_duration(after.saturating_sub(before)))
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    const MS: Duration = Duration::from_millis(1);

    #[test]
    fn a_cpus_steal_is_the_eighth_number_of_its_line() {
        let text = "cpu  6230143 12033 1020532 1183260 7705 0 145422 8393 0 0\n\
                    cpu0 3091939 6125 504422 624632 2654 0 71414 4157 0 0\n\
                    intr 1 2 3\n";
        assert_eq!(steal_ticks(text, "cpu"), Some(8393));
        assert_eq!(steal_ticks(text, "cpu0"), Some(4157));
        assert_eq!(steal_ticks(text, "cpu1"), None);
        assert_eq!(steal_ticks("cpu0 1 2 3\n", "cpu0"), None);
    }

    #[test]
    fn the_worst_stall_is_taken_among_those_that_overlap_the_window() {
        let t0 = Instant::now();
        let mut log = StallLog::default();
        for (after_ms, late_ms) in [(10, 3), (100, 25), (200, 8)] {
            log.push(Stall {
                cpu: 0,
                at: t0 + MS * after_ms,
                late: MS * late_ms,
                steal: None,
            });
        }
        // A window that ends inside the 25 ms stall sees it.
        assert_eq!(
            log.worst_between(t0 + MS * 50, t0 + MS * 105)
                .map(|s| s.late),
            Some(MS * 25)
        );
        // One that starts inside it, too (it lasts until 100 + 1 + 25 ms).
        assert_eq!(
            log.worst_between(t0 + MS * 120, t0 + MS * 300)
                .map(|s| s.late),
            Some(MS * 25)
        );
        assert_eq!(
            log.worst_between(t0 + MS * 130, t0 + MS * 300)
                .map(|s| s.late),
            Some(MS * 8)
        );
        assert_eq!(log.worst_between(t0 + MS * 20, t0 + MS * 90), None);
        // A later reading replaces the steal of that stall only.
        log.settle_steal(0, t0 + MS * 100, Some(MS * 20));
        log.settle_steal(1, t0 + MS * 200, Some(MS * 30));
        assert_eq!(log.worst().and_then(|s| s.steal), Some(MS * 20));
        assert_eq!(log.stalls[2].steal, None);
        assert_eq!(log.worst().map(|s| s.late), Some(MS * 25));
        assert_eq!(log.count(), 3);
    }

    #[test]
    fn a_full_log_keeps_the_worst_stalls() {
        let t0 = Instant::now();
        let mut log = StallLog::default();
        for i in 0..KEPT_MAX as u32 + 10 {
            log.push(Stall {
                cpu: 1,
                at: t0 + MS * i,
                late: MS * 2 + Duration::from_micros(u64::from(i)),
                steal: None,
            });
        }
        assert_eq!(log.count(), KEPT_MAX as u64 + 10);
        assert_eq!(log.stalls.len(), KEPT_MAX);
        // The ten mildest went.
        assert!(
            log.stalls
                .iter()
                .all(|s| s.late >= MS * 2 + Duration::from_micros(10))
        );
    }

    #[test]
    fn every_cpus_thread_wakes_and_all_stop_when_dropped() {
        let monitor = FreezeMonitor::start(None).unwrap();
        assert!(monitor.cpus.cpus().count() >= 1);
        let give_up = Instant::now() + Duration::from_secs(10);
        let every_cpu_woke = |m: &FreezeMonitor| m.wakes().iter().all(|(_, n)| *n >= 5);
        while !every_cpu_woke(&monitor) && Instant::now() < give_up {
            std::thread::sleep(Duration::from_millis(10));
        }
        assert!(every_cpu_woke(&monitor), "{:?}", monitor.wakes());
        assert_eq!(monitor.wakes().len(), monitor.cpus.cpus().count());
        // Dropping it joins the thread: this returns only if the loop sees the stop.
        drop(monitor);
    }

    #[test]
    fn a_priority_out_of_range_is_refused_by_name() {
        let err = FreezeMonitor::start(Some(0)).unwrap_err();
        assert!(err.contains("outside 1-99"), "{err}");
    }
}
