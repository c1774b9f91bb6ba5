//! Bearer tokens with two scopes: `read` (get, list, watch) and `command`
//! (submit, cancel, resume; implies `read`). With no tokens configured the
//! API is open, which [`check_exposure`] allows on loopback listeners only.

use crate::error::AgentError;
use cybo_runtime::config::{ApiToken, TokenScope};
use std::net::SocketAddr;

/// The configured tokens.
#[derive(Debug, Clone, Default)]
pub struct Auth {
    tokens: Vec<ApiToken>,
}

/// Compares without stopping at the first difference.
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The scope's name.
pub fn scope_name(scope: TokenScope) -> &'static str {
    match scope {
        TokenScope::Read => "read",
        TokenScope::Command => "command",
    }
}

impl Auth {
    /// Tokens from the config.
    pub fn new(tokens: &[ApiToken]) -> Self {
        Self { tokens: tokens.to_vec() }
    }

    /// Whether every request is allowed (no tokens configured).
    pub fn is_open(&self) -> bool {
        self.tokens.is_empty()
    }

    /// Checks an `Authorization` header value for `scope`.
    pub fn check(&self, authorization: Option<&str>, scope: TokenScope) -> Result<(), AgentError> {
        if self.is_open() {
            return Ok(());
        }
        let value =
            authorization.ok_or(AgentError::Unauthenticated("missing bearer token (Authorization: Bearer <token>)"))?;
        let secret = value
            .split_once(' ')
            .filter(|(scheme, _)| scheme.eq_ignore_ascii_case("bearer"))
            .map(|(_, t)| t.trim())
            .ok_or(AgentError::Unauthenticated("the Authorization header must be `Bearer <token>`"))?;
        // Look at every token, so timing tells nothing about which matched.
        let mut found: Option<&ApiToken> = None;
        for t in &self.tokens {
            if same(t.token.as_bytes(), secret.as_bytes()) {
                found = Some(t);
            }
        }
        let token = found.ok_or(AgentError::Unauthenticated("unknown bearer token"))?;
        let allowed =
            token.scopes.contains(&scope) || (scope == TokenScope::Read && token.scopes.contains(&TokenScope::Command));
        if allowed {
            Ok(())
        } else {
            Err(AgentError::Forbidden { token: token.name.clone(), scope: scope_name(scope) })
        }
    }
}

/// Refuses an open API (no tokens) on a listener beyond loopback.
pub fn check_exposure(auth: &Auth, addrs: &[SocketAddr]) -> Result<(), String> {
    if !auth.is_open() {
        return Ok(());
    }
    match addrs.iter().find(|a| !a.ip().is_loopback()) {
        Some(a) => Err(format!(
            "the Agent API would listen on {a} beyond loopback without authentication; configure [[agent.tokens]] or listen on 127.0.0.1"
        )),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn auth() -> Auth {
        Auth::new(&[
            ApiToken { name: "viewer".into(), token: "r-token".into(), scopes: vec![TokenScope::Read] },
            ApiToken { name: "ops".into(), token: "c-token".into(), scopes: vec![TokenScope::Command] },
        ])
    }

    #[test]
    fn scopes_and_statuses() {
        let a = auth();
        assert!(a.check(Some("Bearer r-token"), TokenScope::Read).is_ok());
        assert!(a.check(Some("bearer c-token"), TokenScope::Read).is_ok(), "command implies read");
        assert!(a.check(Some("Bearer c-token"), TokenScope::Command).is_ok());
        assert!(matches!(a.check(Some("Bearer r-token"), TokenScope::Command), Err(AgentError::Forbidden { .. })));
        for bad in [None, Some("Bearer nope"), Some("Basic r-token"), Some("r-token")] {
            assert!(matches!(a.check(bad, TokenScope::Read), Err(AgentError::Unauthenticated(_))), "{bad:?}");
        }
        assert!(Auth::default().check(None, TokenScope::Command).is_ok());
    }

    #[test]
    fn open_api_only_on_loopback() {
        let open = Auth::default();
        let lo: SocketAddr = ([127, 0, 0, 1], 1).into();
        let any: SocketAddr = ([0, 0, 0, 0], 1).into();
        assert!(check_exposure(&open, &[lo]).is_ok());
        assert!(check_exposure(&open, &[lo, any]).is_err());
        assert!(check_exposure(&auth(), &[any]).is_ok());
    }
}
