//! One place that turns the shared command-line flags of every binary into a Zenoh
//! session configuration.
//!
//! Every binary flattens [`ZenohArgs`] into its own `clap` parser
//! (`#[command(flatten)] zenoh: ZenohArgs`) and calls [`ZenohArgs::to_config`] with its
//! [`Role`].
//!
//! # Default topology: a mesh around one known endpoint
//!
//! Peers that only connect to a hub and do not listen receive nothing from each other
//! (seen with zenoh 1.10; the troubleshooting notes of docs/monitoring.md). So, with no
//! flags, every process runs in peer mode and listens, and all of them meet at one known
//! endpoint, [`DEFAULT_HUB_ENDPOINT`] (`tcp/127.0.0.1:7448`):
//!
//! - the hub ([`Role::Hub`], the plant) listens on `DEFAULT_HUB_ENDPOINT`;
//! - every other process ([`Role::Member`]: agents, supervisor) listens on
//!   [`DEFAULT_MEMBER_LISTEN`] (`tcp/127.0.0.1:0`, a free port) and connects to
//!   `DEFAULT_HUB_ENDPOINT`; gossip through the hub then builds a direct mesh, so
//!   sensor samples and commands go straight from process to process;
//! - an operator tool ([`Role::Tool`]) is a zenoh client of the hub (no listening, no
//!   mesh): the hub, a peer, routes its queries and subscriptions. A peer joining the
//!   mesh makes every member accept and handshake with it at once, which stalled the
//!   real-time control traffic past its 20 ms deadlines on two cores.
//!
//! The port is 7448, not zenoh's usual 7447, so that a `zenohd` (with its REST plugin)
//! can run beside the system on its own default port. Run it in peer mode
//! (`zenohd --cfg='mode:"peer"' -e tcp/127.0.0.1:7448 ...`, docs/monitoring.md): a
//! router does not connect to the peers it learns of by gossip, so it would see only
//! the plant, not the agents.
//! A member started before the hub keeps retrying in the background (every 100 ms at
//! first, at most every 1 s), so start order does not matter.
//!
//! Multicast scouting is off (explicit endpoints only; on a shared network it would join
//! strangers' sessions). `--multicast-scouting` turns it on.
//!
//! The link lease is [`DEFAULT_LEASE_MS`] = 2000 ms instead of zenoh's 10 s, so a hung
//! process's liveliness token disappears in about 2 s rather than 9 s, while a busy
//! 2-vCPU CI machine still has ample margin for the keep-alives (every 500 ms). It is
//! not a safety watchdog: agents and the supervisor keep their own deadlines in periods.
//!
//! The RealTime transmit queue is [`DEFAULT_REAL_TIME_QUEUE_BATCHES`] = 8 batches deep
//! instead of 2: an express message takes a batch of its own, and the plant (four sensor
//! samples per tick) and the supervisor (four setpoints per tick) make several express
//! puts per tick, which zenoh's default two-batch queue drops (once it is full, `put()`
//! blocks and a message sent with congestion control `Drop` is discarded).
//!
//! # Overrides
//!
//! `-c FILE` loads a zenoh JSON5 configuration and takes it as authoritative: the
//! defaults above are then not applied, only the explicit flags (`--mode`, `-l`, `-e`,
//! `--multicast-scouting`, `--zenoh-lease-ms`) override the file. Without `-c`, each flag
//! replaces the corresponding default. In client mode the process does not listen (zenoh
//! clients cannot) and connects to the hub endpoint or to `-e`, typically a `zenohd`.
//!
//! # Security
//!
//! A secured deployment (docs/security.md) gives every process its role's file from
//! `config/security/` with `-c`: `tls/` endpoints with mutual authentication and the one
//! access-control policy, which every process enforces on what reaches it (in a peer
//! mesh there is no router to do it for them). Those files repeat the defaults above
//! (lease, queue, retry, no multicast), since a `-c` file gets none of them.
//!
//! For the TLS file fields (`transport/link/tls/root_ca_certificate`,
//! `listen_certificate`, `listen_private_key`, `connect_certificate`,
//! `connect_private_key`) a relative path is taken from the `-c` file's directory, not
//! the working directory, and `--tls-cert FILE --tls-key FILE` replace the listen and
//! connect identity together (one role file serves the four agents, each with its own
//! certificate). Every such file is checked here to be readable PEM: zenoh reads them
//! only when it makes a link, so a missing key would otherwise show as a member that
//! never connects. Refused too, naming the field: a `tls/` listen endpoint without a
//! certificate and key; `enable_mtls` without the CA or the connect identity (a peer
//! connects to the members it learns of by gossip, whatever its own `connect` says); a
//! `tls/` connect endpoint without `root_ca_certificate` (zenoh would fall back to the
//! public web CAs); and an ACL that matches `cert_common_names` without `enable_mtls`
//! (a listener would never see the connecting peer's certificate). `--tls-ca FILE`
//! replaces the CA.
//!
//! **Secure by default off loopback.** A configuration with an endpoint that leaves
//! loopback (any address but `127.0.0.0/8`, `::1`, `localhost` or a unix socket; the
//! unspecified `0.0.0.0` included), or with multicast scouting on, is refused unless
//! every endpoint is `tls/`, mutual authentication is on and the deny-by-default access
//! control is enabled, naming what is missing; `--insecure` starts it anyway, and the
//! process's status then says `"links":"insecure"` ([`LinkSecurity`]).

