use super::*;

/// The example of docs/deployment.md: six nodes, the paper's four joints.
pub(crate) const EXAMPLE: &str = r#"
prefix = "rehabexos"
timing = "realtime"
scenario = "arm-hold"
security_dir = "security"
certs_dir = "certs"

[[nodes]]
name = "plant"
address = "10.213.0.1"
rt_priority = 80

[[nodes]]
name = "supervisor"
address = "10.213.0.2"

[[nodes]]
name = "ag1"
address = "10.213.0.11"
cpus = "1"

[[nodes]]
name = "ag2"
address = "10.213.0.13"

[[nodes]]
name = "station"
address = "10.213.0.20"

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
args = ["--friction-model"]

[[processes]]
run = "agent"
joint = "J2"
node = "ag1"
port = 7452
rt_priority = 70

[[processes]]
run = "agent"
joint = "J3"
node = "ag2"
port = 7453

[[processes]]
run = "operator"
node = "station"
"#;

fn example() -> Deployment {
    Deployment::parse(Path::new("/etc/rehabexos/deployment.toml"), EXAMPLE).unwrap()
}

fn edited(from: &str, to: &str) -> Deployment {
    assert!(EXAMPLE.contains(from), "{from}");
    Deployment::parse(Path::new("d.toml"), &EXAMPLE.replacen(from, to, 1)).unwrap()
}

fn os(words: &[&str]) -> Vec<OsString> {
    words.iter().map(OsString::from).collect()
}

#[test]
fn the_example_fits_together_and_each_process_gets_its_flags() {
    let d = example();
    assert_eq!(d.problems(), Vec::<String>::new());
    assert_eq!(d.hub_endpoint().as_deref(), Some("tls/10.213.0.1:7448"));
    let j2 = d.process("ag1", ProcessKind::Agent, Some("J2")).unwrap();
    assert_eq!(
        d.command_line(j2),
        "joint-agent run --prefix rehabexos -c /etc/rehabexos/security/agent.json5 \
         --tls-ca /etc/rehabexos/certs/ca.pem --tls-cert /etc/rehabexos/certs/agent-J2.pem \
         --tls-key /etc/rehabexos/certs/agent-J2.key -l tls/10.213.0.11:7452 \
         -e tls/10.213.0.1:7448 --timing realtime --joint J2 --rt-priority 70 --cpus 1"
    );
    let plant = d.plant().unwrap();
    let words = d.flags(plant).words();
    assert!(
        !words.contains(&String::from("-e")),
        "the hub connects nowhere"
    );
    assert!(words.windows(2).any(|w| w == ["--scenario", "arm-hold"]));
    assert!(words.windows(2).any(|w| w == ["--rt-priority", "80"]));
    let station = d.process("station", ProcessKind::Operator, None).unwrap();
    assert_eq!(station.identity(), "supervisor");
    let line = d.command_line(station);
    assert!(
        line.starts_with("supervisor status --prefix rehabexos"),
        "{line}"
    );
    assert!(
        line.contains("-l tls/10.213.0.20:0") && !line.contains("--timing"),
        "{line}"
    );
    assert_eq!(
        d.identities().into_iter().collect::<Vec<_>>(),
        ["agent-J1", "agent-J2", "agent-J3", "plant", "supervisor"]
    );
}

#[test]
fn unknown_fields_and_bad_values_are_refused_by_name() {
    let err = Deployment::parse(
        Path::new("d.toml"),
        &EXAMPLE.replacen("port = 7448", "prot = 7448", 1),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("d.toml") && err.contains("prot"), "{err}");
    let err = Deployment::parse(
        Path::new("d.toml"),
        &EXAMPLE.replacen("10.213.0.1\"", "10.213.0.300\"", 1),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("address"), "{err}");
    let err = Deployment::parse(
        Path::new("d.toml"),
        &EXAMPLE.replacen("run = \"plant\"", "run = \"drive\"", 1),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("drive"), "{err}");
    let err = Deployment::parse(Path::new("d.toml"), "nodes = []\n")
        .unwrap_err()
        .to_string();
    assert!(err.contains("security_dir"), "{err}");
}

