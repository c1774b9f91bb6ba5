//! The one error type of the execution core.
//!
//! Every variant maps to a gRPC status at the boundary via [`ExecError::kind`]:
//! bad caller input is [`ErrorKind::InvalidArgument`] and always names the
//! offending field with a dotted path (`robot_state.joints.q[17]`,
//! `subtask.locomotion.gait_id`, `target`), so the server can put it in the
//! status message unchanged.

/// Coarse error class, mapped one-to-one onto `tonic::Code` by the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// The caller sent something malformed (INVALID_ARGUMENT).
    InvalidArgument,
    /// The call is well formed but not possible in the current state (FAILED_PRECONDITION).
    FailedPrecondition,
    /// A bug or a broken data file on our side (INTERNAL).
    Internal,
}

/// Errors of the execution core.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ExecError {
    /// Malformed input; `field` is the dotted path of the offending field.
    #[error("invalid argument `{field}`: {reason}")]
    InvalidArgument {
        /// Dotted path of the offending field.
        field: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Well-formed input that cannot be acted on now (e.g. `step` before `begin`).
    #[error("failed precondition: {0}")]
    FailedPrecondition(String),
    /// The policy file is not the expected TorchScript zip or its tensors have the wrong size.
    #[error("policy weights: {0}")]
    PolicyFormat(String),
    /// tract-onnx refused or failed to run the ONNX model.
    #[error("onnx: {0}")]
    Onnx(String),
    /// The QP solver could not be set up (a bug in the problem construction).
    #[error("solver setup: {0}")]
    Solver(String),
}

impl ExecError {
    /// Shorthand for [`ExecError::InvalidArgument`].
    pub fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        Self::InvalidArgument { field: field.into(), reason: reason.into() }
    }

    /// The class of this error, for the status-code mapping.
    pub fn kind(&self) -> ErrorKind {
        match self {
            Self::InvalidArgument { .. } => ErrorKind::InvalidArgument,
            Self::FailedPrecondition(_) => ErrorKind::FailedPrecondition,
            Self::PolicyFormat(_) | Self::Onnx(_) | Self::Solver(_) => ErrorKind::Internal,
        }
    }

    /// The field path of an [`ExecError::InvalidArgument`], if any.
    pub fn field(&self) -> Option<&str> {
        match self {
            Self::InvalidArgument { field, .. } => Some(field),
            _ => None,
        }
    }
}

/// The walking runtime's errors are the same cases (`cybo_locomotion`).
impl From<cybo_locomotion::error::LocoError> for ExecError {
    fn from(e: cybo_locomotion::error::LocoError) -> Self {
        use cybo_locomotion::error::LocoError;
        match e {
            LocoError::InvalidArgument { field, reason } => Self::InvalidArgument { field, reason },
            LocoError::PolicyFormat(m) => Self::PolicyFormat(m),
            LocoError::Onnx(m) => Self::Onnx(m),
        }
    }
}

/// Result alias of the crate.
pub type Result<T, E = ExecError> = std::result::Result<T, E>;

/// Rejects a non-finite value, naming `field` (`cybo_locomotion`'s check).
pub(crate) fn finite(field: &str, v: f64) -> Result<f64> {
    Ok(cybo_locomotion::error::finite(field, v)?)
}

/// Rejects a slice holding a non-finite value, naming `field[i]`.
pub(crate) fn all_finite(field: &str, vs: &[f64]) -> Result<()> {
    Ok(cybo_locomotion::error::all_finite(field, vs)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_values_name_their_index() {
        let err = all_finite("robot_state.joints.q", &[0.0, f64::NAN]).unwrap_err();
        assert_eq!(err.field(), Some("robot_state.joints.q[1]"));
        assert_eq!(err.kind(), ErrorKind::InvalidArgument);
        assert!(finite("x", f64::INFINITY).is_err());
        assert_eq!(finite("x", 1.5), Ok(1.5));
    }
}
