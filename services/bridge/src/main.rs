//! `cybo-bridge`: the bridge service on its own.

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    cybo_runtime::args::serve_binary(
        "cybo-bridge",
        "The Cybo-Waiter bridge service (gRPC cybo.v1.BridgeService).",
        |c| c.bridge.listen,
        cybo_bridge::run,
    )
    .await?;
    Ok(())
}
