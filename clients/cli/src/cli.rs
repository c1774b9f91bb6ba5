//! The command tree. Each subcommand is one variant holding its own args
//! struct, so later issues add `run`, `plan`, `bench` and `sim` as new
//! variants without touching the others.

use crate::services::ServiceKind;
use clap::{Args, Parser, Subcommand};
use std::net::SocketAddr;
use std::path::PathBuf;

/// Cybo-Waiter: a humanoid robot agent (plan, ground, supervise, recover, execute).
#[derive(Debug, Parser)]
#[command(name = "cybo", version, about, propagate_version = true)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Start all six services in this process, each a gRPC server on its own loopback port.
    Up(UpArgs),
    /// Run one service.
    Serve(ServeArgs),
    /// Parse and validate a plan file; print OK or every error with its path.
    ///
    /// Exit codes: 0 valid, 2 invalid plan, 1 unreadable file.
    Validate(ValidateArgs),
    /// Print the plan's JSON Schema.
    Schema(SchemaArgs),
}

/// Options shared by commands that read the configuration.
#[derive(Debug, Clone, Args)]
pub struct ConfigArgs {
    /// TOML config file (default: $CYBO_CONFIG, else built-in defaults). CYBO_<SECTION>__<FIELD>
    /// variables override it; CYBO_LOG and CYBO_LOG_FORMAT=json|plain set logging.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

/// `cybo up`.
#[derive(Debug, Clone, Args)]
pub struct UpArgs {
    #[command(flatten)]
    /// The configuration (ports: `<service>.listen`, default 127.0.0.1:50051..=50056).
    pub config: ConfigArgs,
}

/// `cybo serve`.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// The service to run.
    #[arg(value_enum)]
    pub service: ServiceKind,
    /// Address to listen on (default: the service's `listen` setting).
    #[arg(long, value_name = "ADDR")]
    pub listen: Option<SocketAddr>,
    #[command(flatten)]
    /// The configuration.
    pub config: ConfigArgs,
}

/// `cybo validate`.
#[derive(Debug, Clone, Args)]
pub struct ValidateArgs {
    /// The plan JSON file (`-` for standard input).
    #[arg(value_name = "FILE")]
    pub file: PathBuf,
}

/// `cybo schema`.
#[derive(Debug, Clone, Args)]
pub struct SchemaArgs {
    /// The strict structured-output form (for LLM APIs that require it).
    #[arg(long)]
    pub strict: bool,
}
