//! Real-time scheduling of a control process: `--rt-priority N` puts every thread of the
//! process (the control thread and zenoh's runtime threads alike) under `SCHED_FIFO` at
//! priority N, so that the loop's wake-ups are not queued behind ordinary work.
//!
//! Measured with `exo-lab bench-loop` (docs/performance.md): on this 2-core machine
//! the 4-joint 1 kHz loop's p99 went from about 400-500 us to about 340 us and the agents'
//! missed periods from about 20 to 0 in 60 s. It is not the default: it needs a privilege
//! (`CAP_SYS_NICE` or an `RLIMIT_RTPRIO`), and a `SCHED_FIFO` process that spins would
//! starve everything below it but for the kernel's real-time throttling (by default 5% of
//! each second is kept for ordinary tasks, `/proc/sys/kernel/sched_rt_runtime_us`).
//!
//! Threads inherit the policy of the thread that creates them, so the request is made at
//! start-up; threads already running are moved too (every entry of `/proc/self/task`).

// The scheduler is reached through libc's system calls; each use says why it is sound.
#![allow(unsafe_code)]

/// The real-time flags every control binary takes: `--rt-priority`, `--mlockall`, `--cpus`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, clap::Args)]
pub struct RealtimeArgs {
    /// Run every thread of this process under SCHED_FIFO at this priority (1-99). Needs
    /// root, CAP_SYS_NICE or an RLIMIT_RTPRIO of at least this; refused with the reason
    /// otherwise. Default: ordinary scheduling.
    #[arg(
        long = "rt-priority",
        value_name = "1-99",
        value_parser = clap::value_parser!(u8).range(1..=99)
    )]
    pub rt_priority: Option<u8>,
    /// Lock every page of this process in memory, now and as it grows (mlockall), so
    /// the loop never waits on a page fault. Needs root, CAP_IPC_LOCK or a large enough
    /// RLIMIT_MEMLOCK; refused with the reason otherwise.
    #[arg(long)]
    pub mlockall: bool,
    /// Run every thread of this process on these CPUs only, e.g. `2-3` or `1,3` (the
    /// threads already running are moved too; later ones inherit it).
    #[arg(long, value_name = "LIST")]
    pub cpus: Option<CpuList>,
}

/// A set of CPUs (0-63), written as a Linux CPU list: `0-2,5`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CpuList(u64);

impl CpuList {
    pub fn contains(self, cpu: u32) -> bool {
        cpu < 64 && self.0 & (1 << cpu) != 0
    }

    pub fn cpus(self) -> impl Iterator<Item = u32> {
        (0..64).filter(move |&cpu| self.contains(cpu))
    }
}

impl std::str::FromStr for CpuList {
    type Err = String;

    fn from_str(text: &str) -> Result<Self, String> {
        let mut mask = 0u64;
        for part in text.split(',') {
            let cpu = |s: &str| -> Result<u32, String> {
                let n: u32 = s
                    .trim()
                    .parse()
                    .map_err(|_| format!("{s:?} is not a CPU number"))?;
                if n < 64 {
                    Ok(n)
                } else {
                    Err(format!("CPU {n} is beyond 63"))
                }
            };
            let (first, last) = match part.split_once('-') {
                Some((a, b)) => (cpu(a)?, cpu(b)?),
                None => (cpu(part)?, cpu(part)?),
            };
            if first > last {
                return Err(format!("{part:?}: the range runs backwards"));
            }
            for n in first..=last {
                mask |= 1 << n;
            }
        }
        Ok(CpuList(mask))
    }
}

impl std::fmt::Display for CpuList {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let words: Vec<String> = self.cpus().map(|c| c.to_string()).collect();
        f.write_str(&words.join(","))
    }
}

