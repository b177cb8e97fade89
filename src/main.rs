//! The `htsched` binary: parse the command line, set up telemetry, call into the library.

use clap::Parser;
use htsched::cli::{Cli, Command, ServeArgs};
use htsched::config::Config;
use htsched::startup::Application;
use htsched::telemetry::{get_subscriber, init_subscriber};

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let outcome = match cli.command.unwrap_or(Command::Serve(ServeArgs::default())) {
        Command::Serve(args) => serve(args),
        Command::Certify(args) => htsched::cli::certify_command(&args),
        Command::Example { example } => htsched::cli::example_command(&example),
    };
    match outcome {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(error) => {
            eprintln!("htsched: {error}");
            std::process::ExitCode::FAILURE
        }
    }
}

fn serve(args: ServeArgs) -> htsched::cli::CommandResult {
    let mut config = Config::load(args.config.as_deref())?;
    if let Some(bind) = args.bind {
        config.server.bind = bind;
    }
    if let Some(dir) = args.data_dir {
        config.server.data_dir = Some(dir);
    }
    init_subscriber(get_subscriber(&config.log.filter, config.log.json));
    let runtime = tokio::runtime::Runtime::new()?;
    runtime.block_on(async {
        let app = Application::build(config).await?;
        app.run_until_stopped().await
    })?;
    Ok(())
}

/// A large batch's columns are megabytes allocated and freed per request: glibc's malloc handed
/// them back to the kernel and faulted them in again on the next request (about 1,000 page faults
/// per 65,536-row batch, 12 % of the server's protobuf time); mimalloc keeps them for reuse.
/// Built without transparent huge pages (Cargo.toml), which held a fifth more resident memory
/// (docs/capacity.md, "The allocator").
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;
