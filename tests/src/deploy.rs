//! `exo-lab deploy`: what a deployment file (`zenoh_driver::deployment`) needs beyond
//! its structure. [`check`] reads every file it names (the role files and their ACL, the
//! CA and each identity's certificate and key) and the scenario it runs; [`make_certs`]
//! makes the CA and one certificate per identity in Rust; [`units`] writes a systemd
//! unit per process; [`show`] the exact command lines.

use std::collections::BTreeSet;
use std::net::IpAddr;
use std::path::{Path, PathBuf};
use std::time::{Duration, SystemTime};

use rcgen::{
    BasicConstraints, CertificateParams, DistinguishedName, DnType, ExtendedKeyUsagePurpose, IsCa,
    Issuer, KeyPair, KeyUsagePurpose, SanType,
};
use serde_json::Value;
use thiserror::Error;
use zenoh_driver::deployment::{Deployment, ProcessKind, ProcessSpec};

/// A certificate closer than this to its end is reported (not a problem yet).
pub const EXPIRY_WARNING: Duration = Duration::from_secs(30 * 24 * 3600);

#[derive(Debug, Error)]
pub enum DeployError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("making the certificate of {identity}: {message}")]
    Certificate { identity: String, message: String },
    #[error("{0}")]
    Deployment(#[from] zenoh_driver::deployment::DeploymentError),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DeployError + '_ {
    move |source| DeployError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What [`check`] found: problems (the deployment cannot work) and warnings.
#[derive(Debug, Default, Clone, PartialEq, Eq)]
pub struct CheckReport {
    pub problems: Vec<String>,
    pub warnings: Vec<String>,
}

/// Everything wrong with `deployment` and the files it names, at time `now`.
pub fn check(
    deployment: &Deployment,
    config: &protocol::SystemConfig,
    now: SystemTime,
) -> CheckReport {
    let mut report = CheckReport {
        problems: deployment.problems(),
        warnings: Vec::new(),
    };
    check_scenario(deployment, config, &mut report);
    check_roles(deployment, &mut report);
    check_certs(deployment, now, &mut report);
    report
}

fn check_scenario(d: &Deployment, config: &protocol::SystemConfig, report: &mut CheckReport) {
    let scenario = match sim_plant::Scenario::build(
        &d.file.scenario,
        config,
        &sim_plant::ScenarioOptions::default(),
    ) {
        Ok(scenario) => scenario,
        Err(e) => {
            report
                .problems
                .push(format!("scenario {:?}: {e}", d.file.scenario));
            return;
        }
    };
    let agents: BTreeSet<&str> = d
        .file
        .processes
        .iter()
        .filter(|p| p.run == ProcessKind::Agent)
        .filter_map(|p| p.joint.as_deref())
        .collect();
    for joint in &scenario.joints {
        if !agents.contains(joint.as_str()) {
            report.problems.push(format!(
                "joint {joint} of scenario {} has no agent (run = \"agent\", joint = \"{joint}\")",
                d.file.scenario
            ));
        }
    }
    for joint in agents {
        if !scenario.joints.iter().any(|j| j == joint) {
            report.problems.push(format!(
                "the agent of {joint} has no joint in scenario {} ({})",
                d.file.scenario,
                scenario.joints.join(", ")
            ));
        }
    }
}

/// The role files: each used one loads, protects its links (mutual TLS, the ACL on,
/// deny by default), every role file carries the same ACL, its keys are under the
/// deployment's prefix, and it has a subject for every identity.
fn check_roles(d: &Deployment, report: &mut CheckReport) {
    let roles: BTreeSet<&str> = d.file.processes.iter().map(|p| p.run.role_file()).collect();
    let mut acls: Vec<(String, Value)> = Vec::new();
    for role in roles {
        let path = d.security_dir().join(role);
        let config = match zenoh::Config::from_file(&path) {
            Ok(config) => config,
            Err(e) => {
                report
                    .problems
                    .push(format!("role file {}: {e}", path.display()));
                continue;
            }
        };
        let get = |key: &str| -> Value {
            config
                .get_json(key)
                .ok()
                .and_then(|t| serde_json::from_str(&t).ok())
                .unwrap_or(Value::Null)
        };
        if get("transport/link/tls/enable_mtls") != Value::Bool(true) {
            report.problems.push(format!(
                "role file {}: transport/link/tls/enable_mtls is not true",
                path.display()
            ));
        }
        let acl = get("access_control");
        if acl["enabled"] != Value::Bool(true) || acl["default_permission"] != "deny" {
            report.problems.push(format!(
                "role file {}: the access control is not on with default_permission \"deny\"",
                path.display()
            ));
        }
        acls.push((path.display().to_string(), acl));
    }
    let Some((first_path, acl)) = acls.first() else {
        return;
    };
    for (path, other) in &acls[1..] {
        if other != acl {
            report.problems.push(format!(
                "role files {first_path} and {path} carry different access-control policies"
            ));
        }
    }
    let prefix = format!("{}/", d.file.prefix);
    let foreign: BTreeSet<&str> = acl["rules"]
        .as_array()
        .into_iter()
        .flatten()
        .flat_map(|rule| rule["key_exprs"].as_array().into_iter().flatten())
        .filter_map(Value::as_str)
        .filter(|key| !key.starts_with(&prefix))
        .collect();
    if let Some(key) = foreign.first() {
        report.problems.push(format!(
            "the access control names {key} ({} keys in all) outside the deployment's prefix \
             {}: those processes would be refused everything",
            foreign.len(),
            d.file.prefix
        ));
    }
    let covered: BTreeSet<&str> = acl["policies"]
        .as_array()
        .into_iter()
        .flatten()
        .flat_map(|policy| policy["subjects"].as_array().into_iter().flatten())
        .filter_map(Value::as_str)
        .flat_map(|subject_id| {
            acl["subjects"]
                .as_array()
                .into_iter()
                .flatten()
                .filter(move |s| s["id"] == subject_id)
                .flat_map(|s| s["cert_common_names"].as_array().into_iter().flatten())
                .filter_map(Value::as_str)
        })
        .collect();
    for identity in d.identities() {
        if !covered.contains(identity.as_str()) {
            report.problems.push(format!(
                "identity {identity} is in no policy of the access control ({first_path}): \
                 everything it sends would be dropped"
            ));
        }
    }
}

/// The addresses the identity's processes listen on: its certificate must name them.
fn listen_addresses(d: &Deployment, identity: &str) -> BTreeSet<IpAddr> {
    d.file
        .processes
        .iter()
        .filter(|p| p.identity() == identity && p.run.is_control())
        .filter_map(|p| d.node(&p.node).map(|n| n.address))
        .collect()
}

/// Every address of the nodes the identity runs on, plus loopback: what its certificate
/// carries as subject alternative names.
fn cert_addresses(d: &Deployment, identity: &str) -> BTreeSet<IpAddr> {
    let mut addresses: BTreeSet<IpAddr> = d
        .file
        .processes
        .iter()
        .filter(|p| p.identity() == identity)
        .filter_map(|p| d.node(&p.node).map(|n| n.address))
        .collect();
    addresses.insert(IpAddr::from([127, 0, 0, 1]));
    addresses
}

fn check_certs(d: &Deployment, now: SystemTime, report: &mut CheckReport) {
    let dir = d.certs_dir();
    let ca_path = dir.join("ca.pem");
    let ca_pem = match std::fs::read(&ca_path) {
        Ok(bytes) => bytes,
        Err(e) => {
            report.problems.push(format!(
                "the CA {}: {e} (make the certificates with `exo-lab deploy certs`)",
                ca_path.display()
            ));
            return;
        }
    };
    let ca_der = match x509_parser::pem::parse_x509_pem(&ca_pem) {
        Ok((_, pem)) => pem,
        Err(e) => {
            report.problems.push(format!(
                "the CA {}: not a PEM certificate: {e}",
                ca_path.display()
            ));
            return;
        }
    };
    let ca = match ca_der.parse_x509() {
        Ok(ca) => ca,
        Err(e) => {
            report
                .problems
                .push(format!("the CA {}: {e}", ca_path.display()));
            return;
        }
    };
    validity(&ca_path, &ca, now, report);
    for identity in d.identities() {
        let cert_path = dir.join(format!("{identity}.pem"));
        let key_path = dir.join(format!("{identity}.key"));
        match std::fs::read_to_string(&key_path) {
            Ok(text) if text.contains("-----BEGIN PRIVATE KEY-----") => {}
            Ok(_) => report.problems.push(format!(
                "{identity}'s key {}: not a PKCS#8 PEM key (what zenoh reads)",
                key_path.display()
            )),
            Err(e) => report
                .problems
                .push(format!("{identity}'s key {}: {e}", key_path.display())),
        }
        let bytes = match std::fs::read(&cert_path) {
            Ok(bytes) => bytes,
            Err(e) => {
                report.problems.push(format!(
                    "{identity}'s certificate {}: {e} (make it with `exo-lab deploy certs`)",
                    cert_path.display()
                ));
                continue;
            }
        };
        let pem = match x509_parser::pem::parse_x509_pem(&bytes) {
            Ok((_, pem)) => pem,
            Err(e) => {
                report.problems.push(format!(
                    "{identity}'s certificate {}: not PEM: {e}",
                    cert_path.display()
                ));
                continue;
            }
        };
        let cert = match pem.parse_x509() {
            Ok(cert) => cert,
            Err(e) => {
                report.problems.push(format!(
                    "{identity}'s certificate {}: {e}",
                    cert_path.display()
                ));
                continue;
            }
        };
        validity(&cert_path, &cert, now, report);
        let cn: Vec<&str> = cert
            .subject()
            .iter_common_name()
            .filter_map(|a| a.as_str().ok())
            .collect();
        if cn != [identity.as_str()] {
            report.problems.push(format!(
                "{}: its common name is {cn:?}, not {identity:?}: the access control would \
                 not know it",
                cert_path.display()
            ));
        }
        if cert.verify_signature(Some(ca.public_key())).is_err() {
            report.problems.push(format!(
                "{}: not signed by the CA {}",
                cert_path.display(),
                ca_path.display()
            ));
        }
        let sans: BTreeSet<IpAddr> = cert
            .subject_alternative_name()
            .ok()
            .flatten()
            .into_iter()
            .flat_map(|ext| ext.value.general_names.iter())
            .filter_map(|name| match name {
                x509_parser::extensions::GeneralName::IPAddress(bytes) => ip_of(bytes),
                _ => None,
            })
            .collect();
        for address in listen_addresses(d, &identity) {
            if !sans.contains(&address) {
                report.problems.push(format!(
                    "{}: does not name {address}, where {identity} listens: a process \
                     connecting to it checks the address against the certificate",
                    cert_path.display()
                ));
            }
        }
    }
}

fn ip_of(bytes: &[u8]) -> Option<IpAddr> {
    match bytes.len() {
        4 => <[u8; 4]>::try_from(bytes).ok().map(IpAddr::from),
        16 => <[u8; 16]>::try_from(bytes).ok().map(IpAddr::from),
        _ => None,
    }
}

fn validity(
    path: &Path,
    cert: &x509_parser::certificate::X509Certificate<'_>,
    now: SystemTime,
    report: &mut CheckReport,
) {
    let now_s = now
        .duration_since(SystemTime::UNIX_EPOCH)
        .map_or(0, |d| i64::try_from(d.as_secs()).unwrap_or(i64::MAX));
    let validity = cert.validity();
    let (from, to) = (
        validity.not_before.timestamp(),
        validity.not_after.timestamp(),
    );
    if now_s < from {
        report.problems.push(format!(
            "{}: not valid before {} (is this node's clock right?)",
            path.display(),
            validity.not_before
        ));
    } else if now_s > to {
        report.problems.push(format!(
            "{}: expired on {}",
            path.display(),
            validity.not_after
        ));
    } else if to - now_s < i64::try_from(EXPIRY_WARNING.as_secs()).unwrap_or(i64::MAX) {
        report.warnings.push(format!(
            "{}: expires on {}",
            path.display(),
            validity.not_after
        ));
    }
}

/// What [`make_certs`] wrote.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct MadeCerts {
    pub dir: PathBuf,
    /// The CA was made now (else the one in the directory signed them).
    pub new_ca: bool,
    pub identities: Vec<String>,
}

