//! Tracing initialisation: `CYBO_LOG` (an `EnvFilter` directive) and
//! `CYBO_LOG_FORMAT=json|plain`, both read through [`crate::config::LogConfig`].
//!
//! Events go to stderr, so stdout stays free for command output (`cybo schema`,
//! the `cybo up` port table). OpenTelemetry export is opt-in and arrives with
//! issue 10.

use crate::config::{LogConfig, LogFormat};
use tracing_subscriber::EnvFilter;

/// Why tracing could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum TelemetryError {
    /// The filter directive does not parse.
    #[error("invalid log filter {filter:?}: {reason}")]
    Filter {
        /// The directive.
        filter: String,
        /// The parser's complaint.
        reason: String,
    },
}

/// Installs the global tracing subscriber described by `log`.
///
/// Returns `Ok(false)` when a global subscriber was already installed (for
/// example by a test harness); the existing one is kept.
pub fn init_tracing(log: &LogConfig) -> Result<bool, TelemetryError> {
    let filter = EnvFilter::try_new(&log.filter)
        .map_err(|e| TelemetryError::Filter { filter: log.filter.clone(), reason: e.to_string() })?;
    let builder = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let installed = match log.format {
        LogFormat::Plain => builder.try_init().is_ok(),
        LogFormat::Json => builder.json().flatten_event(true).try_init().is_ok(),
    };
    Ok(installed)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_bad_filter_is_an_error() {
        let log = LogConfig { filter: "info,[=".to_owned(), format: LogFormat::Plain };
        assert!(matches!(init_tracing(&log), Err(TelemetryError::Filter { .. })));
    }
}