impl RealtimeArgs {
    /// Applies the flags: [`lock_memory`] with `--mlockall`, then nothing without
    /// `--rt-priority`, else [`set_fifo`]. Returns the priority applied and how many
    /// threads were moved.
    pub fn apply(&self) -> Result<Option<(u8, usize)>, RealtimeError> {
        if self.mlockall {
            lock_memory()?;
        }
        if let Some(cpus) = self.cpus {
            set_affinity(cpus)?;
        }
        self.rt_priority
            .map(|priority| set_fifo(priority).map(|threads| (priority, threads)))
            .transpose()
    }
}

impl RealtimeArgs {
    /// The same flag for a child process's command line (empty without it).
    pub fn child_args(&self) -> Vec<String> {
        let mut args: Vec<String> = self
            .rt_priority
            .map(|p| vec!["--rt-priority".to_owned(), p.to_string()])
            .unwrap_or_default();
        if self.mlockall {
            args.push("--mlockall".to_owned());
        }
        if let Some(cpus) = self.cpus {
            args.extend(["--cpus".to_owned(), cpus.to_string()]);
        }
        args
    }

    /// [`Self::apply`] for the process `who`, saying on stderr what it got.
    pub fn apply_for(&self, who: &str) -> Result<(), RealtimeError> {
        if let Some((priority, threads)) = self.apply()? {
            eprintln!(
                "{who}: SCHED_FIFO at priority {priority} ({threads} threads so far; later ones inherit it)"
            );
        }
        if self.mlockall {
            eprintln!("{who}: memory locked (mlockall, current and future pages)");
        }
        if let Some(cpus) = self.cpus {
            eprintln!("{who}: on CPUs {cpus}");
        }
        Ok(())
    }
}

/// Why real-time scheduling could not be had.
#[derive(Debug, thiserror::Error)]
pub enum RealtimeError {
    #[error("--rt-priority {priority} is outside 1-99 (SCHED_FIFO's priorities)")]
    OutOfRange { priority: u8 },
    #[error(
        "SCHED_FIFO at priority {priority} is not permitted for this process; \
         it needs root, CAP_SYS_NICE (`setcap cap_sys_nice+ep <binary>`) or an \
         RLIMIT_RTPRIO of at least {priority} (`ulimit -r`, rtprio in \
         /etc/security/limits.conf; here it is {limit}); or run without --rt-priority"
    )]
    NotPermitted {
        priority: u8,
        limit: String,
        source: std::io::Error,
    },
    #[error("SCHED_FIFO at priority {priority} for thread {tid}: {source}")]
    Thread {
        priority: u8,
        tid: i32,
        source: std::io::Error,
    },
    #[error("listing this process's threads in /proc/self/task: {0}")]
    Threads(std::io::Error),
    #[error(
        "--cpus {cpus}: {source} (a CPU this machine does not have, or outside the process's cpuset?)"
    )]
    Affinity {
        cpus: CpuList,
        source: std::io::Error,
    },
    #[error("real-time scheduling (--rt-priority) is only implemented on Linux")]
    Unsupported,
    #[error(
        "--mlockall: locking this process's memory failed: {source}; it needs root, \
         CAP_IPC_LOCK or an RLIMIT_MEMLOCK larger than the process (`ulimit -l`, memlock \
         in /etc/security/limits.conf); or run without --mlockall"
    )]
    LockMemory { source: std::io::Error },
}

/// Locks every page of this process in memory, current and future (`mlockall`).
#[cfg(target_os = "linux")]
pub fn lock_memory() -> Result<(), RealtimeError> {
    // SAFETY: mlockall takes flags only.
    if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } != 0 {
        return Err(RealtimeError::LockMemory {
            source: std::io::Error::last_os_error(),
        });
    }
    Ok(())
}

#[cfg(not(target_os = "linux"))]
pub fn lock_memory() -> Result<(), RealtimeError> {
    Err(RealtimeError::Unsupported)
}

