//! The planner's backend settings.
//!
//! `cybo_runtime::config::PlannerConfig` holds only `listen` today, and the
//! shared [`Config`] rejects unknown fields, so the backend settings are read
//! here: [`load`] takes the same TOML file and `CYBO_*` environment, lifts the
//! fields below out of `[planner]` (and the matching `CYBO_PLANNER__<FIELD>`
//! variables), and hands the rest to [`Config::from_sources`]. Every field is
//! flat so that each one can be set from the environment.
//!
//! ```toml
//! [planner]
//! listen = "127.0.0.1:50052"
//! backend = "rules"                # rules (default, no network) | openai | ollama
//! base_url = "http://127.0.0.1:8080/v1"   # default per backend, see below
//! model = "gpt-4o-mini"
//! api_key_env = "OPENAI_API_KEY"   # name of the variable holding the key (openai only; unset: no key sent)
//! connect_timeout_ms = 2000
//! request_timeout_ms = 60000       # one model call
//! max_attempts = 3                 # model answers per request, repairs included
//! max_retries = 2                  # per call, on timeouts, connection errors, 429 and 5xx
//! backoff_initial_ms = 250         # doubled after each retry...
//! backoff_max_ms = 4000            # ...up to this
//! temperature = 0.0
//! max_tokens = 4096                # 0: the server's default
//! send_image = true                # false for text-only models
//! jpeg_quality = 85
//! ```

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use cybo_runtime::{Config, ConfigError};
use serde::{Deserialize, Serialize};

/// Which planner answers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum BackendKind {
    /// The embedded rule planner: no network, deterministic.
    #[default]
    Rules,
    /// An OpenAI-compatible `/chat/completions` server (OpenAI, vLLM, llama.cpp).
    Openai,
    /// An Ollama server (`/api/chat`).
    Ollama,
}

impl BackendKind {
    /// The name in config files and in `PlanResponse.backend`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Rules => "rules",
            Self::Openai => "openai",
            Self::Ollama => "ollama",
        }
    }

    /// The base URL used when none is configured.
    pub fn default_base_url(self) -> &'static str {
        match self {
            Self::Rules => "",
            Self::Openai => "https://api.openai.com/v1",
            Self::Ollama => "http://127.0.0.1:11434",
        }
    }
}

/// The planner's backend settings (the `[planner]` fields besides `listen`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PlannerSettings {
    /// `rules`, `openai` or `ollama`.
    pub backend: BackendKind,
    /// Server base URL; empty: [`BackendKind::default_base_url`]. For
    /// `openai` it ends before `/chat/completions` (usually with `/v1`).
    pub base_url: String,
    /// Model name sent to the server.
    pub model: String,
    /// Name of the environment variable that holds the API key (`openai`).
    pub api_key_env: String,
    /// TCP connect timeout, milliseconds.
    pub connect_timeout_ms: u64,
    /// Timeout of one model call, milliseconds.
    pub request_timeout_ms: u64,
    /// Model answers per request, repairs included (at least 1).
    pub max_attempts: u32,
    /// Retries of one call on timeouts, connection errors, 429 and 5xx.
    pub max_retries: u32,
    /// First backoff, milliseconds; doubled after each retry.
    pub backoff_initial_ms: u64,
    /// Largest backoff, milliseconds.
    pub backoff_max_ms: u64,
    /// Sampling temperature.
    pub temperature: f64,
    /// Largest answer in tokens; 0: the server's default.
    pub max_tokens: u32,
    /// Attach the RGB frame (turn off for text-only models).
    pub send_image: bool,
    /// JPEG quality (1..=100) when a raw frame is encoded.
    pub jpeg_quality: u8,
}

impl Default for PlannerSettings {
    fn default() -> Self {
        Self {
            backend: BackendKind::Rules,
            base_url: String::new(),
            model: String::new(),
            api_key_env: "OPENAI_API_KEY".to_owned(),
            connect_timeout_ms: 2_000,
            request_timeout_ms: 60_000,
            max_attempts: 3,
            max_retries: 2,
            backoff_initial_ms: 250,
            backoff_max_ms: 4_000,
            temperature: 0.0,
            max_tokens: 4_096,
            send_image: true,
            jpeg_quality: 85,
        }
    }
}

/// The fields of [`PlannerSettings`], as written in `[planner]`.
pub const FIELDS: &[&str] = &[
    "backend",
    "base_url",
    "model",
    "api_key_env",
    "connect_timeout_ms",
    "request_timeout_ms",
    "max_attempts",
    "max_retries",
    "backoff_initial_ms",
    "backoff_max_ms",
    "temperature",
    "max_tokens",
    "send_image",
    "jpeg_quality",
];

