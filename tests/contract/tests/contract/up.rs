//! `cybo up`'s in-process starter: six servers, all SERVING, stopped within
//! the drain timeout.

use crate::support::*;
use cybo_cli::services::ServiceKind;
use cybo_runtime::config::loopback;
use std::time::{Duration, Instant};

#[tokio::test]
async fn six_servers_serve_and_stop_within_the_drain_timeout() -> anyhow::Result<()> {
    let mut config = test_config();
    config.server.drain_timeout_ms = 1_000;
    config.agent.listen = loopback(0);
    config.planner.listen = loopback(0);
    config.grounding.listen = loopback(0);
    config.supervisor.listen = loopback(0);
    config.execution.listen = loopback(0);
    config.bridge.listen = loopback(0);

    let up = cybo_cli::up::start(&config).await?;
    assert_eq!(up.servers().len(), 6);
    let mut ports: Vec<u16> = up.servers().iter().map(|s| s.addr.port()).collect();
    ports.sort_unstable();
    ports.dedup();
    assert_eq!(ports.len(), 6, "six distinct ports");
    let table = up.table();
    let mut channels = Vec::new();
    for kind in ServiceKind::ALL {
        let addr = up.addr(kind).ok_or_else(|| anyhow::anyhow!("{kind} is running"))?;
        assert!(table.contains(&addr.to_string()) && table.contains(kind.name()), "{table}");
        let channel = connect(addr).await?;
        assert_serving(&channel, kind.grpc_names()).await?;
        channels.push(channel);
    }

    // Open connections stay across the shutdown; idle ones close on GOAWAY.
    let started = Instant::now();
    up.shutdown().await?;
    let elapsed = started.elapsed();
    assert!(elapsed < Duration::from_millis(1_000 + 1_500), "stopped within the drain timeout: {elapsed:?}");
    drop(channels);
    Ok(())
}

#[tokio::test]
async fn a_busy_port_fails_before_anything_runs() -> anyhow::Result<()> {
    let taken = tokio::net::TcpListener::bind("127.0.0.1:0").await?;
    let mut config = test_config();
    config.agent.listen = loopback(0);
    config.planner.listen = taken.local_addr()?;
    let err = cybo_cli::up::start(&config).await.err().map(|e| e.to_string()).unwrap_or_default();
    assert!(err.contains("planner") && err.contains(&taken.local_addr()?.to_string()), "{err}");
    Ok(())
}
