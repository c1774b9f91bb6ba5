//! One error enum per service, mapped to both a gRPC code and an HTTP status.
//!
//! A service implements [`ServiceError`] for its `thiserror` enum and turns
//! errors into statuses with [`to_status`]. Errors whose code is internal
//! ([`is_internal`]) are logged once, with their source chain, and the client
//! gets only a generic message; every other error's `Display` is the message,
//! so it must be written for the caller (field paths, what is missing).

use http::StatusCode;
use tonic::Code;

/// A service's error type.
pub trait ServiceError: std::error::Error {
    /// The gRPC code this error answers with.
    fn code(&self) -> Code;

    /// The HTTP status for the HTTP/JSON API; by default derived from [`ServiceError::code`].
    fn http_status(&self) -> StatusCode {
        http_status(self.code())
    }
}

/// An RPC whose logic arrives with a later issue: answered `UNIMPLEMENTED`
/// with a message naming what is missing and which issue brings it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{rpc} is not implemented yet: {missing} (arrives with issue {issue})")]
pub struct NotYet {
    /// The RPC, e.g. `PlannerService.Plan`.
    pub rpc: &'static str,
    /// What is missing, in words.
    pub missing: &'static str,
    /// The issue that brings it.
    pub issue: u32,
}

impl ServiceError for NotYet {
    fn code(&self) -> Code {
        Code::Unimplemented
    }
}

/// Whether errors with `code` hide their details from clients.
pub fn is_internal(code: Code) -> bool {
    matches!(code, Code::Internal | Code::Unknown | Code::DataLoss)
}

/// The message a client sees for an internal error.
pub const INTERNAL_MESSAGE: &str = "internal error; details are in the server log";

/// The client-facing message of `err`.
pub fn public_message<E: ServiceError + ?Sized>(err: &E) -> String {
    if is_internal(err.code()) { INTERNAL_MESSAGE.to_owned() } else { err.to_string() }
}

/// The gRPC status for `err`; internal errors are logged here (once) and
/// reach the client only as [`INTERNAL_MESSAGE`].
pub fn to_status<E: ServiceError + ?Sized>(err: &E) -> tonic::Status {
    let code = err.code();
    if is_internal(code) {
        tracing::error!(code = ?code, error = %err, chain = %Chain(err), "internal error");
    } else {
        tracing::debug!(code = ?code, error = %err, "request rejected");
    }
    tonic::Status::new(code, public_message(err))
}

/// The conventional HTTP status of a gRPC code (as in google.rpc.Code).
pub fn http_status(code: Code) -> StatusCode {
    match code {
        Code::Ok => StatusCode::OK,
        Code::InvalidArgument | Code::FailedPrecondition | Code::OutOfRange => StatusCode::BAD_REQUEST,
        Code::Unauthenticated => StatusCode::UNAUTHORIZED,
        Code::PermissionDenied => StatusCode::FORBIDDEN,
        Code::NotFound => StatusCode::NOT_FOUND,
        Code::AlreadyExists | Code::Aborted => StatusCode::CONFLICT,
        Code::ResourceExhausted => StatusCode::TOO_MANY_REQUESTS,
        // 499 "client closed request", as google.rpc.Code maps CANCELLED.
        Code::Cancelled => StatusCode::from_u16(499).unwrap_or(StatusCode::BAD_REQUEST),
        Code::Unimplemented => StatusCode::NOT_IMPLEMENTED,
        Code::Unavailable => StatusCode::SERVICE_UNAVAILABLE,
        Code::DeadlineExceeded => StatusCode::GATEWAY_TIMEOUT,
        Code::Unknown | Code::Internal | Code::DataLoss => StatusCode::INTERNAL_SERVER_ERROR,
    }
}

/// Displays an error's source chain, `a: b: c`.
struct Chain<'a, E: ?Sized>(&'a E);

impl<E: std::error::Error + ?Sized> std::fmt::Display for Chain<'_, E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let mut source = self.0.source();
        let mut first = true;
        while let Some(s) = source {
            if !first {
                f.write_str(": ")?;
            }
            write!(f, "{s}")?;
            first = false;
            source = s.source();
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, thiserror::Error)]
    enum Demo {
        #[error("bad field `x`")]
        Bad,
        #[error("disk on fire at /secret/path")]
        Broken(#[source] std::io::Error),
    }

    impl ServiceError for Demo {
        fn code(&self) -> Code {
            match self {
                Demo::Bad => Code::InvalidArgument,
                Demo::Broken(_) => Code::Internal,
            }
        }
    }

    #[test]
    fn client_errors_keep_their_message_internal_ones_do_not() {
        let s = to_status(&Demo::Bad);
        assert_eq!(s.code(), Code::InvalidArgument);
        assert_eq!(s.message(), "bad field `x`");
        assert_eq!(Demo::Bad.http_status(), StatusCode::BAD_REQUEST);

        let e = Demo::Broken(std::io::Error::other("inner"));
        let s = to_status(&e);
        assert_eq!(s.code(), Code::Internal);
        assert_eq!(s.message(), INTERNAL_MESSAGE);
        assert!(!s.message().contains("secret"));
        assert_eq!(e.http_status(), StatusCode::INTERNAL_SERVER_ERROR);
    }

    #[test]
    fn not_yet_names_what_and_where() {
        let s = to_status(&NotYet { rpc: "PlannerService.Plan", missing: "the rule planner", issue: 6 });
        assert_eq!(s.code(), Code::Unimplemented);
        assert_eq!(s.message(), "PlannerService.Plan is not implemented yet: the rule planner (arrives with issue 6)");
    }

    #[test]
    fn every_code_has_an_http_status() {
        assert_eq!(http_status(Code::Unimplemented), StatusCode::NOT_IMPLEMENTED);
        assert_eq!(http_status(Code::NotFound), StatusCode::NOT_FOUND);
        assert_eq!(http_status(Code::Cancelled).as_u16(), 499);
        assert_eq!(http_status(Code::DeadlineExceeded), StatusCode::GATEWAY_TIMEOUT);
    }
}