use std::path::{Path, PathBuf};

use thiserror::Error;
use zenoh::Wait;
use zenoh::config::EndPoint;

use protocol::keys::{KeyError, Keys};
pub use protocol::status::LinkSecurity;

/// Where the hub listens and the members connect by default.
pub const DEFAULT_HUB_ENDPOINT: &str = "tcp/127.0.0.1:7448";

/// Where members listen by default: loopback, any free port.
pub const DEFAULT_MEMBER_LISTEN: &str = "tcp/127.0.0.1:0";

/// Link lease set by default, milliseconds (zenoh's own default is 10000).
pub const DEFAULT_LEASE_MS: u64 = 2000;

/// Depth of the RealTime transmit queue set by default, in batches (zenoh: 2, max 16).
pub const DEFAULT_REAL_TIME_QUEUE_BATCHES: u32 = 8;

/// First and largest delay between a member's attempts to connect, milliseconds.
pub const CONNECT_RETRY_INIT_MS: u64 = 100;
pub const CONNECT_RETRY_MAX_MS: u64 = 1000;

/// Zenoh session mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ZenohMode {
    Peer,
    Client,
    Router,
}

impl ZenohMode {
    pub const fn as_str(self) -> &'static str {
        match self {
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
            ZenohMode::Router => "router",
        }
    }
}

/// A process's place in the default topology (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Listens on [`DEFAULT_HUB_ENDPOINT`]; connects nowhere by default (the plant).
    Hub,
    /// Listens on a free loopback port and connects to [`DEFAULT_HUB_ENDPOINT`].
    Member,
    /// A short-lived operator tool (`supervisor status|reset|...`, `joint-agent tune`):
    /// by default in client mode, connected to the hub only, so that its joining and
    /// leaving touches one process instead of every member of the mesh. Measured with
    /// 16 `supervisor status` calls in 15 s of the real-time arm: as peers they stopped
    /// the arm (J1 `StaleSetpoint`) and raised the agents' late/missed samples from
    /// 13-27/2-6 to 115-138/108-136; as clients the arm ran on, 31-54/17-18. With `-l` or
    /// `--mode peer` it is a peer member like any other.
    Tool,
}

/// The Zenoh flags shared by every binary.
#[derive(Debug, Clone, PartialEq, Eq, clap::Args)]
pub struct ZenohArgs {
    /// Zenoh configuration file (JSON5); when given, the built-in defaults are not
    /// applied and only explicit flags override it.
    #[arg(short = 'c', long = "zenoh-config", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,

    /// Endpoint to listen on, e.g. tcp/127.0.0.1:7448 (repeatable). Default: the hub
    /// endpoint for the plant, tcp/127.0.0.1:0 for every other process.
    #[arg(short = 'l', long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,

    /// Endpoint to connect to (repeatable). Default: tcp/127.0.0.1:7448, except for the
    /// plant, which connects nowhere.
    #[arg(short = 'e', long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,

    /// Zenoh session mode. Default: peer.
    #[arg(long, value_enum, value_name = "MODE")]
    pub mode: Option<ZenohMode>,

    /// Enable multicast scouting (off by default: explicit endpoints only).
    #[arg(long)]
    pub multicast_scouting: bool,

    /// Link lease in milliseconds (default 2000; zenoh's own is 10000).
    #[arg(long = "zenoh-lease-ms", value_name = "MS")]
    pub lease_ms: Option<u64>,

    /// Prefix of every key expression.
    #[arg(long, value_name = "PREFIX", default_value = protocol::keys::DEFAULT_PREFIX)]
    pub prefix: String,

    /// TLS certificate (PEM) this process presents, for listening and connecting alike;
    /// overrides the configuration file's (docs/security.md). Needs --tls-key.
    #[arg(long = "tls-cert", value_name = "FILE", requires = "tls_key")]
    pub tls_cert: Option<PathBuf>,

    /// Private key (PEM, PKCS#8) of --tls-cert. Needs --tls-cert.
    #[arg(long = "tls-key", value_name = "FILE", requires = "tls_cert")]
    pub tls_key: Option<PathBuf>,

