//! Access control for every gRPC endpoint: a shared bearer token, read from a file or an
//! environment variable, checked in constant time by a server interceptor and attached by a
//! client interceptor. Refusals are counted and logged with the peer address.

use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use tonic::metadata::MetadataValue;
use tonic::{Request, Status};

/// Default environment variable holding the token.
pub const TOKEN_ENV: &str = "LUNAR_GRASP_TOKEN";

/// Where the shared secret comes from. Without a token file, `TOKEN_ENV` is read; with neither,
/// authentication is off (only allowed on loopback: see [`check_bind`]).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuthConfig {
    pub token_file: Option<PathBuf>,
}

/// A loaded shared secret.
#[derive(Clone)]
pub struct Token(Arc<str>);

impl std::fmt::Debug for Token {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("Token(***)")
    }
}

impl Token {
    pub fn new(secret: &str) -> anyhow::Result<Self> {
        let secret = secret.trim();
        anyhow::ensure!(secret.len() >= 16, "auth token must have at least 16 characters");
        anyhow::ensure!(secret.chars().all(|c| c.is_ascii_graphic()), "auth token must be printable ASCII");
        Ok(Self(secret.into()))
    }

    /// The token from `cfg.token_file`, else from `$LUNAR_GRASP_TOKEN`, else none.
    pub fn load(cfg: &AuthConfig) -> anyhow::Result<Option<Self>> {
        if let Some(path) = &cfg.token_file {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("auth.token_file {}: {e}", path.display()))?;
            return Self::new(&text).map(Some);
        }
        match std::env::var(TOKEN_ENV) {
            Ok(s) if !s.trim().is_empty() => Self::new(&s).map(Some),
            _ => Ok(None),
        }
    }

    fn header(&self) -> MetadataValue<tonic::metadata::Ascii> {
        format!("Bearer {}", self.0).parse().expect("token is printable ASCII")
    }
}

/// Constant-time comparison (no early exit on the first differing byte).
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Server side: rejects requests without the right `authorization: Bearer <token>`.
#[derive(Clone)]
pub struct ServerAuth {
    token: Option<Token>,
    refused: Arc<AtomicU64>,
}

impl ServerAuth {
    pub fn new(token: Option<Token>) -> Self {
        Self { token, refused: Arc::new(AtomicU64::new(0)) }
    }

    /// Requests refused so far.
    pub fn refused(&self) -> u64 {
        self.refused.load(Ordering::Relaxed)
    }
}

impl tonic::service::Interceptor for ServerAuth {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.token else { return Ok(request) };
        let expected = token.header();
        let ok = request
            .metadata()
            .get("authorization")
            .map(|v| same(v.as_bytes(), expected.as_bytes()))
            .unwrap_or(false);
        if ok {
            Ok(request)
        } else {
            let n = self.refused.fetch_add(1, Ordering::Relaxed) + 1;
            let peer = request.remote_addr().map(|a| a.to_string()).unwrap_or_else(|| "unknown".into());
            tracing::warn!(%peer, refused_total = n, "refused request: missing or wrong bearer token");
            Err(Status::unauthenticated("missing or wrong bearer token"))
        }
    }
}

/// Client side: attaches the token to every request.
#[derive(Clone, Debug)]
pub struct ClientAuth {
    token: Option<Token>,
}

impl ClientAuth {
    pub fn new(token: Option<Token>) -> Self {
        Self { token }
    }
}

impl tonic::service::Interceptor for ClientAuth {
    fn call(&mut self, mut request: Request<()>) -> Result<Request<()>, Status> {
        if let Some(token) = &self.token {
            request.metadata_mut().insert("authorization", token.header());
        }
        Ok(request)
    }
}

/// Refuses to serve without a token on a non-loopback address.
pub fn check_bind(addr: &std::net::SocketAddr, token: &Option<Token>) -> anyhow::Result<()> {
    if token.is_none() && !addr.ip().is_loopback() {
        anyhow::bail!(
            "refusing to listen on {addr} without an auth token: set auth.token_file or ${TOKEN_ENV}, \
             or listen on 127.0.0.1"
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor;

    const SECRET: &str = "0123456789abcdef-secret";

    fn with_header(v: Option<&str>) -> Request<()> {
        let mut r = Request::new(());
        if let Some(v) = v {
            r.metadata_mut().insert("authorization", v.parse().unwrap());
        }
        r
    }

    #[test]
    fn right_token_passes_wrong_or_missing_is_refused_and_counted() {
        let mut server = ServerAuth::new(Some(Token::new(SECRET).unwrap()));
        assert!(server.call(with_header(Some(&format!("Bearer {SECRET}")))).is_ok());
        let e = server.call(with_header(Some("Bearer 0123456789abcdef-wrong!"))).unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        assert!(server.call(with_header(None)).is_err());
        assert_eq!(server.refused(), 2);
    }

    #[test]
    fn client_attaches_what_server_expects() {
        let token = Token::new(SECRET).unwrap();
        let mut client = ClientAuth::new(Some(token.clone()));
        let req = client.call(Request::new(())).unwrap();
        assert!(ServerAuth::new(Some(token)).call(req).is_ok());
    }

    #[test]
    fn short_tokens_and_open_non_loopback_binds_are_rejected() {
        assert!(Token::new("short").is_err());
        let open: std::net::SocketAddr = "0.0.0.0:50051".parse().unwrap();
        let local: std::net::SocketAddr = "127.0.0.1:50051".parse().unwrap();
        assert!(check_bind(&open, &None).is_err());
        assert!(check_bind(&local, &None).is_ok());
        assert!(check_bind(&open, &Some(Token::new(SECRET).unwrap())).is_ok());
    }
}
