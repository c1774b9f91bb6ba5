//! Typed configuration: one TOML file plus `CYBO_*` environment variables.
//!
//! Every section has defaults, so an empty file (or no file) is a valid
//! configuration. Unknown sections and fields are rejected, naming the field.
//!
//! ```toml
//! [server]                       # shared by every service
//! drain_timeout_ms = 5000        # SIGTERM/SIGINT -> NOT_SERVING -> drain at most this long
//! request_timeout_ms = 30000     # per request, until the response headers
//! concurrency_limit = 64         # in-flight requests per server; more wait
//! in_process = true              # callers in the same process skip the sockets
//!
//! [log]
//! filter = "info"                # tracing-subscriber EnvFilter syntax
//! format = "plain"               # or "json"
//!
//! [telemetry]
//! metrics_listen = "127.0.0.1:9464"  # Prometheus GET /metrics of this process; "" serves none
//!
//! [agent]                        # more settings: see `AgentConfig`
//! listen = "127.0.0.1:50051"
//! http_listen = "127.0.0.1:8051"
//! [planner]
//! listen = "127.0.0.1:50052"
//! [grounding]
//! listen = "127.0.0.1:50053"
//! [supervisor]
//! listen = "127.0.0.1:50054"
//! [execution]
//! listen = "127.0.0.1:50055"
//! [bridge]
//! listen = "127.0.0.1:50056"
//! backend = "sim"                # or "g1"
//! ```
//!
//! Environment variables override the file:
//!
//! | variable | setting |
//! |---|---|
//! | `CYBO_CONFIG` | path of the TOML file (when the caller passes none) |
//! | `CYBO_LOG` | `log.filter` |
//! | `CYBO_LOG_FORMAT` | `log.format` |
//! | `CYBO_<SECTION>__<FIELD>` | `<section>.<field>`, e.g. `CYBO_PLANNER__LISTEN=0.0.0.0:50052`, `CYBO_SERVER__DRAIN_TIMEOUT_MS=2000` |
//!
//! Traces are not configured here: the standard `OTEL_*` variables turn
//! OTLP export on (see [`crate::telemetry`]).
//!
//! Any other `CYBO_*` variable is an error naming it. The environment is a
//! parameter ([`Config::load`]), never read behind the caller's back, so tests
//! are hermetic; binaries pass [`process_env`].

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::net::{Ipv4Addr, SocketAddr, SocketAddrV4};
use std::path::{Path, PathBuf};
use std::time::Duration;

/// Prefix of every environment variable the configuration reads.
pub const ENV_PREFIX: &str = "CYBO_";
/// Environment variable naming the config file.
pub const ENV_CONFIG: &str = "CYBO_CONFIG";
/// Environment variable for `log.filter`.
pub const ENV_LOG: &str = "CYBO_LOG";
/// Environment variable for `log.format`.
pub const ENV_LOG_FORMAT: &str = "CYBO_LOG_FORMAT";

/// The whole configuration of one process (one service, or all six under `cybo up`).
#[derive(Debug, Clone, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    /// Server settings shared by every service.
    pub server: ServerConfig,
    /// Logging.
    pub log: LogConfig,
    /// Metrics (traces are set by the `OTEL_*` variables).
    pub telemetry: TelemetryConfig,
    /// The agent service.
    pub agent: AgentConfig,
    /// The planner service.
    pub planner: PlannerConfig,
    /// The grounding service (and its segmenter port).
    pub grounding: GroundingConfig,
    /// The supervisor service.
    pub supervisor: SupervisorConfig,
    /// The execution service.
    pub execution: ExecutionConfig,
    /// The bridge service.
    pub bridge: BridgeConfig,
}