    /// Zenoh's low-latency unicast transport (`transport/unicast/lowlatency`, with the
    /// QoS it cannot have off): a put is written to the link from the putting thread, no
    /// queue, no batching, no fragmentation. Give it to every process: a transport to a
    /// process without it silently opens as the default one.
    #[arg(long = "zenoh-lowlatency")]
    pub lowlatency: bool,

    /// Stamp every message this process puts with the system clock, and time every
    /// stamped message it receives: transit times per subscription in its summary
    /// (`transit_us`). About 26 bytes more per message.
    #[arg(long = "stamp-transit")]
    pub stamp_transit: bool,

    /// CA certificate (PEM) this process trusts; overrides the configuration file's
    /// `root_ca_certificate` (a deployment's certificates live outside config/security).
    #[arg(long = "tls-ca", value_name = "FILE")]
    pub tls_ca: Option<PathBuf>,

    /// Start even though an endpoint leaves loopback without TLS with mutual
    /// authentication and the access control (or with multicast scouting on). Anyone who
    /// can reach the process can then put setpoints, motor commands or e-stops; its
    /// status says `"links":"insecure"`.
    #[arg(long)]
    pub insecure: bool,

    /// Deployment file (TOML, docs/deployment.md): this process's endpoints, identity,
    /// timing and real-time flags come from it; flags given here still win. Needs
    /// --node.
    #[arg(long, value_name = "FILE", requires = "node")]
    pub deployment: Option<PathBuf>,

    /// This machine's node in the --deployment file.
    #[arg(long, value_name = "NAME", requires = "deployment")]
    pub node: Option<String>,
}

impl Default for ZenohArgs {
    fn default() -> Self {
        Self {
            zenoh_config: None,
            listen: Vec::new(),
            connect: Vec::new(),
            mode: None,
            multicast_scouting: false,
            lease_ms: None,
            prefix: protocol::keys::DEFAULT_PREFIX.to_owned(),
            tls_cert: None,
            tls_key: None,
            lowlatency: false,
            stamp_transit: false,
            tls_ca: None,
            insecure: false,
            deployment: None,
            node: None,
        }
    }
}

/// Why a Zenoh configuration or session could not be made.
#[derive(Debug, Error)]
pub enum SessionError {
    #[error("cannot load zenoh configuration {path}: {message}")]
    ConfigFile { path: PathBuf, message: String },
    #[error("{flag} {value:?} is not a valid zenoh endpoint: {message}")]
    BadEndpoint {
        flag: &'static str,
        value: String,
        message: String,
    },
    #[error("--zenoh-lease-ms {0}: must be at least 1")]
    BadLease(u64),
    #[error("cannot set zenoh configuration {key} = {value}: {message}")]
    Setting {
        key: &'static str,
        value: String,
        message: String,
    },
    #[error("cannot open the zenoh session: {0}")]
    Open(String),
    #[error("zenoh configuration {config}: transport/link/tls/{field} = {file}: {message}")]
    TlsFile {
        /// The `-c` file, or `--tls-cert`/`--tls-key` when the flag named the file.
        config: String,
        field: &'static str,
        file: PathBuf,
        message: String,
    },
    #[error("zenoh configuration {config}: {message}")]
    Security { config: String, message: String },
    #[error(
        "{endpoint} leaves loopback, but {missing}: anyone who can reach this process could \
         put setpoints, motor commands or e-stops. Give it the role file of config/security/ \
         (-c, docs/security.md) or a deployment file (--deployment), or --insecure to start \
         like this anyway"
    )]
    Exposed { endpoint: String, missing: String },
    #[error(transparent)]
    Prefix(#[from] KeyError),
}

fn parse_endpoints(flag: &'static str, values: &[String]) -> Result<Vec<String>, SessionError> {
    values
        .iter()
        .map(|value| {
            value
                .parse::<EndPoint>()
                .map(|endpoint| endpoint.to_string())
                .map_err(|e| SessionError::BadEndpoint {
                    flag,
                    value: value.clone(),
                    message: e.to_string(),
                })
        })
        .collect()
}

fn set(config: &mut zenoh::Config, key: &'static str, value: String) -> Result<(), SessionError> {
    config
        .insert_json5(key, &value)
        .map_err(|e| SessionError::Setting {
            key,
            value,
            message: e.to_string(),
        })
}

fn json_list(items: &[String]) -> String {
    // A list of strings is always serialisable; the fallback is never taken.
    serde_json::to_string(items).unwrap_or_else(|_| String::from("[]"))
}

impl ZenohArgs {
    /// The key expressions under `--prefix`.
    pub fn keys(&self) -> Result<Keys, KeyError> {
        Keys::new(&self.prefix)
    }

