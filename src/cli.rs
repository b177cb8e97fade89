//! The command line: `serve` (the default), `certify` and `example`.

use std::io::{IsTerminal, Read, Write};
use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};

use crate::certify::report::{self, ReportOptions};
use crate::certify::{self, Progress, RingRegime};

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
    /// Certify a path of tabular MDPs given as JSON (SPEC §2.1) or as a binary path.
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
#[command(after_help = "\
Input formats: a file that starts with the magic `HTSPATH\\0`, or whose name ends in `.htspath`, \
is read as a binary path (a JSON header and raw little-endian float64 arrays; see \
docs/certificates.md, \"Binary paths\"); anything else as the path JSON of SPEC §2.1. Both \
give the same certificate. Standard input (`-`) is told apart by the magic alone.")]
pub struct CertifyArgs {
    /// The path: JSON, or a binary path (`.htspath`); `-` for standard input.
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

/// `htsched certify`: parse and validate the path exactly as `POST /v1/certificates` does,
/// compute the certificate (a progress bar on standard error when it is a terminal), write the
/// JSON to `--out` or standard output and the HTML report to `--report`.
pub fn certify_command(args: &CertifyArgs) -> CommandResult {
    let clock = std::time::Instant::now();
    let bytes = if args.path.as_os_str() == "-" {
        let mut bytes = Vec::new();
        std::io::stdin()
            .read_to_end(&mut bytes)
            .map_err(|e| format!("cannot read the path from standard input: {e}"))?;
        bytes
    } else {
        std::fs::read(&args.path)
            .map_err(|e| format!("cannot read {}: {e}", args.path.display()))?
    };
    let binary = crate::certify::binary::is_binary(&bytes)
        || args
            .path
            .extension()
            .is_some_and(|e| e == crate::certify::binary::EXTENSION);
    let located = |message: &str, field: Option<&str>| match field {
        Some(field) => format!("{}: {message} (field `{field}`)", args.path.display()),
        None => format!("{}: {message}", args.path.display()),
    };
    let input = if binary {
        crate::certify::binary::from_binary(&bytes)
            .map_err(|e| located(&e.to_string(), e.field()))?
    } else {
        crate::certify::PathInput::from_json(&bytes)
            .map_err(|e| located(&e.message, e.field.as_deref()))?
    };
    crate::certify::assess(&input).map_err(|e| format!("{}: {e}", args.path.display()))?;
    // the text of a dense path is ~3× its numbers: do not hold it while the engine runs
    let size_mb = bytes.len() as f64 / 1e6;
    drop(bytes);
    eprintln!(
        "read, parsed and validated {size_mb:.1} MB ({}) in {:.2} s",
        if binary { "binary" } else { "JSON" },
        clock.elapsed().as_secs_f64()
    );
    let bar = std::io::stderr().is_terminal().then(|| {
        let bar = ProgressBar::new(1000);
        bar.set_style(
            ProgressStyle::with_template("certifying [{bar:40}] {percent:>3}% {elapsed_precise}")
                .expect("the template is valid")
                .progress_chars("=> "),
        );
        bar
    });
    let progress = BarProgress(bar.clone());
    let outcome = certify::certify(&input, &progress);
    if let Some(bar) = &bar {
        bar.finish_and_clear();
    }
    let certificate = outcome.map_err(|e| format!("{}: {e}", args.path.display()))?;
    let json = serde_json::to_string_pretty(&certificate)?;
    match &args.out {
        Some(out) => {
            std::fs::write(out, json + "\n")
                .map_err(|e| format!("cannot write {}: {e}", out.display()))?;
            eprintln!("certificate written to {}", out.display());
            eprint!("{}", summary_screen(&certificate));
        }
        None => {
            let mut stdout = std::io::stdout().lock();
            stdout.write_all(json.as_bytes())?;
            stdout.write_all(b"\n")?;
            stdout.flush()?;
        }
    }
    if let Some(path) = &args.report {
        let html = report::render_with(&certificate, &ReportOptions::from_input(&input));
        std::fs::write(path, html).map_err(|e| format!("cannot write {}: {e}", path.display()))?;
        eprintln!("report written to {}", path.display());
    }
    Ok(())
}

/// One screen of what a certificate says: the path, the drift and its three bounds, the kinks and
/// the first origin's tubes (the JSON and the report have the rest).
pub fn summary_screen(c: &certify::output::Certificate) -> String {
    use std::fmt::Write as _;
    let (m, s) = (&c.meta, &c.summary);
    let mut out = String::new();
    let _ = writeln!(
        out,
        "  MDP      S = {}, A = {}, γ = {}, {} evaluation points, {:.0} ms, worst Bellman residual {:.1e}",
        m.n_states,
        m.n_actions,
        m.gamma,
        c.points.len(),
        m.wall_ms,
        m.max_bellman_residual
    );
    let _ = writeln!(
        out,
        "  path     PL {:.4}, Curv {:.4}, Φ {:.4}, regular fraction {:.3}, L_s {:.4}",
        s.pl, s.curv, s.phi, s.regular_fraction, m.lipschitz_scale
    );
    let ratio = |bound: f64| {
        if s.true_drift > 0.0 {
            format!(" ({:.1}× the true drift)", bound / s.true_drift)
        } else {
            String::new()
        }
    };
    let _ = writeln!(
        out,
        "  drift    true ‖Q*_end − Q*_start‖∞ {:.4}; ∫ speed {:.4}{}",
        s.true_drift,
        s.speed_integral,
        ratio(s.speed_integral)
    );
    let _ = writeln!(
        out,
        "  bounds   resolvent {:.4}{}; Theorem 4.4 {:.4}{}",
        s.resolvent_bound,
        ratio(s.resolvent_bound),
        s.theorem_bound,
        ratio(s.theorem_bound)
    );
    let _ = writeln!(out, "  kinks    {}", s.n_kinks);
    for k in c.kinks.iter().take(5) {
        let _ = writeln!(
            out,
            "           τ = {:.6}: states {:?}, action {} → {}, Φ {:.4}",
            k.tau, k.states, k.from_action, k.to_action, k.phi
        );
    }
    if c.kinks.len() > 5 {
        let _ = writeln!(out, "           … {} more", c.kinks.len() - 5);
    }
    if let Some(first) = c.tubes.first() {
        let _ = writeln!(out, "  tubes    at τ0 = {}:", first.origin);
        for t in c.tubes.iter().filter(|t| t.origin == first.origin) {
            let _ = writeln!(
                out,
                "           ε {} {:<11} [{:.4}, {:.4}], coverage {:.2}, efficiency {:.2}",
                t.epsilon, t.order, t.lower, t.upper, t.coverage, t.efficiency
            );
        }
    }
    out
}

/// Engine progress onto an indicatif bar (or nowhere when standard error is not a terminal).
struct BarProgress(Option<ProgressBar>);

impl Progress for BarProgress {
    fn report(&self, fraction: f64) {
        if let (Some(bar), true) = (&self.0, fraction.is_finite()) {
            bar.set_position((fraction.clamp(0.0, 1.0) * 1000.0).round() as u64);
        }
    }
}

/// `htsched example ring`: print the path JSON to standard output.
pub fn example_command(example: &ExampleCommand) -> CommandResult {
    match example {
        ExampleCommand::Ring { regime, n, k } => {
            let path = certify::ring_example((*regime).into(), *n, *k)?;
            let mut stdout = std::io::stdout().lock();
            serde_json::to_writer(&mut stdout, &path)?;
            stdout.write_all(b"\n")?;
            stdout.flush()?;
            Ok(())
        }
    }
}

/// What a command returns: errors are printed on standard error and the exit code is non-zero.
pub type CommandResult = Result<(), Box<dyn std::error::Error + Send + Sync>>;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_summary_screen_names_the_drift_its_bounds_and_every_kink_count() {
        let path = certify::ring_example(RingRegime::Kink, 12, 5).expect("ring path");
        let c = certify::certify(&path, &certify::NoProgress).expect("certificate");
        let screen = summary_screen(&c);
        assert!(
            screen.contains(&format!("kinks    {}", c.summary.n_kinks)),
            "{screen}"
        );
        assert!(screen.contains(&format!(
            "true ‖Q*_end − Q*_start‖∞ {:.4}",
            c.summary.true_drift
        )));
        assert!(screen.contains("Theorem 4.4"));
        assert!(screen.lines().count() <= 24, "one screen:\n{screen}");
    }
}
