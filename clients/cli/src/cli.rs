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
    /// Run a task on the simulated body and check it against ground truth (the main job).
    ///
    /// Starts the six services in this process (ephemeral loopback ports) unless --remote.
    /// Exit codes: 0 the ground truth says the task succeeded, 3 it did not, 1 an error.
    Run(RunArgs),
    /// Run the paper's task suite x seeds x variants on the simulated body, in parallel.
    ///
    /// Prints success counts beside the paper's tables and writes one JSON file per episode.
    Bench(BenchArgs),
    /// Print the plan the planner makes for an instruction (JSON).
    Plan(PlanArgs),
    /// Look at a simulated scene.
    #[command(subcommand)]
    Sim(SimCommand),
}

/// `cybo plan`.
#[derive(Debug, Clone, Args)]
pub struct PlanArgs {
    /// What the person says.
    #[arg(value_name = "INSTRUCTION")]
    pub instruction: String,
    /// Tell the planner what this scene holds (a built-in name or a .toml file); without it
    /// the planner knows nothing of the scene.
    #[arg(long, value_name = "SCENE")]
    pub scene: Option<String>,
    /// Seed of the scene layout.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Planner config (TOML with a [planner] section: backend, model, ...).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
}

/// `cybo sim ...`.
#[derive(Debug, Clone, Subcommand)]
pub enum SimCommand {
    /// Render a scene's first frame: RGB, colour-mapped depth and instance ids side by side.
    Show(SimShowArgs),
    /// List the built-in scenes with their default instructions.
    List,
}

/// `cybo sim show`.
#[derive(Debug, Clone, Args)]
pub struct SimShowArgs {
    /// A built-in scene name or a .toml file.
    #[arg(value_name = "SCENE")]
    pub scene: String,
    /// Seed of the layout and the noise.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// The PNG to write.
    #[arg(long, value_name = "FILE.png")]
    pub out: PathBuf,
}

/// `cybo bench`.
#[derive(Debug, Clone, Args)]
pub struct BenchArgs {
    /// The suite: `paper` (the eight built-in task scenes).
    #[arg(long, default_value = "paper")]
    pub suite: String,
    /// Run the *.toml scene files of this folder instead of the suite.
    #[arg(long, value_name = "DIR")]
    pub scenes: Option<PathBuf>,
    /// Seeds per scene and variant (1..=N).
    #[arg(long, default_value_t = 20)]
    pub seeds: u64,
    /// First seed.
    #[arg(long, default_value_t = 1)]
    pub first_seed: u64,
    /// Comma-separated variants: full, no-supervisor, stable-frames-1, no-replan.
    #[arg(long, default_value = "full,no-supervisor", value_delimiter = ',')]
    pub variants: Vec<String>,
    /// Parallel workers, each a full service stack (default: the number of cores).
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Folder for one JSON file per episode.
    #[arg(long, value_name = "DIR", default_value = "target/bench")]
    pub out: PathBuf,
    #[command(flatten)]
    /// The configuration.
    pub config: ConfigArgs,
}

/// `cybo run`.
#[derive(Debug, Clone, Args)]
pub struct RunArgs {
    /// What the person says, e.g. "Help me tidy up the desk".
    #[arg(value_name = "INSTRUCTION")]
    pub instruction: String,
    /// Scene: a built-in name (fetch-bottle, deliver-basket, grasp-bottle, place-basket,
    /// place-coffee, tidy-desk, tabletop-sorting, bring-me-a-drink) or a scene .toml file.
    /// Default: the built-in one that fits the instruction.
    #[arg(long, value_name = "SCENE")]
    pub scene: Option<String>,
    /// Seed of the scene layout and of every noise source.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Ablation: a subtask ends when execution reports its primitive complete (no stable
    /// frames, no recovery).
    #[arg(long)]
    pub no_supervisor: bool,
    /// Ablation: override every predicate's stable_frames.
    #[arg(long, value_name = "N")]
    pub stable_frames: Option<u32>,
    /// Ablation: do not replan; a subtask out of retries ends the task.
    #[arg(long)]
    pub no_replan: bool,
    /// Use the services at the configured `<service>.listen` addresses (e.g. a running
    /// `cybo up`) instead of starting them in this process.
    #[arg(long)]
    pub remote: bool,
    /// Print only the outcome.
    #[arg(long, short)]
    pub quiet: bool,
    #[command(flatten)]
    /// The configuration.
    pub config: ConfigArgs,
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
    /// The bridge only: the body to drive, `sim` or `g1` (overrides `bridge.backend`;
    /// see docs/real-robot.md).
    #[arg(long, value_name = "sim|g1")]
    pub backend: Option<String>,
    #[command(flatten)]
    /// The configuration.
    pub config: ConfigArgs,
}

impl ServeArgs {
    /// `config` with `--backend` applied (an error for a service other than the bridge).
    pub fn with_backend(&self, mut config: cybo_runtime::Config) -> anyhow::Result<cybo_runtime::Config> {
        use cybo_runtime::config::BridgeBackend;
        let Some(backend) = self.backend.as_deref() else {
            return Ok(config);
        };
        if self.service != ServiceKind::Bridge {
            anyhow::bail!("--backend applies to the bridge only, not to {}", self.service);
        }
        config.bridge.backend = match backend {
            "sim" => BridgeBackend::Sim,
            "g1" => BridgeBackend::G1,
            other => anyhow::bail!("--backend {other:?}: expected sim or g1"),
        };
        Ok(config)
    }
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