    /// The session configuration for a process in `role` (see the module documentation
    /// for the defaults and how flags and a file combine).
    pub fn to_config(&self, role: Role) -> Result<zenoh::Config, SessionError> {
        let listen = parse_endpoints("--listen", &self.listen)?;
        let connect = parse_endpoints("--connect", &self.connect)?;
        if self.lease_ms == Some(0) {
            return Err(SessionError::BadLease(0));
        }
        let from_file = self.zenoh_config.is_some();
        let mut config = match &self.zenoh_config {
            Some(path) => zenoh::Config::from_file(path).map_err(|e| SessionError::ConfigFile {
                path: path.clone(),
                message: e.to_string(),
            })?,
            None => zenoh::Config::default(),
        };

        let mode = match (self.mode, from_file) {
            (Some(mode), _) => Some(mode),
            (None, false) if role == Role::Tool && listen.is_empty() => Some(ZenohMode::Client),
            (None, false) => Some(ZenohMode::Peer),
            (None, true) => None,
        };
        if let Some(mode) = mode {
            set(&mut config, "mode", format!("{:?}", mode.as_str()))?;
        }
        // The mode that will be in force, for the defaults below (a file's own mode only
        // matters when no defaults are applied).
        let effective_mode = mode.unwrap_or(ZenohMode::Peer);

        let listen = if !listen.is_empty() || from_file {
            listen
        } else {
            match (effective_mode, role) {
                (ZenohMode::Client, _) => Vec::new(),
                (_, Role::Hub) => vec![DEFAULT_HUB_ENDPOINT.to_owned()],
                (_, Role::Member | Role::Tool) => vec![DEFAULT_MEMBER_LISTEN.to_owned()],
            }
        };
        let connect = if !connect.is_empty() || from_file {
            connect
        } else {
            match (effective_mode, role) {
                (ZenohMode::Client, _) | (_, Role::Member | Role::Tool) => {
                    vec![DEFAULT_HUB_ENDPOINT.to_owned()]
                }
                (_, Role::Hub) => Vec::new(),
            }
        };
        // With a file, empty lists mean "not given": the file's endpoints stay.
        if !listen.is_empty() || !from_file {
            set(&mut config, "listen/endpoints", json_list(&listen))?;
        }
        if !connect.is_empty() || !from_file {
            set(&mut config, "connect/endpoints", json_list(&connect))?;
        }

        if self.multicast_scouting || !from_file {
            set(
                &mut config,
                "scouting/multicast/enabled",
                self.multicast_scouting.to_string(),
            )?;
        }

        let lease_ms = match (self.lease_ms, from_file) {
            (Some(ms), _) => Some(ms),
            (None, false) => Some(DEFAULT_LEASE_MS),
            (None, true) => None,
        };
        if let Some(ms) = lease_ms {
            set(&mut config, "transport/link/tx/lease", ms.to_string())?;
        }

        if !from_file {
            set(
                &mut config,
                "transport/link/tx/queue/size/real_time",
                DEFAULT_REAL_TIME_QUEUE_BATCHES.to_string(),
            )?;
            set(
                &mut config,
                "connect/retry",
                format!(
                    "{{ period_init_ms: {CONNECT_RETRY_INIT_MS}, period_max_ms: {CONNECT_RETRY_MAX_MS}, period_increase_factor: 2 }}"
                ),
            )?;
        }
        if self.lowlatency {
            set(
                &mut config,
                "transport/unicast/lowlatency",
                String::from("true"),
            )?;
            set(
                &mut config,
                "transport/unicast/qos/enabled",
                String::from("false"),
            )?;
        }
        self.apply_security(&mut config)?;
        self.check_exposure(&config)?;
        Ok(config)
    }

    /// How the links of a process in `role` are protected ([`LinkSecurity`]); the same
    /// refusals as [`Self::to_config`].
    pub fn link_security(&self, role: Role) -> Result<LinkSecurity, SessionError> {
        let config = self.to_config(role)?;
        Ok(if missing_protection(&config).is_empty() {
            LinkSecurity::Secured
        } else if matches!(exposure(&config), Exposure::Local) {
            LinkSecurity::Loopback
        } else {
            LinkSecurity::Insecure
        })
    }

    /// Refuses a configuration that leaves loopback unprotected, unless `--insecure`.
    fn check_exposure(&self, config: &zenoh::Config) -> Result<(), SessionError> {
        match exposure(config) {
            Exposure::Exposed {
                endpoint,
                missing: Some(missing),
            } if !self.insecure => Err(SessionError::Exposed { endpoint, missing }),
            _ => Ok(()),
        }
    }

    /// Where the configuration came from, for error messages.
    fn config_source(&self) -> String {
        match &self.zenoh_config {
            Some(path) => path.display().to_string(),
            None => String::from("(built-in defaults)"),
        }
    }