impl PlannerSettings {
    /// The base URL without a trailing `/`.
    pub fn base_url(&self) -> String {
        let url = if self.base_url.trim().is_empty() { self.backend.default_base_url() } else { self.base_url.trim() };
        url.trim_end_matches('/').to_owned()
    }

    /// The connect timeout.
    pub fn connect_timeout(&self) -> Duration {
        Duration::from_millis(self.connect_timeout_ms)
    }

    /// The timeout of one model call.
    pub fn request_timeout(&self) -> Duration {
        Duration::from_millis(self.request_timeout_ms)
    }

    /// The backoff before retry `n` (0-based): initial · 2ⁿ, capped.
    pub fn backoff(&self, n: u32) -> Duration {
        let factor = 1u64.checked_shl(n.min(20)).unwrap_or(u64::MAX);
        Duration::from_millis(self.backoff_initial_ms.saturating_mul(factor).min(self.backoff_max_ms))
    }

    /// The API key: the value of the variable named by `api_key_env` in
    /// `env`, if set and not empty.
    pub fn api_key(&self, env: &BTreeMap<String, String>) -> Option<String> {
        env.get(&self.api_key_env).map(|v| v.trim().to_owned()).filter(|v| !v.is_empty())
    }

    /// Checks values a config file can get wrong.
    pub fn check(&self) -> Result<(), String> {
        if self.backend != BackendKind::Rules && self.model.trim().is_empty() {
            return Err(format!("planner.model must be set for the {} backend", self.backend.as_str()));
        }
        if self.max_attempts == 0 {
            return Err("planner.max_attempts must be at least 1".to_owned());
        }
        if self.request_timeout_ms == 0 || self.connect_timeout_ms == 0 {
            return Err("planner timeouts must be positive".to_owned());
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return Err("planner.jpeg_quality must be in 1..=100".to_owned());
        }
        if !self.temperature.is_finite() || self.temperature < 0.0 {
            return Err("planner.temperature must be a non-negative number".to_owned());
        }
        let url = self.base_url();
        if self.backend != BackendKind::Rules && !(url.starts_with("http://") || url.starts_with("https://")) {
            return Err(format!("planner.base_url must start with http:// or https://, got {url:?}"));
        }
        Ok(())
    }
}

/// Why the settings could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum SettingsError {
    /// The shared configuration failed.
    #[error(transparent)]
    Config(#[from] ConfigError),
    /// The planner's own fields failed.
    #[error("invalid planner setting: {0}")]
    Planner(String),
}

/// Loads the shared configuration and the planner settings from one TOML
/// file (`path`, else `CYBO_CONFIG`, else defaults) and the `CYBO_*`
/// variables of `env`. `env` may hold other variables too; they are ignored.
pub fn load(path: Option<&Path>, env: &BTreeMap<String, String>) -> Result<(Config, PlannerSettings), SettingsError> {
    let path = path.map(Path::to_path_buf).or_else(|| env.get(cybo_runtime::config::ENV_CONFIG).map(PathBuf::from));
    let text = match &path {
        Some(p) => std::fs::read_to_string(p).map_err(|source| ConfigError::Read { path: p.clone(), source })?,
        None => String::new(),
    };
    let origin = path.as_deref().map_or_else(|| "<defaults>".to_owned(), |p| p.display().to_string());
    from_sources(&origin, &text, env)
}

/// Like [`load`], with the file's text given.
pub fn from_sources(
    origin: &str,
    text: &str,
    env: &BTreeMap<String, String>,
) -> Result<(Config, PlannerSettings), SettingsError> {
    let mut table: toml::Table =
        toml::from_str(text).map_err(|source| ConfigError::File { origin: origin.to_owned(), source })?;
    let mut ours = toml::Table::new();
    if let Some(toml::Value::Table(planner)) = table.get_mut("planner") {
        for field in FIELDS {
            if let Some(v) = planner.remove(*field) {
                ours.insert((*field).to_owned(), v);
            }
        }
    }
    let mut settings: PlannerSettings = toml::Value::Table(ours.clone()).try_into().map_err(|e: toml::de::Error| {
        // Name the field: the first one that fails alone.
        let field = ours.iter().find_map(|(k, v)| {
            let mut one = toml::Table::new();
            one.insert(k.clone(), v.clone());
            toml::Value::Table(one).try_into::<PlannerSettings>().err().map(|_| k.clone())
        });
        let field = field.map_or_else(String::new, |f| format!("planner.{f}: "));
        SettingsError::Planner(format!("{origin}: {field}{}", e.message()))
    })?;
    let mut rest_env = BTreeMap::new();
    for (k, v) in env.iter().filter(|(k, _)| k.starts_with(cybo_runtime::config::ENV_PREFIX)) {
        match k.strip_prefix("CYBO_PLANNER__").map(str::to_ascii_lowercase) {
            Some(field) if FIELDS.contains(&field.as_str()) => apply(&mut settings, k, &field, v)?,
            _ => {
                rest_env.insert(k.clone(), v.clone());
            }
        }
    }
    settings.check().map_err(SettingsError::Planner)?;
    let rest = toml::to_string(&table).map_err(|e| SettingsError::Planner(e.to_string()))?;
    let config = Config::from_sources(origin, &rest, &rest_env)?;
    Ok((config, settings))
}

