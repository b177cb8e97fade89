//! The command line: `serve` (the default), `certify` and `example`.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};

use crate::certify::RingRegime;

#[derive(Debug, Parser)]
#[command(
    name = "htsched",
    version,
    about = "Drift-aware hyperparameter scheduler and MDP path certificates"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Option<Command>,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Run the HTTP service (the default with no subcommand).
    Serve(ServeArgs),
    /// Certify a path of tabular MDPs given as JSON (SPEC §2.1).
    Certify(CertifyArgs),
    /// Print an example path as JSON.
    Example {
        #[command(subcommand)]
        example: ExampleCommand,
    },
}

#[derive(Debug, Default, Args)]
pub struct ServeArgs {
    /// TOML configuration file (embedded defaults apply without one).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Listen address, overriding the config and HTSCHED_BIND.
    #[arg(long)]
    pub bind: Option<String>,
    /// Data directory, overriding the config and HTSCHED_DATA_DIR.
    #[arg(long)]
    pub data_dir: Option<PathBuf>,
}

#[derive(Debug, Args)]
pub struct CertifyArgs {
    /// The path JSON (`-` for standard input).
    pub path: PathBuf,
    /// Write the certificate JSON here (default: standard output).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Write the self-contained HTML report here.
    #[arg(long)]
    pub report: Option<PathBuf>,
}

#[derive(Debug, Subcommand)]
pub enum ExampleCommand {
    /// The paper's ring path (App. F).
    Ring {
        #[arg(long, value_enum, default_value = "kink")]
        regime: RegimeArg,
        /// Number of states on the ring.
        #[arg(long, default_value_t = 20)]
        n: usize,
        /// Number of knots along τ.
        #[arg(long, default_value_t = 101)]
        k: usize,
    },
}

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum RegimeArg {
    Length,
    Curvature,
    Kink,
}

impl From<RegimeArg> for RingRegime {
    fn from(arg: RegimeArg) -> Self {
        match arg {
            RegimeArg::Length => RingRegime::Length,
            RegimeArg::Curvature => RingRegime::Curvature,
            RegimeArg::Kink => RingRegime::Kink,
        }
    }
}

/// `htsched certify`: compute the certificate with a progress bar on a terminal.
pub fn certify_command(args: &CertifyArgs) -> anyhow_like::Result {
    let _ = args;
    todo!("certificate CLI owner")
}

/// `htsched example ring`: print the path JSON to standard output.
pub fn example_command(example: &ExampleCommand) -> anyhow_like::Result {
    let _ = example;
    todo!("certificate CLI owner")
}

/// CLI commands report errors as text on standard error and exit non-zero.
pub mod anyhow_like {
    pub type Result = std::result::Result<(), Box<dyn std::error::Error + Send + Sync>>;
}