    /// The TLS part of the configuration: `--tls-cert`/`--tls-key` replace the file's
    /// identity, relative paths in the file are taken from the file's directory, every
    /// file named is checked to be readable PEM now (zenoh itself reads them only when a
    /// link is made, so a missing key would otherwise show as a member that silently
    /// never connects), and the combinations that cannot work are refused with the
    /// field to fix (module documentation, "Security").
    fn apply_security(&self, config: &mut zenoh::Config) -> Result<(), SessionError> {
        let source = self.config_source();
        let base = self
            .zenoh_config
            .as_ref()
            .and_then(|path| path.parent())
            .map(Path::to_path_buf)
            .unwrap_or_default();
        let identity = [
            ("root_ca_certificate", &self.tls_ca),
            ("listen_certificate", &self.tls_cert),
            ("connect_certificate", &self.tls_cert),
            ("listen_private_key", &self.tls_key),
            ("connect_private_key", &self.tls_key),
        ];
        for (field, key) in TLS_FILE_FIELDS {
            let from_flag = identity
                .iter()
                .find(|(f, _)| *f == field)
                .and_then(|(_, flag)| flag.as_ref());
            let (file, origin) = match from_flag {
                Some(path) => (
                    path.clone(),
                    if field.ends_with("private_key") {
                        "--tls-key"
                    } else if field == "root_ca_certificate" {
                        "--tls-ca"
                    } else {
                        "--tls-cert"
                    }
                    .to_owned(),
                ),
                None => match get_string(config, key) {
                    Some(value) => (base.join(value), source.clone()),
                    None => continue,
                },
            };
            check_pem(&file).map_err(|message| SessionError::TlsFile {
                config: origin,
                field,
                file: file.clone(),
                message,
            })?;
            set(config, key, json_string(&file.to_string_lossy()))?;
        }

        let security = |message: String| SessionError::Security {
            config: source.clone(),
            message,
        };
        let listen = endpoint_strings(config, "listen/endpoints");
        let connect = endpoint_strings(config, "connect/endpoints");
        let tls = |e: &&String| e.starts_with("tls/");
        let has = |field: &str| {
            TLS_FILE_FIELDS
                .iter()
                .find(|(f, _)| *f == field)
                .is_some_and(|(_, key)| get_string(config, key).is_some())
        };
        if let Some(endpoint) = listen.iter().find(tls) {
            for field in ["listen_certificate", "listen_private_key"] {
                if !has(field) {
                    return Err(security(format!(
                        "listens on {endpoint} but transport/link/tls/{field} is not set"
                    )));
                }
            }
        }
        let mtls = get_json(config, "transport/link/tls/enable_mtls") == serde_json::json!(true);
        if mtls {
            // A peer connects to the members gossip tells it of even without a connect
            // endpoint of its own, so mutual TLS always needs the connect identity.
            for field in [
                "root_ca_certificate",
                "connect_certificate",
                "connect_private_key",
            ] {
                if !has(field) {
                    return Err(security(format!(
                        "transport/link/tls/enable_mtls is true but transport/link/tls/{field} is not set"
                    )));
                }
            }
        } else if let Some(endpoint) = connect.iter().find(tls)
            && !has("root_ca_certificate")
        {
            return Err(security(format!(
                "connects to {endpoint} but transport/link/tls/root_ca_certificate is not set \
                 (zenoh would trust the public web CAs instead)"
            )));
        }
        let acl = get_json(config, "access_control");
        let matches_names = acl["subjects"]
            .as_array()
            .is_some_and(|subjects| subjects.iter().any(|s| !s["cert_common_names"].is_null()));
        if acl["enabled"] == serde_json::json!(true) && matches_names && !mtls {
            return Err(security(String::from(
                "access_control matches cert_common_names but transport/link/tls/enable_mtls \
                 is not true: a listener would never see the connecting peer's certificate, \
                 so every peer would get the default permission",
            )));
        }
        Ok(())
    }

    /// Opens a session as [`Self::open`] does, and says how its links are protected:
    /// with `--insecure` off loopback, a warning as `who` on stderr.
    pub fn open_reporting(
        &self,
        role: Role,
        who: &str,
    ) -> Result<(zenoh::Session, LinkSecurity), SessionError> {
        let links = self.link_security(role)?;
        if links == LinkSecurity::Insecure {
            eprintln!(
                "{who}: warning: --insecure: links leave loopback without TLS, mutual \
                 authentication and the access control; anyone who can reach them can put \
                 setpoints, motor commands or e-stops"
            );
        }
        Ok((self.open(role)?, links))
    }

