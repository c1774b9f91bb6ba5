//! `cybo-agent`: the agent service on its own.

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    cybo_runtime::args::serve_binary(
        "cybo-agent",
        "The Cybo-Waiter agent service (gRPC cybo.v1.AgentService).",
        |c| c.agent.listen,
        cybo_agent::run,
    )
    .await?;
    Ok(())
}
