//! Plumbing shared by every Cybo-Waiter service.
//!
//! - [`config`]: the typed configuration, a TOML file plus `CYBO_*` variables
//!   (the environment is a parameter, so tests are hermetic);
//! - [`telemetry`]: tracing set up from `CYBO_LOG` / `CYBO_LOG_FORMAT`, OTLP
//!   trace export opt-in by the `OTEL_*` variables, W3C trace context on gRPC;
//! - [`metrics`]: the Prometheus registry and its `/metrics` endpoint;
//! - [`shutdown`]: SIGTERM/SIGINT and an in-process trigger;
//! - [`serve`]: the gRPC serve helper (health, reflection, the tower stack,
//!   bounded drain);
//! - [`inproc`]: the in-process transport between services of one process;
//! - [`args`]: the tiny command line of single-service binaries;
//! - [`error`]: each service's error enum mapped to a gRPC code and an HTTP status.

pub mod args;
pub mod config;
pub mod error;
pub mod inproc;
pub mod metrics;
pub mod serve;
pub mod shutdown;
pub mod telemetry;

pub use config::{Config, ConfigError, ServerConfig, TelemetryConfig};
pub use error::{NotYet, ServiceError, to_status};
pub use serve::{ServeError, ServeOptions, serve, serve_with_local};
pub use telemetry::{TracedChannel, init_tracing};