/// Server settings shared by every service.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerConfig {
    /// After a shutdown signal, how long in-flight requests may finish, in milliseconds.
    pub drain_timeout_ms: u64,
    /// Per-request timeout (until the response headers), in milliseconds.
    pub request_timeout_ms: u64,
    /// In-flight requests per server; further requests wait (and may time out).
    pub concurrency_limit: usize,
    /// Answer callers in the same process (the services of `cybo up`, `cybo
    /// run`, `cybo bench`) without sockets; see `cybo_runtime::inproc`.
    /// False: every call goes over TCP.
    pub in_process: bool,
}

impl Default for ServerConfig {
    fn default() -> Self {
        Self { drain_timeout_ms: 5_000, request_timeout_ms: 30_000, concurrency_limit: 64, in_process: true }
    }
}

impl ServerConfig {
    /// The drain timeout as a [`Duration`].
    pub fn drain_timeout(&self) -> Duration {
        Duration::from_millis(self.drain_timeout_ms)
    }

    /// The request timeout as a [`Duration`].
    pub fn request_timeout(&self) -> Duration {
        Duration::from_millis(self.request_timeout_ms)
    }
}

/// Log output format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LogFormat {
    /// Human-readable lines.
    #[default]
    Plain,
    /// One JSON object per event.
    Json,
}

/// Logging settings.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LogConfig {
    /// An `EnvFilter` directive, e.g. `info,cybo_planner=debug`.
    pub filter: String,
    /// `plain` or `json`.
    pub format: LogFormat,
}

impl Default for LogConfig {
    fn default() -> Self {
        Self { filter: "info".to_owned(), format: LogFormat::Plain }
    }
}

/// Telemetry of one process: where its Prometheus endpoint listens.
///
/// The endpoint is the process's, not a service's: `cybo up` serves one for
/// all six services; each `cybo serve <service>` or single-service binary
/// serves its own, so processes sharing one host (and network namespace)
/// need distinct addresses (`CYBO_TELEMETRY__METRICS_LISTEN`): one that
/// finds its address taken runs on without `/metrics`, with a warning. Library
/// entry points (`run(config, listener, shutdown)`, as tests use them)
/// never bind it.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TelemetryConfig {
    /// Address of `GET /metrics`; `""` (none) turns the endpoint off.
    #[serde(with = "empty_is_none")]
    pub metrics_listen: Option<SocketAddr>,
}

/// The default metrics port (the one OpenTelemetry's Prometheus exporters use).
pub const DEFAULT_METRICS_PORT: u16 = 9464;

impl Default for TelemetryConfig {
    fn default() -> Self {
        Self { metrics_listen: Some(loopback(DEFAULT_METRICS_PORT)) }
    }
}

/// An optional socket address written as a string, `""` for none (so the
/// setting exists in every encoding and `CYBO_*` variables can override it).
mod empty_is_none {
    use serde::{Deserialize, Deserializer, Serializer};
    use std::net::SocketAddr;

    pub(super) fn serialize<S: Serializer>(addr: &Option<SocketAddr>, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&addr.map(|a| a.to_string()).unwrap_or_default())
    }

    pub(super) fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<SocketAddr>, D::Error> {
        let text = String::deserialize(d)?;
        let text = text.trim();
        if text.is_empty() {
            return Ok(None);
        }
        text.parse().map(Some).map_err(|e| {
            serde::de::Error::custom(format!("expected an address such as \"127.0.0.1:9464\", or \"\" for none: {e}"))
        })
    }
}

/// The default loopback address of a service on `port`.
pub const fn loopback(port: u16) -> SocketAddr {
    SocketAddr::V4(SocketAddrV4::new(Ipv4Addr::LOCALHOST, port))
}