/// Makes (or keeps) the CA in `out` and one certificate and key per identity of the
/// deployment, valid `cert_days` from `now`: ECDSA P-256 keys in PKCS#8 (mode 600),
/// the CN the identity, the subject alternative names every address of the identity's
/// nodes plus 127.0.0.1 and localhost, for server and client authentication.
pub fn make_certs(d: &Deployment, out: &Path, now: SystemTime) -> Result<MadeCerts, DeployError> {
    std::fs::create_dir_all(out).map_err(io(out))?;
    let not_before = time::OffsetDateTime::from(now) - time::Duration::minutes(5);
    let not_after =
        time::OffsetDateTime::from(now) + time::Duration::days(i64::from(d.file.cert_days));
    let cert_error = |identity: &str| {
        let identity = identity.to_owned();
        move |e: rcgen::Error| DeployError::Certificate {
            identity,
            message: e.to_string(),
        }
    };
    let (ca_pem_path, ca_key_path) = (out.join("ca.pem"), out.join("ca.key"));
    let existing = std::fs::read_to_string(&ca_pem_path)
        .ok()
        .zip(std::fs::read_to_string(&ca_key_path).ok());
    let new_ca = existing.is_none();
    let issuer = match existing {
        Some((pem, key)) => {
            let key = KeyPair::from_pem(&key).map_err(cert_error("the CA"))?;
            Issuer::from_ca_cert_pem(&pem, key).map_err(cert_error("the CA"))?
        }
        None => {
            let key = KeyPair::generate().map_err(cert_error("the CA"))?;
            let mut params =
                CertificateParams::new(Vec::<String>::new()).map_err(cert_error("the CA"))?;
            let mut name = DistinguishedName::new();
            name.push(DnType::CommonName, format!("{}-ca", d.file.prefix));
            params.distinguished_name = name;
            params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
            params.key_usages = vec![KeyUsagePurpose::KeyCertSign, KeyUsagePurpose::CrlSign];
            params.not_before = not_before;
            params.not_after = not_after;
            let cert = params.self_signed(&key).map_err(cert_error("the CA"))?;
            write_file(&ca_pem_path, cert.pem().as_bytes(), 0o644)?;
            write_file(&ca_key_path, key.serialize_pem().as_bytes(), 0o600)?;
            Issuer::new(params, key)
        }
    };
    let mut identities = Vec::new();
    for identity in d.identities() {
        let key = KeyPair::generate().map_err(cert_error(&identity))?;
        let mut params = CertificateParams::new(vec![String::from("localhost")])
            .map_err(cert_error(&identity))?;
        for address in cert_addresses(d, &identity) {
            params.subject_alt_names.push(SanType::IpAddress(address));
        }
        let mut name = DistinguishedName::new();
        name.push(DnType::CommonName, identity.clone());
        params.distinguished_name = name;
        params.is_ca = IsCa::ExplicitNoCa;
        params.key_usages = vec![KeyUsagePurpose::DigitalSignature];
        params.extended_key_usages = vec![
            ExtendedKeyUsagePurpose::ServerAuth,
            ExtendedKeyUsagePurpose::ClientAuth,
        ];
        params.not_before = not_before;
        params.not_after = not_after;
        let cert = params
            .signed_by(&key, &issuer)
            .map_err(cert_error(&identity))?;
        write_file(
            &out.join(format!("{identity}.pem")),
            cert.pem().as_bytes(),
            0o644,
        )?;
        write_file(
            &out.join(format!("{identity}.key")),
            key.serialize_pem().as_bytes(),
            0o600,
        )?;
        identities.push(identity);
    }
    Ok(MadeCerts {
        dir: out.to_path_buf(),
        new_ca,
        identities,
    })
}

