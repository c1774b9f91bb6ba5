//! `cybo-execution`: the execution service on its own.

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    cybo_runtime::args::serve_binary(
        "cybo-execution",
        "The Cybo-Waiter execution service (gRPC cybo.v1.ExecutionService).",
        |c| c.execution.listen,
        cybo_execution::server::run,
    )
    .await?;
    Ok(())
}
