//! `cybo-supervisor`: the supervisor service on its own.

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    cybo_runtime::args::serve_binary(
        "cybo-supervisor",
        "The Cybo-Waiter supervisor service (gRPC cybo.v1.SupervisorService).",
        |c| c.supervisor.listen,
        cybo_supervisor::run,
    )
    .await?;
    Ok(())
}