fn write_file(path: &Path, bytes: &[u8], mode: u32) -> Result<(), DeployError> {
    use std::io::Write;
    use std::os::unix::fs::OpenOptionsExt;
    let mut file = std::fs::OpenOptions::new()
        .write(true)
        .create(true)
        .truncate(true)
        .mode(mode)
        .open(path)
        .map_err(io(path))?;
    file.write_all(bytes).map_err(io(path))?;
    // An existing file keeps its mode through open: set it.
    std::fs::set_permissions(path, std::os::unix::fs::PermissionsExt::from_mode(mode))
        .map_err(io(path))
}

/// The systemd unit name of a process: `rehabexos-agent-J1.service`.
pub fn unit_name(process: &ProcessSpec) -> String {
    match &process.joint {
        Some(joint) => format!("rehabexos-{}-{joint}.service", process.run.as_str()),
        None => format!("rehabexos-{}.service", process.run.as_str()),
    }
}

/// The systemd unit of a control process, which runs it from the deployment file
/// `deployment_path` (as installed on the node) with the binaries in `bin_dir`.
pub fn unit(
    d: &Deployment,
    process: &ProcessSpec,
    deployment_path: &Path,
    bin_dir: &Path,
) -> String {
    let [program, subcommand] = Deployment::program(process);
    let node = d.node(&process.node);
    let after: &[&str] = match process.run {
        ProcessKind::Plant => &[],
        ProcessKind::Supervisor => &["rehabexos-plant.service"],
        _ => &["rehabexos-plant.service", "rehabexos-supervisor.service"],
    };
    let mut exec = vec![
        bin_dir.join(program).to_string_lossy().into_owned(),
        subcommand.to_owned(),
        String::from("--deployment"),
        deployment_path.to_string_lossy().into_owned(),
        String::from("--node"),
        process.node.clone(),
    ];
    if let Some(joint) = &process.joint {
        exec.extend([String::from("--joint"), joint.clone()]);
    }
    let exec: Vec<String> = exec
        .iter()
        .map(|w| zenoh_driver::deployment::shell_quote(w))
        .collect();
    let mut text = format!(
        "# Made by `exo-lab deploy units` from {}.\n[Unit]\nDescription=rehabexos-control: {}\n\
         Wants=network-online.target\nAfter=network-online.target",
        d.path.display(),
        process.label()
    );
    for unit in after {
        text.push(' ');
        text.push_str(unit);
    }
    text.push_str("\n\n[Service]\nType=simple\n");
    text.push_str(&format!("ExecStart={}\n", exec.join(" ")));
    // The fault tests check that a restarted agent, plant or supervisor stays off.
    text.push_str(
        "# A restarted process comes up with the torque off and stays so until the operator's\n\
         # reset: restarting it does not put torque on the arm.\n\
         Restart=on-failure\nRestartSec=1\n",
    );
    if let Some(priority) = process.rt_priority.or(node.and_then(|n| n.rt_priority)) {
        text.push_str(&format!("LimitRTPRIO={priority}\nLimitMEMLOCK=infinity\n"));
    }
    if let Some(cpus) = process.cpus.as_ref().or(node.and_then(|n| n.cpus.as_ref())) {
        text.push_str(&format!("CPUAffinity={}\n", cpus.replace(',', " ")));
    }
    text.push_str("\n[Install]\nWantedBy=multi-user.target\n");
    text
}

