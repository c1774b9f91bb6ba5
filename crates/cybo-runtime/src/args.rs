//! The command line of a single-service binary (`cybo-planner`, ...):
//! `[--config FILE] [--listen ADDR] [--help]`. The `cybo` CLI has its own,
//! richer parser; this one keeps service binaries free of a CLI framework.

use std::net::SocketAddr;
use std::path::PathBuf;

/// Parsed arguments of a service binary.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ServiceArgs {
    /// `--config FILE`: the TOML config file (else `CYBO_CONFIG`, else defaults).
    pub config: Option<PathBuf>,
    /// `--listen ADDR`: overrides the service's `listen` setting.
    pub listen: Option<SocketAddr>,
}

/// What the command line asks for.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Invocation {
    /// Run the service.
    Run(ServiceArgs),
    /// Print this help text and exit successfully.
    Help(String),
}

/// A command line that does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{message}\n\n{usage}")]
pub struct ArgsError {
    /// What is wrong.
    pub message: String,
    /// The usage text.
    pub usage: String,
}

/// The usage text of service binary `bin`.
pub fn usage(bin: &str, about: &str) -> String {
    format!(
        "{about}\n\nUsage: {bin} [--config FILE] [--listen ADDR]\n\nOptions:\n  \
         --config FILE  TOML config file (default: $CYBO_CONFIG, else built-in defaults)\n  \
         --listen ADDR  address to listen on (default: the service's `listen` setting)\n  \
         -h, --help     print this help\n\nEnvironment: CYBO_LOG, CYBO_LOG_FORMAT=json|plain, \
         CYBO_<SECTION>__<FIELD> overrides any setting; OTEL_EXPORTER_OTLP_ENDPOINT (and the other \
         OTEL_* variables) exports traces over OTLP."
    )
}

/// Parses `args` (without the program name).
pub fn parse<I, S>(bin: &str, about: &str, args: I) -> Result<Invocation, ArgsError>
where
    I: IntoIterator<Item = S>,
    S: Into<String>,
{
    let fail = |message: String| ArgsError { message, usage: usage(bin, about) };
    let mut out = ServiceArgs::default();
    let mut args = args.into_iter().map(Into::into);
    while let Some(arg) = args.next() {
        let (flag, inline) = match arg.split_once('=') {
            Some((f, v)) if f.starts_with("--") => (f.to_owned(), Some(v.to_owned())),
            _ => (arg.clone(), None),
        };
        match flag.as_str() {
            "-h" | "--help" => return Ok(Invocation::Help(usage(bin, about))),
            "--config" | "--listen" => {
                let value = inline.or_else(|| args.next()).ok_or_else(|| fail(format!("{flag} needs a value")))?;
                if flag == "--config" {
                    out.config = Some(PathBuf::from(value));
                } else {
                    let addr = value.parse().map_err(|e| fail(format!("--listen {value:?}: {e}")))?;
                    out.listen = Some(addr);
                }
            }
            other => return Err(fail(format!("unexpected argument {other:?}"))),
        }
    }
    Ok(Invocation::Run(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_parse_both_ways() -> Result<(), ArgsError> {
        let inv = parse("b", "a", ["--config", "c.toml", "--listen=127.0.0.1:1"])?;
        assert_eq!(
            inv,
            Invocation::Run(ServiceArgs {
                config: Some(PathBuf::from("c.toml")),
                listen: Some(crate::config::loopback(1)),
            })
        );
        assert!(matches!(parse("b", "a", ["-h"])?, Invocation::Help(_)));
        assert!(parse("b", "a", ["--listen", "nope"]).is_err());
        assert!(parse("b", "a", ["--config"]).is_err());
        assert!(parse("b", "a", ["extra"]).is_err());
        Ok(())
    }
}

/// Why a single-service binary stopped.
#[derive(Debug, thiserror::Error)]
pub enum BinaryError {
    /// The command line is wrong.
    #[error("{0}")]
    Args(#[from] ArgsError),
    /// The configuration does not load.
    #[error(transparent)]
    Config(#[from] crate::ConfigError),
    /// Logging could not be set up.
    #[error(transparent)]
    Telemetry(#[from] crate::telemetry::TelemetryError),
    /// The listen address could not be bound.
    #[error("cannot listen on {addr}: {source}")]
    Bind {
        /// The address.
        addr: SocketAddr,
        /// The OS error.
        source: std::io::Error,
    },
    /// The server failed.
    #[error(transparent)]
    Serve(#[from] crate::ServeError),
}

/// The shutdown future a binary hands its server (SIGTERM/SIGINT).
pub type ShutdownFuture = std::pin::Pin<Box<dyn std::future::Future<Output = ()> + Send>>;

/// The whole `main` of a single-service binary: parse `--config`/`--listen`
/// (printing `--help`), load the configuration from the file and the
/// process environment, set up logging and tracing (as service `bin`),
/// serve `/metrics` (`telemetry.metrics_listen`), bind the service's address
/// (`listen(&config)` unless `--listen`), run until SIGTERM/SIGINT, and
/// flush the traces.
pub async fn serve_binary<F, Fut>(
    bin: &str,
    about: &str,
    listen: impl FnOnce(&crate::Config) -> SocketAddr,
    run: F,
) -> Result<(), BinaryError>
where
    F: FnOnce(crate::Config, tokio::net::TcpListener, ShutdownFuture) -> Fut,
    Fut: std::future::Future<Output = Result<(), crate::ServeError>>,
{
    let args = match parse(bin, about, std::env::args().skip(1))? {
        Invocation::Help(text) => {
            println!("{text}");
            return Ok(());
        }
        Invocation::Run(args) => args,
    };
    let config = crate::Config::load(args.config.as_deref(), &crate::config::process_env())?;
    crate::telemetry::init(&config.log, bin)?;
    let _metrics = crate::metrics::start(&config.telemetry).await;
    let addr = args.listen.unwrap_or_else(|| listen(&config));
    let listener = tokio::net::TcpListener::bind(addr).await.map_err(|source| BinaryError::Bind { addr, source })?;
    let served = run(config, listener, Box::pin(crate::shutdown::signal())).await;
    crate::telemetry::shutdown();
    served?;
    Ok(())
}
