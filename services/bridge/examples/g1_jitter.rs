//! Jitter of the `g1` backend's 500 Hz `rt/lowcmd` stream, measured against
//! the fake G1 on Unitree's own SDK (`tests/peers/fake_g1.py`) over loopback.
//!
//! ```sh
//! bash tests/peers/g1-peer-setup.sh
//! cargo run --release -p cybo-bridge --example g1_jitter -- --seconds 10
//! ```
//!
//! Starts the peer (`--light`: it records only arrival times and crc
//! verdicts), starts the backend in `low` mode on the loopback interface,
//! holds the peer's pose with a command every 20 ms, then prints the
//! intervals between consecutive commands as the peer received them and as
//! the bridge sent them: count, p50, p99, max (ms), and the crc failures.
//! Options: `--python PATH` (default `$CYBO_G1_PEER_PYTHON`, else
//! `target/g1-peer-venv/bin/python`), `--seconds N` (10), `--domain D` (43).

use std::io::{BufRead, BufReader, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use anyhow::{Context, bail};
use cybo_bridge::g1::{G1Backend, G1Settings};
use cybo_proto::v1 as pb;
use cybo_runtime::config::{BridgeConfig, G1Mode};

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn summary(name: &str, mut intervals_ms: Vec<f64>) {
    intervals_ms.sort_by(f64::total_cmp);
    println!(
        "{name:<28} n={:<6} p50={:.3} ms  p99={:.3} ms  max={:.3} ms",
        intervals_ms.len(),
        percentile(&intervals_ms, 0.5),
        percentile(&intervals_ms, 0.99),
        intervals_ms.last().copied().unwrap_or(f64::NAN)
    );
}

fn main() -> anyhow::Result<()> {
    let mut python = std::env::var("CYBO_G1_PEER_PYTHON").unwrap_or_else(|_| "target/g1-peer-venv/bin/python".into());
    let mut seconds = 10.0f64;
    let mut domain = 43u16;
    let mut args = std::env::args().skip(1);
    while let Some(a) = args.next() {
        let mut value = || args.next().with_context(|| format!("{a} needs a value"));
        match a.as_str() {
            "--python" => python = value()?,
            "--seconds" => seconds = value()?.parse().context("--seconds")?,
            "--domain" => domain = value()?.parse().context("--domain")?,
            other => bail!("unexpected argument {other:?} (--python PATH, --seconds N, --domain D)"),
        }
    }
    let mut child = Command::new(&python)
        .args(["tests/peers/fake_g1.py", "--light", "--domain", &domain.to_string(), "--max-seconds"])
        .arg(format!("{}", seconds + 60.0))
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .spawn()
        .with_context(|| format!("starting the fake G1 with {python} (run tests/peers/g1-peer-setup.sh)"))?;
    let mut lines = BufReader::new(child.stdout.take().context("stdout")?).lines();
    loop {
        let line = lines.next().context("the peer ended before it was ready")??;
        if line.starts_with("{\"ready\"") {
            break;
        }
    }
    let config = BridgeConfig {
        dds_domain: domain,
        dds_interface: "127.0.0.1".to_owned(),
        g1_mode: G1Mode::Low,
        g1_ramp_ms: 200,
        ..Default::default()
    };
    let backend = G1Backend::start(G1Settings::from_config(&config)?, None)?;
    let deadline = Instant::now() + Duration::from_secs(30);
    let q = loop {
        match backend.observe(&pb::ObserveRequest { state_only: true }) {
            Ok(o) => break o.robot.unwrap_or_default().joints.iter().map(|j| j.position).collect::<Vec<_>>(),
            Err(e) if Instant::now() > deadline => bail!("no rt/lowstate: {e}"),
            Err(_) => std::thread::sleep(Duration::from_millis(50)),
        }
    };
    let hold = pb::BodyCommand {
        joints: Some(pb::JointTrajectory {
            joint_names: cybo_g1::JOINT_NAMES.iter().map(|s| (*s).to_owned()).collect(),
            points: vec![pb::JointTrajectoryPoint { time_from_start: 0.0, positions: q, velocities: vec![] }],
            kp: vec![],
            kd: vec![],
        }),
        ..Default::default()
    };
    let warmup = Duration::from_secs(1);
    let start = Instant::now();
    let start_wall = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH)?.as_secs_f64();
    while start.elapsed() < warmup + Duration::from_secs_f64(seconds) {
        backend.step(&pb::StepBodyRequest { command: Some(hold.clone()), dt: 0.0 })?;
        std::thread::sleep(Duration::from_millis(20));
    }
    let sent = backend.publish_times();
    let state_crc = backend.lowstate_crc_mismatches();
    backend.shutdown();
    let stdin = child.stdin.as_mut().context("stdin")?;
    writeln!(stdin, "stop")?;
    let mut report = None;
    for line in lines.map_while(Result::ok) {
        if line.starts_with("{\"lowcmd\"") {
            report = Some(serde_json::from_str::<serde_json::Value>(&line)?);
        }
    }
    let _ = child.wait();
    let report = report.context("the peer printed no report")?;
    let from = start_wall + warmup.as_secs_f64();
    let times: Vec<f64> = report["lowcmd"]["records"]
        .as_array()
        .context("records")?
        .iter()
        .filter_map(|r| r["t"].as_f64())
        .filter(|t| *t >= from)
        .collect();
    println!("g1 rt/lowcmd jitter over {seconds} s (after {} s warm-up), loopback, domain {domain}", warmup.as_secs());
    summary("received by the fake G1", times.windows(2).map(|w| (w[1] - w[0]) * 1e3).collect());
    let cut = start + warmup;
    let sent: Vec<Instant> = sent.into_iter().filter(|t| *t >= cut).collect();
    summary("sent by the bridge", sent.windows(2).map(|w| (w[1] - w[0]).as_secs_f64() * 1e3).collect());
    println!("crc failures: {} of {} received", report["lowcmd"]["crc_failures"], report["lowcmd"]["received"]);
    println!("rt/lowstate crc mismatches seen by the bridge: {state_crc}");
    Ok(())
}