    /// Opens a session with [`Self::to_config`] (synchronous; do not call it from inside
    /// a tokio current-thread runtime).
    pub fn open(&self, role: Role) -> Result<zenoh::Session, SessionError> {
        let config = self.to_config(role)?;
        // A client, unlike a peer, does not open without its router: say which one.
        let client_of = config
            .get_json("mode")
            .is_ok_and(|m| m.trim_matches('"') == ZenohMode::Client.as_str())
            .then(|| config.get_json("connect/endpoints").unwrap_or_default());
        zenoh::open(config)
            .wait()
            .map_err(|e| match (&self.zenoh_config, client_of) {
                (Some(path), _) => {
                    SessionError::Open(format!("{e} (configuration {})", path.display()))
                }
                (None, Some(endpoints)) => SessionError::Open(format!(
                    "{e}: nothing answered at {endpoints}, where this tool connects as a zenoh \
                     client (is `sim-plant run` running there? `-e` names another endpoint)"
                )),
                (None, None) => SessionError::Open(e.to_string()),
            })
    }
}

/// Where a configuration's links can be reached from.
enum Exposure {
    /// Loopback and unix sockets only, no multicast scouting.
    Local,
    /// The first endpoint (or scouting) that leaves loopback, and what protection is
    /// missing (`None`: TLS everywhere, mutual authentication, the ACL on).
    Exposed {
        endpoint: String,
        missing: Option<String>,
    },
}

fn exposure(config: &zenoh::Config) -> Exposure {
    let endpoints = mode_endpoints(config);
    let multicast = get_json(config, "scouting/multicast/enabled") == serde_json::json!(true);
    let first_off = endpoints.iter().find(|e| !is_local_endpoint(e)).cloned();
    let endpoint = match (first_off, multicast) {
        (Some(endpoint), _) => endpoint,
        (None, true) => String::from("multicast scouting"),
        (None, false) => return Exposure::Local,
    };
    let missing = missing_protection(config);
    Exposure::Exposed {
        endpoint,
        missing: (!missing.is_empty()).then(|| missing.join(", ")),
    }
}

/// What a configuration lacks of TLS everywhere, mutual authentication, no multicast
/// scouting and the deny-by-default access control; empty when it has it all.
fn missing_protection(config: &zenoh::Config) -> Vec<String> {
    let endpoints = mode_endpoints(config);
    let multicast = get_json(config, "scouting/multicast/enabled") == serde_json::json!(true);
    let mut missing = Vec::new();
    if let Some(plain) = endpoints.iter().find(|e| !e.starts_with("tls/")) {
        missing.push(format!("{plain} is not TLS"));
    }
    if multicast {
        missing.push(String::from(
            "multicast scouting is on (it joins strangers' sessions)",
        ));
    }
    if get_json(config, "transport/link/tls/enable_mtls") != serde_json::json!(true) {
        missing.push(String::from(
            "TLS without mutual authentication (transport/link/tls/enable_mtls)",
        ));
    }
    let acl = get_json(config, "access_control");
    if acl["enabled"] != serde_json::json!(true) || acl["default_permission"] != "deny" {
        missing.push(String::from(
            "no deny-by-default access control (access_control.enabled, default_permission \"deny\")",
        ));
    }
    missing
}

/// The endpoints a configuration listens on and connects to in its mode: zenoh's
/// defaults are per mode (`{router: [...], peer: [...], client: []}`), and a client
/// listens on none of them.
fn mode_endpoints(config: &zenoh::Config) -> Vec<String> {
    let mode = get_string(config, "mode").unwrap_or_else(|| String::from("peer"));
    let mut out = Vec::new();
    for key in ["listen/endpoints", "connect/endpoints"] {
        let value = get_json(config, key);
        let value = match &value {
            serde_json::Value::Object(by_mode) => by_mode.get(&mode).cloned().unwrap_or_default(),
            _ => value,
        };
        if key == "listen/endpoints" && mode == ZenohMode::Client.as_str() {
            continue;
        }
        if let serde_json::Value::Array(items) = value {
            out.extend(items.iter().filter_map(|v| v.as_str().map(str::to_owned)));
        } else if let serde_json::Value::String(one) = value {
            out.push(one);
        }
    }
    out
}

/// Whether a zenoh endpoint (`proto/address[?metadata][#config]`) stays on this machine:
/// a unix socket, or a loopback address (`127.0.0.0/8`, `::1`, `localhost`). Anything
/// else, the unspecified `0.0.0.0` and `[::]` and host names included, leaves it.
pub fn is_local_endpoint(endpoint: &str) -> bool {
    let Some((proto, rest)) = endpoint.split_once('/') else {
        return false;
    };
    if proto.starts_with("unixsock") {
        return true;
    }
    let address = rest.split(['?', '#']).next().unwrap_or_default();
    let host = match address.strip_prefix('[') {
        Some(v6) => v6.split(']').next().unwrap_or_default(),
        None => address.rsplit_once(':').map_or(address, |(host, _)| host),
    };
    host.eq_ignore_ascii_case("localhost")
        || host
            .parse::<std::net::IpAddr>()
            .is_ok_and(|ip| ip.is_loopback())
}

