//! `cybo-planner`: the planner service on its own.

use anyhow::Context;
use cybo_runtime::args::{self, Invocation};
use cybo_runtime::shutdown;

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let about = "The Cybo-Waiter planner service (gRPC cybo.v1.PlannerService).";
    let args = match args::parse("cybo-planner", about, std::env::args().skip(1))? {
        Invocation::Help(text) => {
            println!("{text}");
            return Ok(());
        }
        Invocation::Run(args) => args,
    };
    let env: std::collections::BTreeMap<String, String> = std::env::vars().collect();
    let (config, settings) = cybo_planner::settings::load(args.config.as_deref(), &env)?;
    cybo_runtime::telemetry::init(&config.log, "cybo-planner")?;
    let _metrics = cybo_runtime::metrics::start(&config.telemetry).await;
    let planner = cybo_planner::Planner::with_settings(&config, &settings, &env)?;
    tracing::info!(backend = planner.backend(), "planner backend");
    let addr = args.listen.unwrap_or(config.planner.listen);
    let listener = tokio::net::TcpListener::bind(addr).await.with_context(|| format!("cannot listen on {addr}"))?;
    let served = cybo_planner::run_with(config, planner, listener, shutdown::signal()).await;
    cybo_runtime::telemetry::shutdown();
    served?;
    Ok(())
}