macro_rules! listen_only_config {
    ($(#[$doc:meta])* $name:ident, $port:expr) => {
        $(#[$doc])*
        #[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
        #[serde(default, deny_unknown_fields)]
        pub struct $name {
            /// Address the gRPC server listens on.
            pub listen: SocketAddr,
        }

        impl Default for $name {
            fn default() -> Self {
                Self { listen: loopback($port) }
            }
        }
    };
}

/// Scope of an API token.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TokenScope {
    /// Get, list and watch tasks.
    Read,
    /// Submit and cancel tasks (implies `read`).
    Command,
}

/// One bearer token of the Agent API.
#[derive(Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ApiToken {
    /// Who holds it (logged instead of the secret).
    #[serde(default)]
    pub name: String,
    /// The secret, sent as `Authorization: Bearer <token>`.
    pub token: String,
    /// What it may do.
    pub scopes: Vec<TokenScope>,
}

impl std::fmt::Debug for ApiToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ApiToken")
            .field("name", &self.name)
            .field("token", &"<redacted>")
            .field("scopes", &self.scopes)
            .finish()
    }
}

/// The agent service: its gRPC and HTTP/JSON listeners, the API's tokens and
/// limits, the task store and the five services its loop drives.
///
/// ```toml
/// [agent]
/// listen = "127.0.0.1:50051"          # gRPC AgentService
/// http_listen = "127.0.0.1:8051"      # HTTP/JSON API (axum, SSE)
/// store = ".cybo/agent.sqlite3"       # SQLite task store (WAL); ":memory:" keeps nothing
/// episodes_dir = ".cybo/episodes"     # one JSONL episode record per task; "" writes none
/// default_robot = "g1"
/// max_body_bytes = 65536              # HTTP request bodies
/// max_instruction_chars = 2000
/// planner = "127.0.0.1:50052"         # upstream endpoints (`cybo up` fills them)
/// grounding = "127.0.0.1:50053"
/// supervisor = "127.0.0.1:50054"
/// execution = "127.0.0.1:50055"
/// bridge = "127.0.0.1:50056"
/// [[agent.tokens]]                    # none: open API, allowed on loopback only
/// name = "ops"
/// token = "change-me"
/// scopes = ["read", "command"]
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AgentConfig {
    /// Address the gRPC server listens on.
    pub listen: SocketAddr,
    /// Address the HTTP/JSON API listens on.
    pub http_listen: SocketAddr,
    /// Path of the SQLite task store; `:memory:` for a store that ends with the process.
    pub store: String,
    /// Folder of the JSONL episode records (one file per task); empty: none.
    pub episodes_dir: String,
    /// The robot a task runs on when the request names none.
    pub default_robot: String,
    /// Largest HTTP request body, bytes.
    pub max_body_bytes: usize,
    /// Longest instruction, characters.
    pub max_instruction_chars: usize,
    /// Tasks per page of `ListTasks` when the request asks for none (at most 100).
    pub default_page_size: u32,
    /// Planner endpoint (`host:port` or a URI).
    pub planner: String,
    /// Grounding endpoint.
    pub grounding: String,
    /// Supervisor endpoint.
    pub supervisor: String,
    /// Execution endpoint.
    pub execution: String,
    /// Bridge endpoint.
    pub bridge: String,
    /// Bearer tokens; empty: no authentication (loopback listeners only).
    pub tokens: Vec<ApiToken>,
}

impl Default for AgentConfig {
    fn default() -> Self {
        Self {
            listen: loopback(50051),
            http_listen: loopback(8051),
            store: ".cybo/agent.sqlite3".to_owned(),
            episodes_dir: ".cybo/episodes".to_owned(),
            default_robot: "g1".to_owned(),
            max_body_bytes: 64 * 1024,
            max_instruction_chars: 2_000,
            default_page_size: 20,
            planner: loopback(50052).to_string(),
            grounding: loopback(50053).to_string(),
            supervisor: loopback(50054).to_string(),
            execution: loopback(50055).to_string(),
            bridge: loopback(50056).to_string(),
            tokens: Vec::new(),
        }
    }
}
listen_only_config!(
    /// The planner service (its backends arrive with issue 6).
    PlannerConfig,
    50052
);
listen_only_config!(
    /// The grounding service (its segmenters arrive with issue 4).
    GroundingConfig,
    50053
);
listen_only_config!(
    /// The supervisor service.
    SupervisorConfig,
    50054
);
listen_only_config!(
    /// The execution service.
    ExecutionConfig,
    50055
);

