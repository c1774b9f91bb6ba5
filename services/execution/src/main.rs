//! `cybo-execution`: the execution service on its own.

use anyhow::Context;
use cybo_runtime::args::{self, Invocation};
use cybo_runtime::{Config, config::process_env, init_tracing, shutdown};

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let about = "The Cybo-Waiter execution service (gRPC cybo.v1.ExecutionService).";
    let args = match args::parse("cybo-execution", about, std::env::args().skip(1))? {
        Invocation::Help(text) => {
            println!("{text}");
            return Ok(());
        }
        Invocation::Run(args) => args,
    };
    let config = Config::load(args.config.as_deref(), &process_env())?;
    init_tracing(&config.log)?;
    let addr = args.listen.unwrap_or(config.execution.listen);
    let listener = tokio::net::TcpListener::bind(addr).await.with_context(|| format!("cannot listen on {addr}"))?;
    cybo_execution::server::run(config, listener, shutdown::signal()).await?;
    Ok(())
}
