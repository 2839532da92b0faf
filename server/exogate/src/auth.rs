//! Who may use the admin surface (gRPC `exogate.v1.Models` and HTTP `/v1/`): the bearer token,
//! checked in constant time, never logged. A leaf: the admin services, the HTTP router and the
//! gRPC server all check through it.

/// A token that cannot be used.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TokenError {
    #[error("the admin token is empty")]
    Empty,
    #[error("the admin token is shorter than 16 characters")]
    TooShort,
}

use std::sync::Arc;

/// Who may use the admin surface.
#[derive(Clone, Default)]
pub struct AdminAuth {
    token: Option<Arc<str>>,
    /// Reads (List, Get, GET /v1/...) need the token too.
    pub protect_read: bool,
}

impl std::fmt::Debug for AdminAuth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the token itself.
        f.debug_struct("AdminAuth")
            .field("token", &self.token.as_ref().map(|_| "<set>"))
            .field("protect_read", &self.protect_read)
            .finish()
    }
}

/// Why a call was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Denied {
    /// No or a wrong token.
    Unauthenticated,
    /// Writes are off: the server has no admin token.
    Disabled,
}

impl AdminAuth {
    /// `token`: the admin token (surrounding whitespace, e.g. a file's newline, is trimmed).
    pub fn new(token: Option<String>, protect_read: bool) -> Result<Self, TokenError> {
        let token = match token.map(|t| t.trim().to_string()) {
            Some(t) if t.is_empty() => return Err(TokenError::Empty),
            Some(t) if t.len() < 16 => return Err(TokenError::TooShort),
            Some(t) => Some(Arc::from(t)),
            None => None,
        };
        Ok(Self {
            token,
            protect_read,
        })
    }

    pub fn has_token(&self) -> bool {
        self.token.is_some()
    }

    /// Checks an `authorization` header value for a read (`write = false`) or a write.
    pub fn check(&self, authorization: Option<&str>, write: bool) -> Result<(), Denied> {
        if !write && !self.protect_read {
            return Ok(());
        }
        let Some(token) = &self.token else {
            return if write { Err(Denied::Disabled) } else { Ok(()) };
        };
        let given = authorization
            .and_then(|h| {
                h.strip_prefix("Bearer ")
                    .or_else(|| h.strip_prefix("bearer "))
            })
            .map(str::trim);
        match given {
            Some(g) if constant_time_eq(g.as_bytes(), token.as_bytes()) => Ok(()),
            _ => Err(Denied::Unauthenticated),
        }
    }
}

/// Compares without an early exit on the first differing byte (the length may leak).
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_checked() {
        let a = AdminAuth::new(Some("s3cret-token-0123456789\n".into()), false).expect("valid");
        assert_eq!(
            a.check(Some("Bearer s3cret-token-0123456789"), true),
            Ok(())
        );
        assert_eq!(
            a.check(Some("Bearer s3cret-token-012345678"), true),
            Err(Denied::Unauthenticated)
        );
        assert_eq!(a.check(None, true), Err(Denied::Unauthenticated));
        assert_eq!(
            a.check(Some("s3cret-token-0123456789"), true),
            Err(Denied::Unauthenticated),
            "the Bearer scheme is required"
        );
        assert_eq!(a.check(None, false), Ok(()), "reads open by default");
        let p = AdminAuth::new(Some("s3cret-token-0123456789".into()), true).expect("valid");
        assert_eq!(p.check(None, false), Err(Denied::Unauthenticated));
        let off = AdminAuth::new(None, false).expect("valid");
        assert_eq!(off.check(Some("Bearer x"), true), Err(Denied::Disabled));
        assert!(AdminAuth::new(Some("short".into()), false).is_err());
        assert!(!format!("{a:?}").contains("s3cret"), "never logged");
    }
}
