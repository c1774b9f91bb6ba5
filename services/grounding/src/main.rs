//! `cybo-grounding`: the grounding service on its own.
//!
//! Grounding settings (segmenter backend, noise model, lift, selection and
//! tracking parameters; see `docs/grounding.md`) come from the TOML file named
//! by `CYBO_GROUNDING_SETTINGS`; without it the defaults apply (`sim`).

use anyhow::Context;
use cybo_grounding::GroundingSettings;
use cybo_runtime::args::{self, Invocation};
use cybo_runtime::{Config, config::process_env, shutdown};

/// Names the grounding settings file (read here, not by the shared config).
const SETTINGS_ENV: &str = "CYBO_GROUNDING_SETTINGS";

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let about = "The Cybo-Waiter grounding service (gRPC cybo.v1.GroundingService and cybo.v1.SegmenterService).";
    let args = match args::parse("cybo-grounding", about, std::env::args().skip(1))? {
        Invocation::Help(text) => {
            println!("{text}\n\n{SETTINGS_ENV}=FILE: grounding settings (TOML; default: built-in, `sim` segmenter).");
            return Ok(());
        }
        Invocation::Run(args) => args,
    };
    let mut env = process_env();
    let settings_file = env.remove(SETTINGS_ENV);
    let config = Config::load(args.config.as_deref(), &env)?;
    cybo_runtime::telemetry::init(&config.log, "cybo-grounding")?;
    let _metrics = cybo_runtime::metrics::start(&config.telemetry).await;
    let settings = match settings_file {
        Some(path) => {
            let text = std::fs::read_to_string(&path).with_context(|| format!("cannot read {SETTINGS_ENV}={path}"))?;
            GroundingSettings::from_toml(&path, &text).map_err(anyhow::Error::msg)?
        }
        None => GroundingSettings::default(),
    };
    let addr = args.listen.unwrap_or(config.grounding.listen);
    let listener = tokio::net::TcpListener::bind(addr).await.with_context(|| format!("cannot listen on {addr}"))?;
    let served = cybo_grounding::run_with(config, settings, listener, shutdown::signal()).await;
    cybo_runtime::telemetry::shutdown();
    served?;
    Ok(())
}