/// Which body the bridge drives.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BridgeBackend {
    /// The embedded simulated body (`cybo-sim`).
    #[default]
    Sim,
    /// A real Unitree G1 over DDS.
    G1,
}

impl BridgeBackend {
    /// The name used in config files.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Sim => "sim",
            Self::G1 => "g1",
        }
    }
}

/// How the `g1` backend drives the robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum G1Mode {
    /// Unitree's built-in walking (the `sport` RPC: FSM and velocity) with
    /// the waist and arms overlaid on `rt/arm_sdk`.
    #[default]
    Loco,
    /// Full low-level control on `rt/lowcmd` (the legs driven by the walking policy, run in the bridge);
    /// the built-in controller is released through `motion_switcher` first.
    Low,
}

impl G1Mode {
    /// The name used in config files.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Loco => "loco",
            Self::Low => "low",
        }
    }
}

/// Where the `g1` backend's RGB-D frames come from (the head D435 is not on DDS).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraKind {
    /// No camera: `Observe` answers robot state only.
    #[default]
    None,
    /// Recorded frames from `bridge.camera_replay`.
    Replay,
    /// The D435 through librealsense2 (the bridge built with `--features realsense`).
    Realsense,
}

/// The bridge service.
///
/// ```toml
/// [bridge]
/// listen = "127.0.0.1:50056"
/// backend = "sim"              # or "g1"
/// realtime = false             # sim: wall-clock stepping instead of lockstep
/// rate_hz = 50                 # sim real time: loop rate
/// watchdog_ms = 200            # sim real time: stale command -> stand still
/// dds_domain = 0               # g1: the robot uses 0, Unitree's simulator 1
/// dds_interface = ""           # g1: NIC name ("eth0") or its IPv4 address; "" = all
/// g1_mode = "loco"             # g1: "loco" (Unitree walking + arm_sdk) or "low"
/// g1_watchdog_ms = 100         # g1: no fresh command this long past its last point -> damping
/// g1_lowstate_timeout_ms = 100 # g1: no rt/lowstate this long -> stop publishing motion
/// g1_ramp_ms = 2000            # g1: stiffness ramp from the measured pose
/// g1_policy = ""               # g1 low: walking policy file (.pt or .onnx); "" = unitree's pretrained
/// camera = "none"              # g1: "none", "replay" or "realsense"
/// camera_replay = ""           # g1: folder of recorded frames for camera = "replay"
/// ```
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct BridgeConfig {
    /// Address the gRPC server listens on.
    pub listen: SocketAddr,
    /// `sim` (default) or `g1`.
    pub backend: BridgeBackend,
    /// `sim`: step the body in wall-clock time with the latest command
    /// instead of lockstep (time advancing only in `Step`).
    pub realtime: bool,
    /// `sim` real time: loop rate, Hz.
    pub rate_hz: u32,
    /// Real time: a command older than this is replaced by "stand still", ms.
    pub watchdog_ms: u64,
    /// `g1`: DDS domain id (0 on the robot, 1 in Unitree's simulator).
    pub dds_domain: u16,
    /// `g1`: the network interface DDS uses — an interface name (`eth0`),
    /// an IPv4 address of this computer, or empty for every interface.
    pub dds_interface: String,
    /// `g1`: `loco` or `low`.
    pub g1_mode: G1Mode,
    /// `g1`: no fresh command within this long after the command's last
    /// trajectory point → damping, ms.
    pub g1_watchdog_ms: u64,
    /// `g1`: no `rt/lowstate` for this long → stop publishing motion, ms.
    pub g1_lowstate_timeout_ms: u64,
    /// `g1`: the stiffness ramp from the measured pose after (re)arming, ms.
    pub g1_ramp_ms: u64,
    /// `g1`, `low` mode: the walking policy's file, a TorchScript zip
    /// (`.pt`, unitree_rl_gym's format) or an ONNX file (`.onnx`, the policy
    /// I/O contract of `cybo_locomotion::onnx`); empty: unitree's pretrained
    /// G1 policy, built in.
    pub g1_policy: String,
    /// `g1`: the RGB-D source.
    pub camera: CameraKind,
    /// `g1`, `camera = "replay"`: folder of recorded frames.
    pub camera_replay: String,
}

