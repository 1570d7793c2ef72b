use super::*;

/// A deployment of the arm on six nodes, its files in a scratch directory (the shipped
/// role files of config/security, certificates under `certs/`).
struct Scratch {
    dir: PathBuf,
}

const DEPLOYMENT: &str = r#"
scenario = "arm-hold"
security_dir = "SECURITY"
certs_dir = "certs"

[[nodes]]
name = "plant"
address = "10.213.0.1"
rt_priority = 80
cpus = "1"

[[nodes]]
name = "supervisor"
address = "10.213.0.2"

[[nodes]]
name = "ag1"
address = "10.213.0.11"

[[nodes]]
name = "ag2"
address = "10.213.0.13"

[[processes]]
run = "plant"
node = "plant"
port = 7448

[[processes]]
run = "supervisor"
node = "supervisor"
port = 7449

[[processes]]
run = "agent"
joint = "J1"
node = "ag1"
port = 7451

[[processes]]
run = "agent"
joint = "J2"
node = "ag1"
port = 7452

[[processes]]
run = "agent"
joint = "J4"
node = "ag1"
port = 7454

[[processes]]
run = "agent"
joint = "J3"
node = "ag2"
port = 7453

[[processes]]
run = "monitor"
node = "supervisor"
"#;

impl Scratch {
    fn new(name: &str, text: &str) -> Scratch {
        let dir =
            std::env::temp_dir().join(format!("rehabexos-deploy-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let security = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/security");
        let text = text.replace("SECURITY", &security.to_string_lossy());
        std::fs::write(dir.join("deployment.toml"), text).unwrap();
        Scratch { dir }
    }

    fn deployment(&self) -> Deployment {
        Deployment::load(&self.dir.join("deployment.toml")).unwrap()
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        std::fs::remove_dir_all(&self.dir).ok();
    }
}

fn config() -> protocol::SystemConfig {
    protocol::SystemConfig::embedded().unwrap()
}

fn has(report: &CheckReport, what: &str) -> bool {
    report.problems.iter().any(|p| p.contains(what))
}

#[test]
fn certificates_made_in_rust_pass_the_check_and_missing_ones_are_named() {
    let s = Scratch::new("certs", DEPLOYMENT);
    let d = s.deployment();
    let now = SystemTime::now();
    let before = check(&d, &config(), now);
    assert!(has(&before, "the CA"), "{before:?}");
    let made = make_certs(&d, &d.certs_dir(), now).unwrap();
    assert!(made.new_ca);
    assert_eq!(
        made.identities,
        [
            "agent-J1",
            "agent-J2",
            "agent-J3",
            "agent-J4",
            "monitor",
            "plant",
            "supervisor"
        ]
    );
    // Nothing to say of a sound deployment, in either pacing.
    assert_eq!(check(&d, &config(), now), CheckReport::default());
    let mut lockstep = d.clone();
    lockstep.file.timing = protocol::Pacing::Lockstep;
    assert_eq!(check(&lockstep, &config(), now), CheckReport::default());
    // Keys are private to their owner.
    use std::os::unix::fs::PermissionsExt;
    for file in ["ca.key", "agent-J1.key"] {
        let mode = std::fs::metadata(d.certs_dir().join(file))
            .unwrap()
            .permissions()
            .mode();
        assert_eq!(mode & 0o777, 0o600, "{file}");
    }
    // A second run keeps the CA: certificates made before still verify.
    let j1_before = std::fs::read(d.certs_dir().join("plant.pem")).unwrap();
    let again = make_certs(&d, &d.certs_dir(), now).unwrap();
    assert!(!again.new_ca);
    assert_ne!(
        std::fs::read(d.certs_dir().join("plant.pem")).unwrap(),
        j1_before
    );
    assert_eq!(check(&d, &config(), now), CheckReport::default());
    // Near the end of their validity they are reported; past it they are problems.
    let late = now + Duration::from_secs(u64::from(d.file.cert_days) * 86_400 - 86_400);
    let report = check(&d, &config(), late);
    assert!(report.problems.is_empty(), "{report:?}");
    assert!(
        report.warnings.iter().any(|w| w.contains("expires on")),
        "{report:?}"
    );
    let expired = check(
        &d,
        &config(),
        now + Duration::from_secs(u64::from(d.file.cert_days + 1) * 86_400),
    );
    assert!(has(&expired, "plant.pem: expired on"), "{expired:?}");
    // A missing key, a certificate from another CA, a wrong name.
    std::fs::remove_file(d.certs_dir().join("agent-J3.key")).unwrap();
    let other = Scratch::new("other", DEPLOYMENT);
    let od = other.deployment();
    make_certs(&od, &od.certs_dir(), now).unwrap();
    std::fs::copy(
        od.certs_dir().join("agent-J2.pem"),
        d.certs_dir().join("agent-J2.pem"),
    )
    .unwrap();
    std::fs::copy(
        d.certs_dir().join("monitor.pem"),
        d.certs_dir().join("agent-J4.pem"),
    )
    .unwrap();
    let report = check(&d, &config(), now);
    assert!(has(&report, "agent-J3's key"), "{report:?}");
    assert!(
        has(&report, "agent-J2.pem: not signed by the CA"),
        "{report:?}"
    );
    assert!(
        has(&report, "agent-J4.pem: its common name is [\"monitor\"]"),
        "{report:?}"
    );
}

#[test]
fn a_certificate_without_its_nodes_address_and_an_identity_outside_the_acl_are_named() {
    let s = Scratch::new("san", DEPLOYMENT);
    let d = s.deployment();
    let now = SystemTime::now();
    make_certs(&d, &d.certs_dir(), now).unwrap();
    // J3 moves to another node after its certificate was made.
    let moved = Scratch::new("moved", &DEPLOYMENT.replace("10.213.0.13", "10.213.0.23"));
    let md = moved.deployment();
    std::fs::create_dir_all(md.certs_dir()).unwrap();
    for entry in std::fs::read_dir(d.certs_dir()).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), md.certs_dir().join(entry.file_name())).unwrap();
    }
    let report = check(&md, &config(), now);
    assert!(
        has(&report, "agent-J3.pem: does not name 10.213.0.23"),
        "{report:?}"
    );
    // An identity the ACL does not know, and an agent for a joint the arm lacks.
    let stranger = Scratch::new(
        "stranger",
        &DEPLOYMENT.replace(
            "run = \"monitor\"",
            "run = \"monitor\"\nidentity = \"visitor\"",
        ),
    );
    let report = check(&stranger.deployment(), &config(), now);
    assert!(
        has(&report, "identity visitor is in no policy"),
        "{report:?}"
    );
    let short = Scratch::new(
        "short",
        &DEPLOYMENT.replace("joint = \"J4\"", "joint = \"J5\""),
    );
    let report = check(&short.deployment(), &config(), now);
    assert!(
        has(&report, "joint J4 of scenario arm-hold has no agent"),
        "{report:?}"
    );
    assert!(has(&report, "the agent of J5 has no joint"), "{report:?}");
    let prefixed = Scratch::new("prefix", &format!("prefix = \"other\"\n{DEPLOYMENT}"));
    let report = check(&prefixed.deployment(), &config(), now);
    assert!(
        has(&report, "outside the deployment's prefix other"),
        "{report:?}"
    );
}