/// Puts the calling thread alone under `SCHED_FIFO` at `priority` (a monitor thread
/// beside ordinary ones; threads it creates later inherit it).
#[cfg(target_os = "linux")]
pub fn set_thread_fifo(priority: u8) -> Result<(), RealtimeError> {
    if !(1..=99).contains(&priority) {
        return Err(RealtimeError::OutOfRange { priority });
    }
    let param = libc::sched_param {
        sched_priority: i32::from(priority),
    };
    // SAFETY: sched_setscheduler reads `param` only; 0 is the calling thread.
    if unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) } != 0 {
        let source = std::io::Error::last_os_error();
        return Err(if source.raw_os_error() == Some(libc::EPERM) {
            RealtimeError::NotPermitted {
                priority,
                limit: rtprio_limit(),
                source,
            }
        } else {
            RealtimeError::Thread {
                priority,
                tid: 0,
                source,
            }
        });
    }
    Ok(())
}

#[cfg(not(target_os = "linux"))]
pub fn set_thread_fifo(_priority: u8) -> Result<(), RealtimeError> {
    Err(RealtimeError::Unsupported)
}

/// Puts every thread of this process under `SCHED_FIFO` at `priority`; returns how many
/// threads were moved. A thread that exits meanwhile is skipped.
#[cfg(target_os = "linux")]
pub fn set_fifo(priority: u8) -> Result<usize, RealtimeError> {
    // The calling thread first: if this is refused, nothing has changed.
    set_thread_fifo(priority)?;
    let param = libc::sched_param {
        sched_priority: i32::from(priority),
    };
    let mut moved = 1;
    // SAFETY: gettid has no preconditions.
    let me = unsafe { libc::gettid() };
    for tid in thread_ids()? {
        if tid == me {
            continue;
        }
        // SAFETY: as above; `tid` is a thread of this process.
        if unsafe { libc::sched_setscheduler(tid, libc::SCHED_FIFO, &param) } != 0 {
            let source = std::io::Error::last_os_error();
            if source.raw_os_error() == Some(libc::ESRCH) {
                continue;
            }
            return Err(RealtimeError::Thread {
                priority,
                tid,
                source,
            });
        }
        moved += 1;
    }
    Ok(moved)
}

#[cfg(not(target_os = "linux"))]
pub fn set_fifo(_priority: u8) -> Result<usize, RealtimeError> {
    Err(RealtimeError::Unsupported)
}

/// The ids of this process's threads now (`/proc/self/task`).
#[cfg(target_os = "linux")]
fn thread_ids() -> Result<Vec<i32>, RealtimeError> {
    let mut ids = Vec::new();
    for entry in std::fs::read_dir("/proc/self/task").map_err(RealtimeError::Threads)? {
        let entry = entry.map_err(RealtimeError::Threads)?;
        if let Some(tid) = entry.file_name().to_str().and_then(|n| n.parse().ok()) {
            ids.push(tid);
        }
    }
    Ok(ids)
}

/// `cpus` as the kernel's CPU set.
#[cfg(target_os = "linux")]
fn cpu_set(cpus: CpuList) -> libc::cpu_set_t {
    // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET writes within it (cpu < 64).
    let mut set: libc::cpu_set_t = unsafe { std::mem::zeroed() };
    for cpu in cpus.cpus() {
        // SAFETY: as above.
        unsafe { libc::CPU_SET(cpu as usize, &mut set) };
    }
    set
}

/// Puts the calling thread alone on `cpus` (a monitor pinned to one CPU).
#[cfg(target_os = "linux")]
pub fn set_thread_affinity(cpus: CpuList) -> Result<(), RealtimeError> {
    let set = cpu_set(cpus);
    let size = std::mem::size_of::<libc::cpu_set_t>();
    // SAFETY: sched_setaffinity reads `size` bytes of `set`; 0 is the calling thread.
    if unsafe { libc::sched_setaffinity(0, size, &set) } != 0 {
        return Err(RealtimeError::Affinity {
            cpus,
            source: std::io::Error::last_os_error(),
        });
    }
    Ok(())
}

#[cfg(not(target_os = "linux"))]
pub fn set_thread_affinity(_cpus: CpuList) -> Result<(), RealtimeError> {
    Err(RealtimeError::Unsupported)
}

