//! `exo-lab deploy check|show|units|certs FILE`: a deployment file checked against the
//! files it names, its command lines, its systemd units and its certificates
//! (`rehabexos_tests::deploy`).

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use anyhow::{Context, bail};
use rehabexos_tests::deploy;
use zenoh_driver::deployment::Deployment;

#[derive(Debug, clap::Subcommand)]
pub enum DeployCommand {
    /// Check the file and every file it names: nodes, addresses and ports, the mesh,
    /// an agent for every joint of the scenario, the role files and their ACL (every
    /// identity covered), the CA and each identity's certificate (present, its name,
    /// signed by the CA, not expired, naming its node's address). Each problem is named;
    /// exits non-zero if there is one.
    Check {
        file: PathBuf,
        /// System configuration the scenario is built from (default: the embedded one).
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Print the exact command line of each process on NODE (every node's without it).
    Show {
        file: PathBuf,
        #[arg(long)]
        node: Option<String>,
    },
    /// Write a systemd unit per control process into DIR/<node>/ (real-time limits, CPU
    /// affinity, the order plant, supervisor, agents).
    Units {
        file: PathBuf,
        #[arg(long, value_name = "DIR")]
        out: PathBuf,
        /// Where the deployment file is installed on the nodes (default: this file's
        /// absolute path).
        #[arg(long, value_name = "PATH")]
        installed_at: Option<PathBuf>,
        /// Where the binaries are installed on the nodes.
        #[arg(long, value_name = "DIR", default_value = "/usr/local/bin")]
        bin_dir: PathBuf,
    },
    /// Make the CA (kept if DIR has one) and a certificate and key per identity into DIR
    /// (default: the file's certs_dir), in Rust: no openssl needed. Keep ca.key off the
    /// control computers.
    Certs {
        file: PathBuf,
        #[arg(long, value_name = "DIR")]
        out: Option<PathBuf>,
    },
}

fn load(file: &Path) -> anyhow::Result<Deployment> {
    Ok(Deployment::load(file)?)
}

pub fn deploy(command: &DeployCommand) -> anyhow::Result<()> {
    match command {
        DeployCommand::Check { file, config } => {
            let d = load(file)?;
            let config = protocol::SystemConfig::load(config.as_deref())
                .context("reading the system configuration")?;
            let report = deploy::check(&d, &config, SystemTime::now());
            for warning in &report.warnings {
                eprintln!("exo-lab deploy check: warning: {warning}");
            }
            if report.problems.is_empty() {
                println!(
                    "{}: {} nodes, {} processes, {} identities: fits together",
                    file.display(),
                    d.file.nodes.len(),
                    d.file.processes.len(),
                    d.identities().len()
                );
                Ok(())
            } else {
                for problem in &report.problems {
                    println!("{}: {problem}", file.display());
                }
                bail!("{} problem(s) in {}", report.problems.len(), file.display())
            }
        }
        DeployCommand::Show { file, node } => {
            let d = load(file)?;
            d.validate()?;
            print!("{}", deploy::show(&d, node.as_deref())?);
            Ok(())
        }
        DeployCommand::Units {
            file,
            out,
            installed_at,
            bin_dir,
        } => {
            let d = load(file)?;
            d.validate()?;
            let installed = match installed_at {
                Some(path) => path.clone(),
                None => std::fs::canonicalize(file)
                    .with_context(|| format!("resolving {}", file.display()))?,
            };
            for path in deploy::write_units(&d, out, &installed, bin_dir)? {
                println!("{}", path.display());
            }
            Ok(())
        }
        DeployCommand::Certs { file, out } => {
            let d = load(file)?;
            d.validate()?;
            let dir = out.clone().unwrap_or_else(|| d.certs_dir());
            let made = deploy::make_certs(&d, &dir, SystemTime::now())?;
            println!(
                "{}: {} CA, certificates for {} (valid {} days)",
                made.dir.display(),
                if made.new_ca { "a new" } else { "the existing" },
                made.identities.join(", "),
                d.file.cert_days
            );
            Ok(())
        }
    }
}