impl Default for BridgeConfig {
    fn default() -> Self {
        Self {
            listen: loopback(50056),
            backend: BridgeBackend::Sim,
            realtime: false,
            rate_hz: 50,
            watchdog_ms: 200,
            dds_domain: 0,
            dds_interface: String::new(),
            g1_mode: G1Mode::Loco,
            g1_watchdog_ms: 100,
            g1_lowstate_timeout_ms: 100,
            g1_ramp_ms: 2_000,
            g1_policy: String::new(),
            camera: CameraKind::None,
            camera_replay: String::new(),
        }
    }
}

/// Why a configuration could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read config file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The file is not valid TOML or does not fit the schema (unknown field, wrong type).
    #[error("invalid config file {origin}: {source}")]
    File {
        /// The file name (or `<inline>`).
        origin: String,
        /// The TOML error, naming the field and its line.
        source: toml::de::Error,
    },
    /// A `CYBO_*` variable that names no setting.
    #[error("unknown environment variable {var}: {reason}")]
    UnknownEnv {
        /// The variable.
        var: String,
        /// What is unknown about it.
        reason: String,
    },
    /// A `CYBO_*` variable whose value does not fit its setting.
    #[error("invalid environment variable {var}={value:?}: {reason}")]
    InvalidEnv {
        /// The variable.
        var: String,
        /// Its value.
        value: String,
        /// Why it does not fit.
        reason: String,
    },
}

/// The `CYBO_*` variables of this process, for binaries to pass to [`Config::load`].
pub fn process_env() -> BTreeMap<String, String> {
    std::env::vars().filter(|(k, _)| k.starts_with(ENV_PREFIX)).collect()
}

impl Config {
    /// Parses a TOML document (no environment). `origin` names it in errors.
    pub fn from_toml(origin: &str, text: &str) -> Result<Self, ConfigError> {
        toml::from_str(text).map_err(|source| ConfigError::File { origin: origin.to_owned(), source })
    }

    /// Loads the configuration: the file at `path` (or at `CYBO_CONFIG` when
    /// `path` is `None`; defaults when neither is given), then the `CYBO_*`
    /// overrides from `env`. Variables without the `CYBO_` prefix are ignored.
    pub fn load(path: Option<&Path>, env: &BTreeMap<String, String>) -> Result<Self, ConfigError> {
        let path = path.map(Path::to_path_buf).or_else(|| env.get(ENV_CONFIG).map(PathBuf::from));
        let text = match &path {
            Some(p) => std::fs::read_to_string(p).map_err(|source| ConfigError::Read { path: p.clone(), source })?,
            None => String::new(),
        };
        let origin = path.as_deref().map_or_else(|| "<defaults>".to_owned(), |p| p.display().to_string());
        Self::from_sources(&origin, &text, env)
    }