/// The file fields of zenoh's `transport/link/tls` section, with their configuration keys.
pub const TLS_FILE_FIELDS: [(&str, &str); 5] = [
    (
        "root_ca_certificate",
        "transport/link/tls/root_ca_certificate",
    ),
    (
        "listen_certificate",
        "transport/link/tls/listen_certificate",
    ),
    (
        "listen_private_key",
        "transport/link/tls/listen_private_key",
    ),
    (
        "connect_certificate",
        "transport/link/tls/connect_certificate",
    ),
    (
        "connect_private_key",
        "transport/link/tls/connect_private_key",
    ),
];

fn get_json(config: &zenoh::Config, key: &str) -> serde_json::Value {
    config
        .get_json(key)
        .ok()
        .and_then(|text| serde_json::from_str(&text).ok())
        .unwrap_or(serde_json::Value::Null)
}

fn get_string(config: &zenoh::Config, key: &str) -> Option<String> {
    get_json(config, key).as_str().map(str::to_owned)
}

/// Every endpoint under `key`, whether a plain list or a per-mode object.
fn endpoint_strings(config: &zenoh::Config, key: &str) -> Vec<String> {
    fn collect(value: &serde_json::Value, out: &mut Vec<String>) {
        match value {
            serde_json::Value::String(s) => out.push(s.clone()),
            serde_json::Value::Array(items) => items.iter().for_each(|v| collect(v, out)),
            serde_json::Value::Object(map) => map.values().for_each(|v| collect(v, out)),
            _ => {}
        }
    }
    let mut out = Vec::new();
    collect(&get_json(config, key), &mut out);
    out
}

fn json_string(text: &str) -> String {
    serde_json::Value::String(text.to_owned()).to_string()
}

/// A readable, non-empty PEM file, or why not.
fn check_pem(path: &Path) -> Result<(), String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    if bytes.is_empty() {
        return Err(String::from("the file is empty"));
    }
    if !bytes.windows(11).any(|w| w == b"-----BEGIN ") {
        return Err(String::from("not a PEM file (no -----BEGIN line)"));
    }
    Ok(())
}

/// Waits up to `within` (or until `stop` is set) for the liveliness token `key` to go,
/// as `alive` (a liveliness subscriber covering it) reports; true if it went.
///
/// A process that ends after its last lockstep message keeps its own token until the
/// plant's goes: the message travels on the real-time lane and the token's removal on
/// the control lane, zenoh does not order the two, and a plant that saw the token go
/// first counted the last message as missed.
pub fn token_gone_within(
    alive: &zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>,
    key: &str,
    within: std::time::Duration,
    stop: &std::sync::atomic::AtomicBool,
) -> bool {
    let until = std::time::Instant::now() + within;
    while !stop.load(std::sync::atomic::Ordering::Relaxed) {
        let left = until.saturating_duration_since(std::time::Instant::now());
        if left.is_zero() {
            return false;
        }
        match alive.recv_timeout(left.min(std::time::Duration::from_millis(100))) {
            Ok(Some(sample)) => {
                if sample.kind() == zenoh::sample::SampleKind::Delete
                    && sample.key_expr().as_str() == key
                {
                    return true;
                }
            }
            Ok(None) => {}
            Err(_) => return false,
        }
    }
    false
}

/// A free TCP port on 127.0.0.1 for a hub endpoint, chosen **below the kernel's
/// ephemeral range** (`/proc/sys/net/ipv4/ip_local_port_range`, 32768-60999 by default).
/// A port bound at `:0` and released comes from that range, and before the child that is
/// meant to take it binds it, the kernel may hand it to any other process's outgoing
/// connection or `:0` listener (every Zenoh member listens on `:0`): on a busy machine
/// the hub then cannot bind. Ports below the range are never handed out that way.
///
/// A port is handed out at most once per process: several ports asked for in a row (one
/// per process of a deployment) are all free now, and they must also differ, though
/// none is bound until the processes start.
pub fn free_loopback_port() -> std::io::Result<u16> {
    static HANDED_OUT: std::sync::Mutex<std::collections::BTreeSet<u16>> =
        std::sync::Mutex::new(std::collections::BTreeSet::new());
    let mut handed_out = HANDED_OUT
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let low = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|text| text.split_whitespace().next()?.parse::<u16>().ok())
        .unwrap_or(32768);
    let (first, last) = (10_000u16, low.saturating_sub(1).max(10_001));
    let span = u64::from(last - first);
    // A different start per process and call, so concurrent callers rarely meet.
    let seed = u64::from(std::process::id())
        ^ std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| u64::from(d.subsec_nanos()));
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    for _ in 0..256 {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let port = first + u16::try_from(x % span).unwrap_or(0);
        if !handed_out.contains(&port) && std::net::TcpListener::bind(("127.0.0.1", port)).is_ok() {
            handed_out.insert(port);
            return Ok(port);
        }
    }
    Err(std::io::Error::new(
        std::io::ErrorKind::AddrInUse,
        format!("no free TCP port on 127.0.0.1 in {first}..{last} after 256 tries"),
    ))
}