/// Writes [`unit`] for every control process into `out/<node>/`; returns the paths.
pub fn write_units(
    d: &Deployment,
    out: &Path,
    deployment_path: &Path,
    bin_dir: &Path,
) -> Result<Vec<PathBuf>, DeployError> {
    let mut written = Vec::new();
    for process in d.file.processes.iter().filter(|p| p.run.is_control()) {
        let dir = out.join(&process.node);
        std::fs::create_dir_all(&dir).map_err(io(&dir))?;
        let path = dir.join(unit_name(process));
        write_file(
            &path,
            unit(d, process, deployment_path, bin_dir).as_bytes(),
            0o644,
        )?;
        written.push(path);
    }
    Ok(written)
}

/// `deploy show`: each process of `node` (every node's when `None`) with its command line.
pub fn show(d: &Deployment, node: Option<&str>) -> Result<String, DeployError> {
    if let Some(name) = node
        && d.node(name).is_none()
    {
        let names: Vec<&str> = d.file.nodes.iter().map(|n| n.name.as_str()).collect();
        return Err(DeployError::Deployment(
            zenoh_driver::deployment::DeploymentError::NoProcess {
                file: d.path.clone(),
                message: format!("no node {name:?} (nodes: {})", names.join(", ")),
            },
        ));
    }
    let mut text = String::new();
    for process in d
        .file
        .processes
        .iter()
        .filter(|p| node.is_none_or(|n| p.node == n))
    {
        text.push_str(&format!(
            "# {}\n{}\n",
            process.label(),
            d.command_line(process)
        ));
    }
    Ok(text)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests;