    /// Like [`Config::load`], with the file's text given.
    pub fn from_sources(origin: &str, text: &str, env: &BTreeMap<String, String>) -> Result<Self, ConfigError> {
        // Validate the file alone first: its errors carry line, column and field name.
        let from_file = Self::from_toml(origin, text)?;
        let overrides: Vec<(&String, &String)> =
            env.iter().filter(|(k, _)| k.starts_with(ENV_PREFIX) && k.as_str() != ENV_CONFIG).collect();
        if overrides.is_empty() {
            return Ok(from_file);
        }
        let mut table = to_table(&from_file)?;
        for (var, value) in overrides {
            apply_env(&mut table, var, value)?;
        }
        let merged = toml::Value::Table(table);
        merged.try_into().map_err(|e: toml::de::Error| ConfigError::InvalidEnv {
            var: "CYBO_*".to_owned(),
            value: String::new(),
            reason: e.message().to_owned(),
        })
    }
}

fn to_table(config: &Config) -> Result<toml::Table, ConfigError> {
    toml::Table::try_from(config).map_err(|e| ConfigError::InvalidEnv {
        var: "CYBO_*".to_owned(),
        value: String::new(),
        reason: format!("configuration cannot be re-encoded: {e}"),
    })
}

/// Splits a variable name into `(section, field)`.
fn setting_of(var: &str) -> Result<(String, String), ConfigError> {
    match var {
        ENV_LOG => return Ok(("log".to_owned(), "filter".to_owned())),
        ENV_LOG_FORMAT => return Ok(("log".to_owned(), "format".to_owned())),
        _ => {}
    }
    let rest = &var[ENV_PREFIX.len()..];
    match rest.split_once("__") {
        Some((section, field)) if !section.is_empty() && !field.is_empty() => {
            Ok((section.to_ascii_lowercase(), field.to_ascii_lowercase()))
        }
        _ => Err(ConfigError::UnknownEnv {
            var: var.to_owned(),
            reason: format!("expected {ENV_CONFIG}, {ENV_LOG}, {ENV_LOG_FORMAT} or CYBO_<SECTION>__<FIELD>"),
        }),
    }
}

