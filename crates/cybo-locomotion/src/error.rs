//! The errors of the walking runtime. The execution service turns them into
//! its own error (`cybo_execution::error::ExecError`, same variants and
//! texts) with `?`; bad input always names the field.

/// Errors of the gait table and the policy runtime.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LocoError {
    /// Malformed input; `field` is the dotted path of the offending field.
    #[error("invalid argument `{field}`: {reason}")]
    InvalidArgument {
        /// Dotted path of the offending field.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// The policy file is not the expected TorchScript zip or its tensors have the wrong size.
    #[error("policy weights: {0}")]
    PolicyFormat(String),
    /// tract-onnx refused or failed to run the ONNX model.
    #[error("onnx: {0}")]
    Onnx(String),
}

impl LocoError {
    /// Shorthand for [`LocoError::InvalidArgument`].
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidArgument { field: field.into(), reason: reason.into() }
    }

    /// The field path of an [`LocoError::InvalidArgument`], if any.
    pub fn field(&self) -> Option<&str> {
        match self {
            Self::InvalidArgument { field, .. } => Some(field),
            _ => None,
        }
    }
}

/// Result alias of the crate.
pub type Result<T, E = LocoError> = std::result::Result<T, E>;

/// Rejects a non-finite value, naming `field`.
pub fn finite(field: &str, v: f64) -> Result<f64> {
    if v.is_finite() { Ok(v) } else { Err(LocoError::invalid(field, format!("must be finite, got {v}"))) }
}

/// Rejects a slice holding a non-finite value, naming `field[i]`.
pub fn all_finite(field: &str, vs: &[f64]) -> Result<()> {
    match vs.iter().position(|v| !v.is_finite()) {
        None => Ok(()),
        Some(i) => Err(LocoError::invalid(format!("{field}[{i}]"), format!("must be finite, got {}", vs[i]))),
    }
}
