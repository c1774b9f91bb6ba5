//! `cybo`: see `cybo --help`.

use anyhow::Context;
use clap::Parser;
use cybo_cli::cli::{Cli, Command, ConfigArgs, SchemaArgs, ServeArgs, UpArgs, ValidateArgs};
use cybo_runtime::{Config, config::process_env, init_tracing, shutdown};
use std::process::ExitCode;

fn main() -> ExitCode {
    let cli = Cli::parse();
    match cli.command {
        Command::Validate(args) => validate(&args),
        Command::Schema(args) => schema(&args),
        Command::Up(args) => report(run_async(up(args))),
        Command::Serve(args) => report(run_async(serve(args))),
    }
}

fn report(result: anyhow::Result<()>) -> ExitCode {
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn run_async<F: std::future::Future<Output = anyhow::Result<()>>>(f: F) -> anyhow::Result<()> {
    let runtime =
        tokio::runtime::Builder::new_multi_thread().enable_all().build().context("cannot start the tokio runtime")?;
    let result = runtime.block_on(f);
    // The servers have drained (or hit their drain timeout) by now; anything
    // still running is an abandoned connection and must not delay the exit.
    runtime.shutdown_timeout(std::time::Duration::from_millis(100));
    result
}

fn load(args: &ConfigArgs) -> anyhow::Result<Config> {
    let config = Config::load(args.config.as_deref(), &process_env())?;
    init_tracing(&config.log)?;
    Ok(config)
}

async fn up(args: UpArgs) -> anyhow::Result<()> {
    let config = load(&args.config)?;
    let up = cybo_cli::up::start(&config).await?;
    print!("{}", up.table());
    println!("all six services up; ctrl-c or SIGTERM stops them (drain timeout {} ms)", config.server.drain_timeout_ms);
    shutdown::signal().await;
    up.shutdown().await?;
    println!("stopped");
    Ok(())
}

async fn serve(args: ServeArgs) -> anyhow::Result<()> {
    let config = load(&args.config)?;
    let addr = args.listen.unwrap_or_else(|| args.service.listen(&config));
    let listener = tokio::net::TcpListener::bind(addr).await.with_context(|| format!("cannot listen on {addr}"))?;
    let local = listener.local_addr().context("listener has no local address")?;
    println!("{} listening on {local}", args.service);
    args.service.run(config, listener, shutdown::signal()).await?;
    Ok(())
}

fn validate(args: &ValidateArgs) -> ExitCode {
    let outcome = cybo_cli::validate::validate_file(&args.file);
    let text = outcome.report(&args.file.display().to_string());
    // The verdict is the command's output; only an unreadable file is an error.
    if matches!(outcome, cybo_cli::validate::Outcome::Io(_)) {
        eprint!("{text}");
    } else {
        print!("{text}");
    }
    ExitCode::from(outcome.exit_code())
}

fn schema(args: &SchemaArgs) -> ExitCode {
    let schema = if args.strict { cybo_model::plan_json_schema_strict() } else { cybo_model::plan_json_schema() };
    match serde_json::to_string_pretty(&schema) {
        Ok(text) => {
            println!("{text}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: cannot encode the schema: {e}");
            ExitCode::FAILURE
        }
    }
}