#[test]
fn every_structural_problem_is_named() {
    let cases = [
        (
            "joint = \"J2\"",
            "joint = \"J1\"",
            "joint J1 has two agents",
        ),
        ("port = 7452", "port = 7451", "both listen on port 7451"),
        ("port = 7453", "port = 0", "port 0"),
        (
            "run = \"supervisor\"",
            "run = \"agent\"",
            "no supervisor process",
        ),
        ("node = \"ag2\"", "node = \"ag3\"", "no node \"ag3\""),
        ("10.213.0.13", "10.213.0.11", "the same address 10.213.0.11"),
        ("10.213.0.20", "127.0.0.1", "loopback"),
        ("cpus = \"1\"", "cpus = \"1-x\"", "cpus \"1-x\""),
        ("rt_priority = 70", "rt_priority = 100", "rt_priority 100"),
        ("joint = \"J3\"", "joint = \"K3\"", "joint \"K3\""),
        ("prefix = \"rehabexos\"", "prefix = \"a/*\"", "prefix"),
    ];
    for (from, to, problem) in cases {
        let problems = edited(from, to).problems();
        assert!(
            problems.iter().any(|p| p.contains(problem)),
            "{from} -> {to}: {problems:?}"
        );
    }
    let problems = edited(
        "run = \"operator\"\nnode = \"station\"",
        "run = \"operator\"\nnode = \"station\"\nport = 7460",
    )
    .problems();
    assert!(
        problems.iter().any(|p| p.contains("does not listen")),
        "{problems:?}"
    );
    let err = edited("port = 7452", "port = 7451")
        .validate()
        .unwrap_err()
        .to_string();
    assert!(err.starts_with("deployment file d.toml: "), "{err}");
}

#[test]
fn expand_args_inserts_the_processes_flags_and_explicit_ones_win() {
    let dir = std::env::temp_dir().join(format!("rehabexos-deploy-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("deployment.toml");
    std::fs::write(&file, EXAMPLE).unwrap();
    let file = file.to_string_lossy().into_owned();
    // Without --deployment, nothing changes.
    let plain = os(&["joint-agent", "run", "--joint", "J1"]);
    assert_eq!(
        expand_args(plain.clone(), Program::JointAgent).unwrap(),
        plain
    );

    let argv = os(&[
        "joint-agent",
        "run",
        "--deployment",
        &file,
        "--node",
        "ag1",
        "--joint",
        "J1",
        "-l",
        "tls/10.213.0.11:9000",
        "--rt-priority",
        "10",
    ]);
    let out: Vec<String> = expand_args(argv, Program::JointAgent)
        .unwrap()
        .iter()
        .map(|w| w.to_string_lossy().into_owned())
        .collect();
    assert_eq!(&out[..2], ["joint-agent", "run"]);
    let count = |flag: &str| out.iter().filter(|w| *w == flag).count();
    assert_eq!(count("-l"), 1, "{out:?}");
    assert_eq!(count("--joint"), 1, "{out:?}");
    assert!(
        out.windows(2).any(|w| w == ["-l", "tls/10.213.0.11:9000"]),
        "{out:?}"
    );
    assert!(
        out.windows(2).any(|w| w == ["--rt-priority", "10"]),
        "{out:?}"
    );
    assert!(
        out.windows(2).any(|w| w == ["-e", "tls/10.213.0.1:7448"]),
        "{out:?}"
    );
    assert!(out.iter().any(|w| w == "--friction-model"), "{out:?}");
    assert!(
        out.iter().any(|w| w.ends_with("certs/agent-J1.pem")),
        "{out:?}"
    );

    // Two agents on the node and no --joint: say so.
    let err = expand_args(
        os(&["joint-agent", "run", "--deployment", &file, "--node", "ag1"]),
        Program::JointAgent,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("--joint"), "{err}");
    // A tool on the station: the operator's identity, the hub, its node's address.
    let out = expand_args(
        os(&[
            "supervisor",
            "estop",
            "--deployment",
            &file,
            "--node",
            "station",
        ]),
        Program::Supervisor,
    )
    .unwrap();
    let out: Vec<String> = out
        .iter()
        .map(|w| w.to_string_lossy().into_owned())
        .collect();
    assert!(
        out.iter().any(|w| w.ends_with("certs/supervisor.pem")),
        "{out:?}"
    );
    assert!(!out.iter().any(|w| w == "--timing"), "{out:?}");
    // No --node, or a node without that process.
    let err = expand_args(
        os(&["sim-plant", "run", "--deployment", &file]),
        Program::SimPlant,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("--node"), "{err}");
    let err = expand_args(
        os(&["sim-plant", "run", "--deployment", &file, "--node=ag2"]),
        Program::SimPlant,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("no plant on node \"ag2\""), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn words_are_quoted_for_the_shell_only_when_needed() {
    assert_eq!(shell_quote("tls/10.0.0.1:7448"), "tls/10.0.0.1:7448");
    assert_eq!(
        shell_quote("/etc/my certs/ca.pem"),
        "'/etc/my certs/ca.pem'"
    );
    assert_eq!(shell_quote("it's"), r"'it'\''s'");
    assert_eq!(shell_quote(""), "''");
    assert_eq!(
        tls_endpoint("fd00::1".parse().unwrap(), 7448),
        "tls/[fd00::1]:7448"
    );
}
