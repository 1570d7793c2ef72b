//! Starting the real binaries for multi-process tests: built once per run (by cargo, in
//! the profile of the running tests), on free loopback ports, every wait bounded, every
//! child killed when its handle is dropped.

use std::io::Read;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

/// How long [`Proc::wait`] gives a process that overran its timeout to stop on SIGTERM.
pub const TERM_GRACE: Duration = Duration::from_secs(3);

/// The directory holding the workspace's binaries for this test profile.
fn bin_dir() -> PathBuf {
    // target/<profile>/deps/<test-binary> -> target/<profile>
    let exe = std::env::current_exe().unwrap_or_default();
    let mut dir = exe.parent().map(PathBuf::from).unwrap_or_default();
    if dir.ends_with("deps") {
        dir.pop();
    }
    dir
}

/// `REHABEXOS_NO_BUILD=1`: [`try_binary`] builds nothing.
pub const NO_BUILD_VARIABLE: &str = "REHABEXOS_NO_BUILD";

/// Builds the workspace's binaries once per process (in the profile of the running
/// executable) and returns the path of `name`. Cargo makes this a no-op when they are up
/// to date.
///
/// The build must select the same packages and target kinds as the build that made the
/// running executable, or cargo's feature unification differs (the tests crate asks
/// tokio for `net` and `io-util`; dev-dependencies add features of their own) and zenoh
/// and everything above it are compiled a second time (2 min in release here, more on CI).
/// Debug: the test executables of `cargo nextest run --workspace` (dev-dependencies
/// active, hence `--tests`); release: `cargo build --release --workspace --bins`, the
/// build `exo-lab launch` runs.
///
/// With [`NO_BUILD_VARIABLE`] set to `1` nothing is built: the binaries beside the
/// running executable are taken as they are (installed binaries with no source tree, or
/// a benchmark whose binaries must not change under it while the sources are edited).
pub fn try_binary(name: &str) -> Result<PathBuf, String> {
    static BUILT: OnceLock<Result<(), String>> = OnceLock::new();
    let built = BUILT.get_or_init(|| {
        if std::env::var(NO_BUILD_VARIABLE).is_ok_and(|v| v == "1") {
            return Ok(());
        }
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| String::from("cargo"));
        let profile_release = bin_dir().ends_with("release");
        let mut cmd = Command::new(cargo);
        cmd.args(["build", "--workspace", "--bins"]);
        // The variables cargo sets for the running test describe the tests crate; a
        // build script that watches them (ring's watches CARGO_PKG_NAME, OUT_DIR, ...)
        // would see them changed from the shell's build and rebuild everything above it.
        for (key, _) in std::env::vars_os() {
            if key.to_str().is_some_and(is_crate_build_variable) {
                cmd.env_remove(&key);
            }
        }
        if profile_release {
            cmd.arg("--release");
        } else {
            cmd.arg("--tests");
        }
        match cmd.status() {
            Ok(s) if s.success() => Ok(()),
            Ok(s) => Err(format!("cargo build of the binaries failed: {s}")),
            Err(e) => Err(format!("cannot run cargo: {e}")),
        }
    });
    built.clone()?;
    let path = bin_dir().join(name);
    if path.exists() {
        Ok(path)
    } else {
        Err(format!("{} was not built", path.display()))
    }
}

/// Whether `key` is one of the variables cargo sets for a crate it builds or runs
/// (not one of the user's cargo settings such as `CARGO_TARGET_DIR` or `CARGO_HOME`).
fn is_crate_build_variable(key: &str) -> bool {
    const EXACT: [&str; 9] = [
        "CARGO_MANIFEST_DIR",
        "CARGO_MANIFEST_PATH",
        "CARGO_MANIFEST_LINKS",
        "CARGO_CRATE_NAME",
        "CARGO_BIN_NAME",
        "CARGO_PRIMARY_PACKAGE",
        "CARGO_TARGET_TMPDIR",
        "CARGO_RUSTC_CURRENT_DIR",
        "OUT_DIR",
    ];
    const PREFIXES: [&str; 3] = ["CARGO_PKG_", "CARGO_BIN_EXE_", "CARGO_CFG_"];
    EXACT.contains(&key) || PREFIXES.iter().any(|p| key.starts_with(p))
}

/// [`try_binary`] for tests: a failure to build is a test failure.
pub fn binary(name: &str) -> PathBuf {
    try_binary(name).unwrap_or_else(|e| panic!("{e}"))
}

/// Makes a CA and certificates into `out` with the shipped `config/security/gen-certs.sh`
/// (needs bash and openssl, as a deployment does), with `envs` set for it (`NAMES`,
/// `CA_CN`, ...); a failure says what the script printed.
pub fn gen_certs(out: &std::path::Path, envs: &[(&str, &str)]) -> Result<(), String> {
    let script =
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/security/gen-certs.sh");
    let mut cmd = Command::new("bash");
    cmd.arg(&script).arg(out).envs(envs.iter().copied());
    let output = cmd
        .output()
        .map_err(|e| format!("cannot run bash {}: {e}", script.display()))?;
    if output.status.success() {
        Ok(())
    } else {
        Err(format!(
            "gen-certs.sh failed (is openssl installed?): {}",
            String::from_utf8_lossy(&output.stderr)
        ))
    }
}

/// A free TCP port on loopback for a child to listen on, below the kernel's ephemeral
/// range so no other process is handed it meanwhile (0 if none is free).
pub fn free_port() -> u16 {
    // Below the ephemeral range: see zenoh_driver::free_loopback_port.
    zenoh_driver::free_loopback_port().unwrap_or(0)
}