fn apply_env(table: &mut toml::Table, var: &str, value: &str) -> Result<(), ConfigError> {
    let (section, field) = setting_of(var)?;
    let known_sections = || table.keys().cloned().collect::<Vec<_>>().join(", ");
    let sections = known_sections();
    let Some(toml::Value::Table(fields)) = table.get_mut(&section) else {
        return Err(ConfigError::UnknownEnv {
            var: var.to_owned(),
            reason: format!("unknown section `{section}`, expected one of {sections}"),
        });
    };
    let Some(current) = fields.get(&field) else {
        let names = fields.keys().cloned().collect::<Vec<_>>().join(", ");
        return Err(ConfigError::UnknownEnv {
            var: var.to_owned(),
            reason: format!("unknown field `{field}` in [{section}], expected one of {names}"),
        });
    };
    let invalid = |reason: String| ConfigError::InvalidEnv { var: var.to_owned(), value: value.to_owned(), reason };
    let parsed = match current {
        toml::Value::String(_) => toml::Value::String(value.to_owned()),
        toml::Value::Integer(_) => value
            .trim()
            .parse::<i64>()
            .map(toml::Value::Integer)
            .map_err(|e| invalid(format!("`{section}.{field}` takes an integer: {e}")))?,
        toml::Value::Float(_) => value
            .trim()
            .parse::<f64>()
            .map(toml::Value::Float)
            .map_err(|e| invalid(format!("`{section}.{field}` takes a number: {e}")))?,
        toml::Value::Boolean(_) => value
            .trim()
            .parse::<bool>()
            .map(toml::Value::Boolean)
            .map_err(|e| invalid(format!("`{section}.{field}` takes true or false: {e}")))?,
        other => {
            return Err(invalid(format!(
                "`{section}.{field}` is a {} and cannot be set from the environment",
                other.type_str()
            )));
        }
    };
    // Check the value's meaning (e.g. a socket address, an enum name) now, so
    // the error names the variable rather than the merged document.
    let mut probe = toml::Table::new();
    let mut probe_section = fields.clone();
    probe_section.insert(field.clone(), parsed.clone());
    probe.insert(section.clone(), toml::Value::Table(probe_section));
    if let Err(e) = toml::Value::Table(probe).try_into::<Config>() {
        return Err(invalid(e.message().to_owned()));
    }
    fields.insert(field, parsed);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(pairs: &[(&str, &str)]) -> BTreeMap<String, String> {
        pairs.iter().map(|(k, v)| ((*k).to_owned(), (*v).to_owned())).collect()
    }

    #[test]
    fn empty_sources_give_the_defaults() -> Result<(), ConfigError> {
        let c = Config::from_sources("<t>", "", &env(&[]))?;
        assert_eq!(c, Config::default());
        assert_eq!(c.planner.listen, loopback(50052));
        assert_eq!(c.server.drain_timeout(), Duration::from_secs(5));
        Ok(())
    }

    #[test]
    fn file_then_env_override() -> Result<(), ConfigError> {
        let text =
            "[server]\ndrain_timeout_ms = 100\n[planner]\nlisten = \"127.0.0.1:7000\"\n[bridge]\nbackend = \"g1\"\n";
        let c = Config::from_sources(
            "<t>",
            text,
            &env(&[
                ("CYBO_SERVER__DRAIN_TIMEOUT_MS", "250"),
                ("CYBO_LOG", "debug"),
                ("CYBO_LOG_FORMAT", "json"),
                ("CYBO_AGENT__LISTEN", "0.0.0.0:9000"),
                ("PATH", "/ignored"),
            ]),
        )?;
        assert_eq!(c.server.drain_timeout_ms, 250);
        assert_eq!(c.planner.listen, loopback(7000));
        assert_eq!(c.agent.listen.port(), 9000);
        assert_eq!(c.bridge.backend, BridgeBackend::G1);
        assert_eq!(c.log.filter, "debug");
        assert_eq!(c.log.format, LogFormat::Json);
        Ok(())
    }

    #[test]
    fn unknown_file_fields_are_named() {
        for (text, field) in [
            ("[planner]\nlisten = \"127.0.0.1:1\"\nbackend = \"x\"\n", "backend"),
            ("[plannr]\n", "plannr"),
            ("[server]\ndrain_timeout = 3\n", "drain_timeout"),
        ] {
            let err =
                Config::from_sources("cybo.toml", text, &env(&[])).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(err.contains(&format!("`{field}`")), "{err}");
            assert!(err.contains("cybo.toml"), "{err}");
        }
    }

    #[test]
    fn bad_env_is_named() {
        for (var, value, needle) in [
            ("CYBO_PLANNER__BACKEND", "x", "unknown field `backend`"),
            ("CYBO_PLANNR__LISTEN", "x", "unknown section `plannr`"),
            ("CYBO_WHATEVER", "1", "CYBO_WHATEVER"),
            ("CYBO_SERVER__DRAIN_TIMEOUT_MS", "soon", "takes an integer"),
            ("CYBO_PLANNER__LISTEN", "nowhere", "CYBO_PLANNER__LISTEN"),
            ("CYBO_LOG_FORMAT", "xml", "CYBO_LOG_FORMAT"),
        ] {
            let err =
                Config::from_sources("<t>", "", &env(&[(var, value)])).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(err.contains(needle), "{var}: {err}");
            assert!(err.contains(var), "{var}: {err}");
        }
    }

    #[test]
    fn load_reads_the_file_named_by_cybo_config() -> Result<(), Box<dyn std::error::Error>> {
        let dir = std::env::temp_dir().join(format!("cybo-runtime-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir)?;
        let file = dir.join("cybo.toml");
        std::fs::write(&file, "[execution]\nlisten = \"127.0.0.1:6055\"\n")?;
        let c = Config::load(None, &env(&[("CYBO_CONFIG", &file.display().to_string())]))?;
        assert_eq!(c.execution.listen, loopback(6055));
        let missing = Config::load(Some(&dir.join("absent.toml")), &env(&[]));
        assert!(matches!(missing, Err(ConfigError::Read { .. })));
        std::fs::remove_dir_all(&dir)?;
        Ok(())
    }

    #[test]
    fn bridge_g1_settings_and_their_errors() -> Result<(), ConfigError> {
        let text = "[bridge]\nbackend = \"g1\"\ndds_domain = 1\ndds_interface = \"lo\"\ng1_mode = \"low\"\n";
        let c = Config::from_sources("<t>", text, &env(&[("CYBO_BRIDGE__G1_WATCHDOG_MS", "80")]))?;
        assert_eq!((c.bridge.dds_domain, c.bridge.dds_interface.as_str()), (1, "lo"));
        assert_eq!(c.bridge.g1_mode, G1Mode::Low);
        assert_eq!(c.bridge.g1_watchdog_ms, 80);
        assert_eq!(c.bridge.camera, CameraKind::None);
        for (text, needle) in [
            ("[bridge]\ng1_mode = \"fast\"\n", "fast"),
            ("[bridge]\ndds_domain = 70000\n", "dds_domain"),
            ("[bridge]\ndds_iface = \"lo\"\n", "dds_iface"),
        ] {
            let err = Config::from_sources("<t>", text, &env(&[])).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(err.contains(needle), "{err}");
        }
        Ok(())
    }

    #[test]
    fn telemetry_metrics_listen_defaults_and_turns_off() -> Result<(), ConfigError> {
        assert_eq!(Config::default().telemetry.metrics_listen, Some(loopback(DEFAULT_METRICS_PORT)));
        let c = Config::from_sources("<t>", "[telemetry]\nmetrics_listen = \"\"\n", &env(&[]))?;
        assert_eq!(c.telemetry.metrics_listen, None);
        let c = Config::from_sources("<t>", "", &env(&[("CYBO_TELEMETRY__METRICS_LISTEN", "0.0.0.0:9100")]))?;
        assert_eq!(c.telemetry.metrics_listen.map(|a| a.port()), Some(9100));
        for (text, vars, needle) in [
            ("[telemetry]\nmetrics_port = 1\n", vec![], "metrics_port"),
            ("[telemetry]\nmetrics_listen = \"here\"\n", vec![], "127.0.0.1:9464"),
            ("", vec![("CYBO_TELEMETRY__METRICS_LISTEN", "here")], "CYBO_TELEMETRY__METRICS_LISTEN"),
            ("", vec![("CYBO_TELEMETRY__ENDPOINT", "x")], "unknown field `endpoint`"),
        ] {
            let err = Config::from_sources("<t>", text, &env(&vars)).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(err.contains(needle), "{err}");
        }
        Ok(())
    }

    #[test]
    fn agent_section_with_tokens_and_overrides() -> Result<(), ConfigError> {
        let text = "[agent]\nhttp_listen = \"127.0.0.1:0\"\nstore = \"t.sqlite3\"\n\
                    [[agent.tokens]]\nname = \"ops\"\ntoken = \"s3cret\"\nscopes = [\"read\", \"command\"]\n";
        let c = Config::from_sources("<t>", text, &env(&[("CYBO_AGENT__PLANNER", "planner:50052")]))?;
        assert_eq!(c.agent.http_listen.port(), 0);
        assert_eq!(c.agent.store, "t.sqlite3");
        assert_eq!(c.agent.planner, "planner:50052");
        assert_eq!(c.agent.tokens.len(), 1);
        assert_eq!(c.agent.tokens[0].scopes, vec![TokenScope::Read, TokenScope::Command]);
        assert!(!format!("{:?}", c.agent.tokens[0]).contains("s3cret"), "Debug redacts the secret");
        let err = Config::from_sources("<t>", "[[agent.tokens]]\ntoken = \"x\"\nscopes = [\"admin\"]\n", &env(&[]))
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(err.contains("admin"), "{err}");
        Ok(())
    }
}