/// Puts every thread of this process on `cpus` only; returns how many were moved.
#[cfg(target_os = "linux")]
pub fn set_affinity(cpus: CpuList) -> Result<usize, RealtimeError> {
    let set = cpu_set(cpus);
    let size = std::mem::size_of::<libc::cpu_set_t>();
    let mut moved = 0;
    for tid in thread_ids()? {
        // SAFETY: sched_setaffinity reads `size` bytes of `set`; `tid` is our thread.
        if unsafe { libc::sched_setaffinity(tid, size, &set) } != 0 {
            let source = std::io::Error::last_os_error();
            if source.raw_os_error() == Some(libc::ESRCH) {
                continue;
            }
            return Err(RealtimeError::Affinity { cpus, source });
        }
        moved += 1;
    }
    Ok(moved)
}

#[cfg(not(target_os = "linux"))]
pub fn set_affinity(_cpus: CpuList) -> Result<usize, RealtimeError> {
    Err(RealtimeError::Unsupported)
}

/// Lowers the calling thread's scheduling priority to `nice` (0-19): for an observer (a
/// recorder, a live view) that must never take the CPU from the control loops. Threads
/// inherit it, so it is called at start-up, before zenoh's runtime starts; Linux keeps a
/// nice value per thread, so it changes nothing for threads already running.
#[cfg(target_os = "linux")]
pub fn lower_priority(nice: i32) -> std::io::Result<()> {
    // SAFETY: setpriority takes plain integers; 0 is the calling thread (Linux keeps the
    // nice value per thread).
    if unsafe { libc::setpriority(libc::PRIO_PROCESS, 0, nice) } != 0 {
        return Err(std::io::Error::last_os_error());
    }
    Ok(())
}

#[cfg(not(target_os = "linux"))]
pub fn lower_priority(_nice: i32) -> std::io::Result<()> {
    Ok(())
}

/// The soft RLIMIT_RTPRIO, for the error message.
#[cfg(target_os = "linux")]
fn rtprio_limit() -> String {
    let mut limit = libc::rlimit {
        rlim_cur: 0,
        rlim_max: 0,
    };
    // SAFETY: getrlimit writes the one struct it is given.
    if unsafe { libc::getrlimit(libc::RLIMIT_RTPRIO, &mut limit) } != 0 {
        return "unknown".to_owned();
    }
    if limit.rlim_cur == libc::RLIM_INFINITY {
        "unlimited".to_owned()
    } else {
        limit.rlim_cur.to_string()
    }
}

/// The scheduling policy of thread `tid` of process `pid` as `/proc` shows it (field 41 of
/// `stat`: 0 ordinary, 1 FIFO, 2 round-robin) and its real-time priority (field 40).
#[cfg(target_os = "linux")]
pub fn thread_policy(pid: u32, tid: u32) -> std::io::Result<(u32, u32)> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/task/{tid}/stat"))?;
    // The command name (field 2) is in parentheses and may hold spaces.
    let rest = stat
        .rsplit_once(')')
        .map(|(_, r)| r)
        .ok_or_else(|| std::io::Error::other(format!("unexpected stat line: {stat}")))?;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    // `rest` starts at field 3.
    let field = |n: usize| -> std::io::Result<u32> {
        fields
            .get(n - 3)
            .and_then(|f| f.parse().ok())
            .ok_or_else(|| std::io::Error::other(format!("no field {n} in: {stat}")))
    };
    Ok((field(41)?, field(40)?))
}