#[test]
fn units_start_each_process_from_the_deployment_in_order_with_its_limits() {
    let s = Scratch::new("units", DEPLOYMENT);
    let d = s.deployment();
    let out = s.dir.join("units");
    let written = write_units(
        &d,
        &out,
        Path::new("/etc/rehabexos/deployment.toml"),
        Path::new("/usr/local/bin"),
    )
    .unwrap();
    let names: Vec<String> = written
        .iter()
        .map(|p| p.strip_prefix(&out).unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        [
            "plant/rehabexos-plant.service",
            "supervisor/rehabexos-supervisor.service",
            "ag1/rehabexos-agent-J1.service",
            "ag1/rehabexos-agent-J2.service",
            "ag1/rehabexos-agent-J4.service",
            "ag2/rehabexos-agent-J3.service",
        ]
    );
    let plant = std::fs::read_to_string(&written[0]).unwrap();
    assert!(plant.contains("ExecStart=/usr/local/bin/sim-plant run --deployment /etc/rehabexos/deployment.toml --node plant\n"), "{plant}");
    assert!(
        plant.contains("LimitRTPRIO=80\n") && plant.contains("CPUAffinity=1\n"),
        "{plant}"
    );
    assert!(plant.contains("After=network-online.target\n"), "{plant}");
    let j2 = std::fs::read_to_string(&written[3]).unwrap();
    assert!(j2.contains("--node ag1 --joint J2\n"), "{j2}");
    assert!(
        j2.contains(
            "After=network-online.target rehabexos-plant.service rehabexos-supervisor.service\n"
        ),
        "{j2}"
    );
    assert!(
        j2.contains("Restart=on-failure") && !j2.contains("LimitRTPRIO"),
        "{j2}"
    );
    let shown = show(&d, Some("ag1")).unwrap();
    assert_eq!(
        shown
            .lines()
            .filter(|l| l.starts_with("joint-agent run"))
            .count(),
        3,
        "{shown}"
    );
    let err = show(&d, Some("ag9")).unwrap_err().to_string();
    assert!(
        err.contains("no node \"ag9\"") && err.contains("ag1"),
        "{err}"
    );
}