/// Why [`ask_json`] got no answer.
#[derive(Debug, Error)]
pub enum AskError {
    #[error("sending the query on {key}: {message}")]
    Query { key: String, message: String },
    #[error("the {who}'s answer on {key} is not text: {message}")]
    NotText {
        who: String,
        key: String,
        message: String,
    },
    #[error("the {who}'s answer on {key} is not JSON: {source}")]
    NotJson {
        who: String,
        key: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("the {who} answered on {key} with an error: {message}")]
    Refused {
        who: String,
        key: String,
        message: String,
    },
    #[error("no {who} answered on {key} within {timeout_ms} ms")]
    NoAnswer {
        who: String,
        key: String,
        timeout_ms: u128,
    },
}

/// Queries `key` (with `payload`, if any) until the first JSON answer, retrying in
/// slices of at most `slice` until `timeout`: a fresh peer needs a moment to learn the
/// queryable through gossip. `who` names the answering process in errors. The operator
/// tools (`supervisor status`, `joint-agent tune`, ...) use it.
pub fn ask_json(
    session: &zenoh::Session,
    key: &str,
    payload: Option<&[u8]>,
    timeout: std::time::Duration,
    slice: std::time::Duration,
    who: &str,
) -> Result<serde_json::Value, AskError> {
    let give_up = std::time::Instant::now() + timeout;
    loop {
        let mut get = session.get(key).timeout(timeout.min(slice));
        if let Some(bytes) = payload {
            get = get.payload(bytes.to_vec());
        }
        let replies = get.wait().map_err(|e| AskError::Query {
            key: key.to_owned(),
            message: e.to_string(),
        })?;
        // zenoh's own end of a query no queryable finished in time is no answer in this
        // slice (an ACL that dropped the query on the way looks like this), not a refusal
        // by the process asked.
        if let Ok(reply) = replies.recv()
            && !reply
                .result()
                .is_err_and(|e| e.payload().try_to_string().is_ok_and(|t| t == "Timeout"))
        {
            match reply.result() {
                Ok(sample) => {
                    let text = sample
                        .payload()
                        .try_to_string()
                        .map_err(|e| AskError::NotText {
                            who: who.to_owned(),
                            key: key.to_owned(),
                            message: e.to_string(),
                        })?;
                    return serde_json::from_str(&text).map_err(|source| AskError::NotJson {
                        who: who.to_owned(),
                        key: key.to_owned(),
                        source,
                    });
                }
                Err(e) => {
                    return Err(AskError::Refused {
                        who: who.to_owned(),
                        key: key.to_owned(),
                        message: e.payload().try_to_string().unwrap_or_default().into_owned(),
                    });
                }
            }
        }
        if std::time::Instant::now() >= give_up {
            return Err(AskError::NoAnswer {
                who: who.to_owned(),
                key: key.to_owned(),
                timeout_ms: timeout.as_millis(),
            });
        }
    }
}

/// Closes `session`, giving up after `within`: zenoh's close can hang under packet loss,
/// and its own close timeout is only settable with its unstable features.
/// Close runs on a thread of its own that is left behind if it hangs; returning from
/// `main` then ends the process. Says on stderr, as `who`, what went wrong.
pub fn close_within(session: zenoh::Session, within: std::time::Duration, who: &str) {
    use zenoh::Wait;
    let (done_tx, done_rx) = std::sync::mpsc::sync_channel(1);
    let spawned = std::thread::Builder::new()
        .name(String::from("zenoh-close"))
        .spawn(move || {
            let result = session.close().wait();
            // The receiver may have given up already; nothing to do then.
            let _ = done_tx.send(result.map_err(|e| e.to_string()));
        });
    match spawned {
        Ok(_) => match done_rx.recv_timeout(within) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => eprintln!("{who}: warning: closing the zenoh session: {e}"),
            Err(_) => eprintln!("{who}: warning: the zenoh session did not close in time"),
        },
        Err(e) => eprintln!("{who}: warning: cannot start the close thread: {e}"),
    }
}
