//! Errors of the simulator. Every variant names the offending field.

/// Errors from loading scenes, commands and queries.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// The scene text is not valid TOML or does not fit the schema (unknown
    /// or missing keys, wrong types). The message names the key and line.
    #[error("scene {file}: {message}")]
    Parse {
        /// File name or `<string>`.
        file: String,
        /// The parser's message (names the key).
        message: String,
    },
    /// A scene value is out of range or inconsistent.
    #[error("{field}: {message}")]
    InvalidScene {
        /// Field path, e.g. `object[2].size[1]`.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// Placement from a region found no free spot.
    #[error("{field}: no free spot found in the region after {tries} tries")]
    Placement {
        /// Field path of the region.
        field: String,
        /// Tries made.
        tries: usize,
    },
    /// A command value is NaN, infinite or otherwise unusable.
    #[error("{field}: {message}")]
    InvalidCommand {
        /// Field path, e.g. `base.vx`.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// A query (predicate key, argument, entity id) is unknown.
    #[error("{field}: {message}")]
    InvalidQuery {
        /// Field path, e.g. `args.support`.
        field: String,
        /// What is wrong.
        message: String,
    },
    /// Reading or writing a file failed.
    #[error("{path}: {message}")]
    Io {
        /// The path.
        path: String,
        /// The OS message.
        message: String,
    },
}

pub(crate) fn invalid(field: impl Into<String>, message: impl Into<String>) -> SimError {
    SimError::InvalidScene { field: field.into(), message: message.into() }
}

pub(crate) fn bad_command(field: impl Into<String>, message: impl Into<String>) -> SimError {
    SimError::InvalidCommand { field: field.into(), message: message.into() }
}

pub(crate) fn bad_query(field: impl Into<String>, message: impl Into<String>) -> SimError {
    SimError::InvalidQuery { field: field.into(), message: message.into() }
}