#[cfg(all(test, target_os = "linux"))]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn out_of_range_priorities_are_refused_before_any_change() {
        for priority in [0, 100, 255] {
            let err = set_fifo(priority).unwrap_err();
            assert!(matches!(err, RealtimeError::OutOfRange { .. }), "{err}");
            assert!(err.to_string().contains("1-99"), "{err}");
        }
    }

    #[test]
    fn the_flag_rejects_priorities_outside_1_to_99() {
        use clap::Parser;
        #[derive(Debug, clap::Parser)]
        struct Cli {
            #[command(flatten)]
            rt: RealtimeArgs,
        }
        assert_eq!(Cli::try_parse_from(["x"]).unwrap().rt.rt_priority, None);
        assert_eq!(
            Cli::try_parse_from(["x", "--rt-priority", "20"])
                .unwrap()
                .rt
                .rt_priority,
            Some(20)
        );
        for bad in ["0", "100", "-1", "high"] {
            assert!(
                Cli::try_parse_from(["x", "--rt-priority", bad]).is_err(),
                "{bad}"
            );
        }
        assert_eq!(RealtimeArgs::default().apply().unwrap(), None);
        assert!(RealtimeArgs::default().child_args().is_empty());
        let rt = RealtimeArgs {
            rt_priority: Some(20),
            mlockall: false,
            cpus: None,
        };
        assert_eq!(rt.child_args(), ["--rt-priority", "20"]);
        let locked =
            Cli::try_parse_from(["x", "--mlockall", "--rt-priority", "5", "--cpus", "0-1"])
                .unwrap()
                .rt;
        assert!(locked.mlockall);
        assert_eq!(
            locked.child_args(),
            ["--rt-priority", "5", "--mlockall", "--cpus", "0,1"]
        );
        assert!(Cli::try_parse_from(["x", "--cpus", "3-1"]).is_err());
    }

    #[test]
    fn cpu_lists_parse_as_linux_writes_them_and_bad_ones_are_named() {
        let list: CpuList = "0-2,5".parse().unwrap();
        assert_eq!(list.cpus().collect::<Vec<_>>(), [0, 1, 2, 5]);
        assert_eq!(list.to_string(), "0,1,2,5");
        assert_eq!(
            "7".parse::<CpuList>().unwrap().cpus().collect::<Vec<_>>(),
            [7]
        );
        for (bad, says) in [
            ("1-x", "\"x\""),
            ("64", "beyond 63"),
            ("3-1", "backwards"),
            ("", "\"\""),
        ] {
            let err = bad.parse::<CpuList>().unwrap_err();
            assert!(err.contains(says), "{bad}: {err}");
        }
    }

    #[test]
    #[cfg(target_os = "linux")]
    fn the_process_can_be_put_on_the_cpus_it_already_has() {
        // SAFETY: sched_getcpu has no preconditions.
        let cpu = unsafe { libc::sched_getcpu() };
        let all: CpuList = format!(
            "0-{}",
            std::thread::available_parallelism().map_or(1, |n| n.get()) - 1
        )
        .parse()
        .unwrap();
        assert!(cpu >= 0 && all.contains(cpu as u32));
        assert!(set_affinity(all).unwrap() >= 1);
    }

    #[test]
    #[cfg(target_os = "linux")]
    fn a_lowered_thread_keeps_its_nice_value_and_its_children_inherit_it() {
        let nice_of = || {
            // SAFETY: getpriority takes plain integers; 0 is the calling thread.
            unsafe { libc::getpriority(libc::PRIO_PROCESS, 0) }
        };
        let (mine, child) = std::thread::spawn(move || {
            lower_priority(12).unwrap();
            let child = std::thread::spawn(nice_of).join().unwrap();
            (nice_of(), child)
        })
        .join()
        .unwrap();
        assert_eq!((mine, child), (12, 12));
    }

    #[test]
    fn thread_policy_reads_what_the_kernel_says() {
        // SAFETY: gettid has no preconditions.
        let tid = unsafe { libc::gettid() };
        let (policy, _) = thread_policy(std::process::id(), u32::try_from(tid).unwrap()).unwrap();
        // SAFETY: sched_getscheduler has no preconditions; 0 is this thread.
        let expected = unsafe { libc::sched_getscheduler(0) };
        assert_eq!(i64::from(policy), i64::from(expected));
    }
}