/// A child process that is killed if the test ends before it does.
///
/// Its stdout and stderr are read as it runs, by a thread each: a child that prints
/// more than a pipe holds (64 KiB) while nobody reads would otherwise block in its
/// write, and a process blocked there (a plant warning about every late command under
/// load, say) looks like a hung process to the test. A test that panics prints the end
/// of each of its children's stderr, so a failure shows what the processes said.
pub struct Proc {
    pub name: String,
    child: Option<Child>,
    stdout: Drained,
    stderr: Drained,
}

/// What a child wrote to one of its pipes, read into memory by a thread.
struct Drained {
    text: std::sync::Arc<std::sync::Mutex<Vec<u8>>>,
    reader: Option<std::thread::JoinHandle<()>>,
}

/// How long [`Proc::wait`] waits for the pipes to close after the child exited (a
/// grandchild holding them open must not hang the test).
const PIPE_GRACE: Duration = Duration::from_secs(2);

/// How many lines of a child's stderr a panicking test prints.
const STDERR_TAIL_LINES: usize = 40;

impl Drained {
    fn start(name: &str, pipe: Option<impl Read + Send + 'static>) -> Drained {
        let text = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
        let reader = pipe.and_then(|mut pipe| {
            let sink = std::sync::Arc::clone(&text);
            std::thread::Builder::new()
                .name(format!("{name}-pipe"))
                .spawn(move || {
                    let mut chunk = [0u8; 8192];
                    loop {
                        match pipe.read(&mut chunk) {
                            Ok(0) | Err(_) => break,
                            Ok(n) => {
                                if let Ok(mut text) = sink.lock() {
                                    text.extend_from_slice(&chunk[..n]);
                                }
                            }
                        }
                    }
                })
                .ok()
        });
        Drained { text, reader }
    }

    /// Everything read so far.
    fn snapshot(&self) -> String {
        self.text
            .lock()
            .map(|t| String::from_utf8_lossy(&t).into_owned())
            .unwrap_or_default()
    }

    /// Everything, once the pipe has closed (or [`PIPE_GRACE`] has passed).
    fn finish(&mut self) -> String {
        if let Some(reader) = self.reader.take() {
            let give_up = Instant::now() + PIPE_GRACE;
            while !reader.is_finished() && Instant::now() < give_up {
                std::thread::sleep(Duration::from_millis(5));
            }
            if reader.is_finished() {
                let _ = reader.join();
            }
        }
        self.snapshot()
    }
}

impl Proc {
    pub fn spawn(name: &str, mut cmd: Command) -> Proc {
        cmd.stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        let mut child = cmd
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {name}: {e}"));
        let stdout = Drained::start(name, child.stdout.take());
        let stderr = Drained::start(name, child.stderr.take());
        Proc {
            name: name.to_owned(),
            child: Some(child),
            stdout,
            stderr,
        }
    }

    /// Waits for the process to exit by itself, at most `timeout`; after that it is sent
    /// SIGTERM and, [`TERM_GRACE`] later, killed. Returns its status (`None` when it had
    /// not exited by itself in time), stdout and stderr.
    pub fn wait(mut self, timeout: Duration) -> (Option<ExitStatus>, String, String) {
        let Some(mut child) = self.child.take() else {
            return (None, String::new(), String::new());
        };
        let deadline = Instant::now() + timeout;
        let status = loop {
            match child.try_wait() {
                Ok(Some(s)) => break Some(s),
                Ok(None) if Instant::now() < deadline => {
                    std::thread::sleep(Duration::from_millis(20))
                }
                _ => {
                    // Asked to stop first, a stuck process still prints its summary and
                    // says where it was, which a failing test then shows.
                    let _ = Command::new("kill")
                        .args(["-TERM", &child.id().to_string()])
                        .status();
                    let grace = Instant::now() + TERM_GRACE;
                    while Instant::now() < grace && matches!(child.try_wait(), Ok(None)) {
                        std::thread::sleep(Duration::from_millis(20));
                    }
                    let _ = child.kill();
                    let _ = child.wait();
                    break None;
                }
            }
        };
        let out = self.stdout.finish();
        let err = self.stderr.finish();
        (status, out, err)
    }

    /// The process id, while it has not been waited for.
    pub fn id(&self) -> Option<u32> {
        self.child.as_ref().map(Child::id)
    }

    /// Sends SIGTERM-equivalent (kill) right away.
    pub fn kill(&mut self) {
        if let Some(child) = self.child.as_mut() {
            let _ = child.kill();
            let _ = child.wait();
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        let running = self.child.is_some();
        self.kill();
        // A failing test shows what its processes said (the test's own output is
        // printed by the test runner only on failure).
        if running && std::thread::panicking() {
            let err = self.stderr.finish();
            let lines: Vec<&str> = err.lines().collect();
            let tail = &lines[lines.len().saturating_sub(STDERR_TAIL_LINES)..];
            eprintln!(
                "--- {} (killed at the test's panic): last {} of {} stderr lines\n{}",
                self.name,
                tail.len(),
                lines.len(),
                tail.join("\n")
            );
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn only_the_variables_cargo_sets_for_a_crate_are_dropped() {
        for key in [
            "CARGO_PKG_NAME",
            "CARGO_MANIFEST_DIR",
            "OUT_DIR",
            "CARGO_BIN_EXE_exo-lab",
        ] {
            assert!(super::is_crate_build_variable(key), "{key}");
        }
        for key in [
            "CARGO_TARGET_DIR",
            "CARGO_HOME",
            "CARGO",
            "CARGO_BUILD_JOBS",
            "PATH",
        ] {
            assert!(!super::is_crate_build_variable(key), "{key}");
        }
    }
}