fn apply(settings: &mut PlannerSettings, var: &str, field: &str, value: &str) -> Result<(), SettingsError> {
    let mut table = match toml::Value::try_from(&*settings) {
        Ok(toml::Value::Table(t)) => t,
        _ => return Err(SettingsError::Planner("settings cannot be re-encoded".to_owned())),
    };
    let parsed = match table.get(field) {
        Some(toml::Value::String(_)) => toml::Value::String(value.to_owned()),
        Some(toml::Value::Integer(_)) => value
            .trim()
            .parse::<i64>()
            .map(toml::Value::Integer)
            .map_err(|e| SettingsError::Planner(format!("{var}={value:?}: takes an integer: {e}")))?,
        Some(toml::Value::Float(_)) => value
            .trim()
            .parse::<f64>()
            .map(toml::Value::Float)
            .map_err(|e| SettingsError::Planner(format!("{var}={value:?}: takes a number: {e}")))?,
        Some(toml::Value::Boolean(_)) => value
            .trim()
            .parse::<bool>()
            .map(toml::Value::Boolean)
            .map_err(|e| SettingsError::Planner(format!("{var}={value:?}: takes true or false: {e}")))?,
        _ => return Err(SettingsError::Planner(format!("{var}: not settable from the environment"))),
    };
    table.insert(field.to_owned(), parsed);
    *settings = toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| SettingsError::Planner(format!("{var}={value:?}: {}", e.message())))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(pairs: &[(&str, &str)]) -> BTreeMap<String, String> {
        pairs.iter().map(|(k, v)| ((*k).to_owned(), (*v).to_owned())).collect()
    }

    #[test]
    fn defaults_are_rules() -> Result<(), SettingsError> {
        let (config, s) = from_sources("<t>", "", &env(&[]))?;
        assert_eq!(s, PlannerSettings::default());
        assert_eq!(config, Config::default());
        Ok(())
    }

    #[test]
    fn file_and_env_fill_both_halves() -> Result<(), SettingsError> {
        let text = "[planner]\nlisten = \"127.0.0.1:7000\"\nbackend = \"ollama\"\nmodel = \"qwen\"\n[server]\ndrain_timeout_ms = 9\n";
        let (config, s) = from_sources(
            "<t>",
            text,
            &env(&[("CYBO_PLANNER__MAX_ATTEMPTS", "5"), ("CYBO_PLANNER__SEND_IMAGE", "false"), ("HOME", "/x")]),
        )?;
        assert_eq!(config.planner.listen.port(), 7000);
        assert_eq!(config.server.drain_timeout_ms, 9);
        assert_eq!(s.backend, BackendKind::Ollama);
        assert_eq!(s.model, "qwen");
        assert_eq!(s.max_attempts, 5);
        assert!(!s.send_image);
        assert_eq!(s.base_url(), "http://127.0.0.1:11434");
        Ok(())
    }

    #[test]
    fn bad_values_are_named() {
        for (text, vars, needle) in [
            ("[planner]\nbackend = \"gpt\"\n", vec![], "backend"),
            ("[planner]\nbackend = \"openai\"\n", vec![], "planner.model"),
            ("", vec![("CYBO_PLANNER__MAX_ATTEMPTS", "many")], "CYBO_PLANNER__MAX_ATTEMPTS"),
            ("[planner]\nbakend = \"rules\"\n", vec![], "bakend"),
        ] {
            let err = from_sources("<t>", text, &env(&vars)).err().map(|e| e.to_string()).unwrap_or_default();
            assert!(err.contains(needle), "{needle}: {err}");
        }
    }

    #[test]
    fn backoff_doubles_up_to_the_cap() {
        let s = PlannerSettings { backoff_initial_ms: 100, backoff_max_ms: 350, ..PlannerSettings::default() };
        assert_eq!(s.backoff(0), Duration::from_millis(100));
        assert_eq!(s.backoff(1), Duration::from_millis(200));
        assert_eq!(s.backoff(2), Duration::from_millis(350));
        assert_eq!(s.backoff(60), Duration::from_millis(350));
    }
}
