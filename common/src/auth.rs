//! Access control for every gRPC endpoint: a shared bearer token, read from a file or an
//! environment variable, checked in constant time by a server interceptor and attached by a
//! client interceptor; refusals are counted and logged with the peer address. Optional TLS
//! (rustls) lives in [`tls`]. iceoryx2 needs neither: shared memory never leaves the host, and
//! its files are protected by the file system.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock};

use serde::{Deserialize, Serialize};
use tonic::metadata::MetadataValue;
use tonic::{Request, Status};

use crate::config::{join, ConfigError, Validate};

pub mod tls;

/// Default environment variable holding the token.
pub const TOKEN_ENV: &str = "LUNAR_GRASP_TOKEN";
/// Environment variable naming a token file (read when no token file is configured).
pub const TOKEN_FILE_ENV: &str = "LUNAR_GRASP_TOKEN_FILE";
/// Environment variable naming the CA certificate clients trust (when `tls_ca` is unset).
pub const TLS_CA_ENV: &str = "LUNAR_GRASP_TLS_CA";

/// `[replay.auth]`: where the shared secret comes from, and TLS. Without a token file,
/// `$LUNAR_GRASP_TOKEN_FILE` or `$LUNAR_GRASP_TOKEN` is read; with none, authentication is off
/// (only allowed on loopback: see [`check_bind`]). TLS is on when the server has `tls_cert` and `tls_key`; clients verify
/// it with `tls_ca` and an `https://` endpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuthConfig {
    pub token_file: Option<PathBuf>,
    /// When the token file changes (or on SIGHUP) the service takes the new token and keeps
    /// accepting the previous one for this many seconds, so clients can be restarted with the
    /// new one without a gap.
    pub rotation_overlap_s: u64,
    /// Server certificate chain (PEM).
    pub tls_cert: Option<PathBuf>,
    /// Server private key (PEM).
    pub tls_key: Option<PathBuf>,
    /// CA certificate (PEM) clients trust for the server's certificate.
    pub tls_ca: Option<PathBuf>,
}

impl Default for AuthConfig {
    fn default() -> Self {
        Self {
            token_file: None,
            rotation_overlap_s: 300,
            tls_cert: None,
            tls_key: None,
            tls_ca: None,
        }
    }
}

impl Validate for AuthConfig {
    fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        let shown = |p: &Option<PathBuf>| {
            p.as_ref()
                .map_or("(unset)".into(), |p| p.display().to_string())
        };
        match (&self.tls_cert, &self.tls_key) {
            (Some(_), None) => Err(ConfigError::invalid(
                join(prefix, "tls_key"),
                shown(&self.tls_key),
                "must be set together with tls_cert",
            )),
            (None, Some(_)) => Err(ConfigError::invalid(
                join(prefix, "tls_cert"),
                shown(&self.tls_cert),
                "must be set together with tls_key",
            )),
            _ => Ok(()),
        }?;
        crate::config::check_range(
            prefix,
            "rotation_overlap_s",
            self.rotation_overlap_s,
            0,
            86_400,
        )
    }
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
        anyhow::ensure!(
            secret.len() >= 16,
            "auth token must have at least 16 characters"
        );
        anyhow::ensure!(
            secret.chars().all(|c| c.is_ascii_graphic()),
            "auth token must be printable ASCII"
        );
        Ok(Self(secret.into()))
    }

    /// The token from `cfg.token_file`, else the file named by `$LUNAR_GRASP_TOKEN_FILE`, else
    /// `$LUNAR_GRASP_TOKEN`, else none.
    pub fn load(cfg: &AuthConfig) -> anyhow::Result<Option<Self>> {
        if let Some(path) = Self::source(cfg) {
            let field = match cfg.token_file {
                Some(_) => "replay.auth.token_file".to_string(),
                None => format!("${TOKEN_FILE_ENV}"),
            };
            return Self::read_named(&path, &field).map(Some);
        }
        match std::env::var(TOKEN_ENV) {
            Ok(s) if !s.trim().is_empty() => Self::new(&s)
                .map(Some)
                .map_err(|e| e.context(format!("${TOKEN_ENV}"))),
            _ => Ok(None),
        }
    }

    /// The file [`Token::load`] reads (`cfg.token_file`, else `$LUNAR_GRASP_TOKEN_FILE`), if
    /// the token comes from one: the file a running service watches for a rotated token.
    pub fn source(cfg: &AuthConfig) -> Option<PathBuf> {
        cfg.token_file.clone().or_else(|| {
            std::env::var_os(TOKEN_FILE_ENV)
                .filter(|p| !p.is_empty())
                .map(PathBuf::from)
        })
    }

    /// A token file (surrounding whitespace ignored).
    pub fn read(path: &Path) -> anyhow::Result<Self> {
        Self::read_named(path, "replay.auth.token_file")
    }

    /// A token file; errors name `field`, where the path came from.
    fn read_named(path: &Path, field: &str) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("{field} {}: {e}", path.display()))?;
        Self::new(&text).map_err(|e| e.context(format!("{field} {}", path.display())))
    }

    /// A fresh random token: 32 bytes from the operating system's generator, hex-encoded.
    pub fn generate() -> anyhow::Result<Self> {
        use rand::TryRngCore;
        let mut bytes = [0u8; 32];
        rand::rngs::OsRng
            .try_fill_bytes(&mut bytes)
            .map_err(|e| anyhow::anyhow!("the operating system's random number generator: {e}"))?;
        let hex: String = bytes.iter().map(|b| format!("{b:02x}")).collect();
        Ok(Self(hex.into()))
    }

    /// Writes the token to `path`, readable by its owner only (mode 0600).
    pub fn write(&self, path: &Path) -> anyhow::Result<()> {
        use std::os::unix::fs::OpenOptionsExt;
        let _ = std::fs::remove_file(path);
        let mut f = std::fs::OpenOptions::new()
            .write(true)
            .create_new(true)
            .mode(0o600)
            .open(path)
            .map_err(|e| anyhow::anyhow!("writing token file {}: {e}", path.display()))?;
        writeln!(f, "{}", self.0)?;
        Ok(())
    }

    fn header(&self) -> MetadataValue<tonic::metadata::Ascii> {
        format!("Bearer {}", self.0)
            .parse()
            .expect("token is printable ASCII")
    }
}

/// Constant-time comparison (no early exit on the first differing byte).
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// The tokens a server accepts: the current one and, during a rotation's overlap, the one
/// before it until its deadline.
#[derive(Default)]
struct Accepted {
    current: Option<Token>,
    previous: Option<(Token, std::time::Instant)>,
}

impl Accepted {
    fn accepts(&self, header: &[u8]) -> bool {
        let matches = |t: &Token| same(header, t.header().as_bytes());
        self.current.as_ref().is_some_and(matches)
            || self
                .previous
                .as_ref()
                .is_some_and(|(t, until)| std::time::Instant::now() < *until && matches(t))
    }
}

/// Server side: rejects requests without the right `authorization: Bearer <token>`.
#[derive(Clone)]
pub struct ServerAuth {
    accepted: Arc<RwLock<Accepted>>,
    refused: Arc<AtomicU64>,
}

impl ServerAuth {
    pub fn new(token: Option<Token>) -> Self {
        Self::counting(token, Arc::new(AtomicU64::new(0)))
    }

    /// Counts refusals in `refused` (e.g. the replay service's stats counter).
    pub fn counting(token: Option<Token>, refused: Arc<AtomicU64>) -> Self {
        let accepted = Accepted {
            current: token,
            previous: None,
        };
        Self {
            accepted: Arc::new(RwLock::new(accepted)),
            refused,
        }
    }

    /// Whether requests are checked at all.
    pub fn enabled(&self) -> bool {
        self.read().current.is_some()
    }

    /// Makes `token` the one to accept, the current one still accepted for `overlap`; false
    /// (nothing changes) when `token` is already the current one or authentication is off.
    pub fn rotate(&self, token: Token, overlap: std::time::Duration) -> bool {
        let mut a = self.accepted.write().unwrap_or_else(|p| p.into_inner());
        match a.current.take() {
            Some(old) if same(old.0.as_bytes(), token.0.as_bytes()) => {
                a.current = Some(old);
                false
            }
            Some(old) => {
                a.previous = Some((old, std::time::Instant::now() + overlap));
                a.current = Some(token);
                true
            }
            None => false,
        }
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, Accepted> {
        self.accepted.read().unwrap_or_else(|p| p.into_inner())
    }

    /// Requests refused so far.
    pub fn refused(&self) -> u64 {
        self.refused.load(Ordering::Relaxed)
    }
}

impl tonic::service::Interceptor for ServerAuth {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let accepted = self.read();
        if accepted.current.is_none() {
            return Ok(request);
        }
        let ok = request
            .metadata()
            .get("authorization")
            .is_some_and(|v| accepted.accepts(v.as_bytes()));
        drop(accepted);
        if ok {
            Ok(request)
        } else {
            let n = self.refused.fetch_add(1, Ordering::Relaxed) + 1;
            let peer = request
                .remote_addr()
                .map(|a| a.to_string())
                .unwrap_or_else(|| "unknown".into());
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
            request
                .metadata_mut()
                .insert("authorization", token.header());
        }
        Ok(request)
    }
}

/// What a client needs to reach a protected service: the token to attach and, for `https://`
/// endpoints, the CA certificate (PEM) that signed the server's certificate.
#[derive(Clone, Debug, Default)]
pub struct ClientOptions {
    pub token: Option<Token>,
    pub tls_ca: Option<Arc<[u8]>>,
}

impl ClientOptions {
    /// From `[replay.auth]` and the environment (see [`Token::load`]; the CA from `tls_ca`,
    /// else `$LUNAR_GRASP_TLS_CA`).
    pub fn load(cfg: &AuthConfig) -> anyhow::Result<Self> {
        let token = Token::load(cfg)?;
        let (ca, field) = match &cfg.tls_ca {
            Some(p) => (Some(p.clone()), "replay.auth.tls_ca".to_string()),
            None => (
                std::env::var_os(TLS_CA_ENV)
                    .filter(|p| !p.is_empty())
                    .map(PathBuf::from),
                format!("${TLS_CA_ENV}"),
            ),
        };
        let tls_ca = match ca {
            Some(p) => Some(
                std::fs::read(&p)
                    .map_err(|e| anyhow::anyhow!("{field} {}: {e}", p.display()))?
                    .into(),
            ),
            None => None,
        };
        Ok(Self { token, tls_ca })
    }

    pub fn with_token(token: Token) -> Self {
        Self {
            token: Some(token),
            tls_ca: None,
        }
    }
}

static CLIENT_DEFAULTS: RwLock<Option<ClientOptions>> = RwLock::new(None);

/// Sets what this process's clients use when connected without explicit options (binaries
/// call it once their config is loaded).
pub fn set_client_defaults(opts: ClientOptions) {
    *CLIENT_DEFAULTS.write().unwrap_or_else(|p| p.into_inner()) = Some(opts);
}

/// The options set by [`set_client_defaults`], else those of the environment alone.
pub fn client_defaults() -> anyhow::Result<ClientOptions> {
    if let Some(o) = CLIENT_DEFAULTS
        .read()
        .unwrap_or_else(|p| p.into_inner())
        .as_ref()
    {
        return Ok(o.clone());
    }
    ClientOptions::load(&AuthConfig::default())
}

/// Refuses to serve without a token on a non-loopback address.
pub fn check_bind(addr: &std::net::SocketAddr, token: &Option<Token>) -> anyhow::Result<()> {
    if token.is_none() && !addr.ip().is_loopback() {
        anyhow::bail!(
            "refusing to listen on {addr} without an auth token: set replay.auth.token_file \
             (--token-file, ${TOKEN_FILE_ENV}) or ${TOKEN_ENV}, or listen on 127.0.0.1"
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
        assert!(server
            .call(with_header(Some(&format!("Bearer {SECRET}"))))
            .is_ok());
        let e = server
            .call(with_header(Some("Bearer 0123456789abcdef-wrong!")))
            .unwrap_err();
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

    #[test]
    fn token_files_and_their_errors_name_the_field() {
        let dir = std::env::temp_dir().join(format!("lg_auth_unit_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("token");
        let token = Token::generate().unwrap();
        token.write(&path).unwrap();
        use std::os::unix::fs::PermissionsExt;
        assert_eq!(
            std::fs::metadata(&path).unwrap().permissions().mode() & 0o777,
            0o600
        );
        let cfg = AuthConfig {
            token_file: Some(path.clone()),
            ..Default::default()
        };
        let loaded = ClientOptions::load(&cfg).unwrap().token.unwrap();
        let mut client = ClientAuth::new(Some(loaded));
        assert!(ServerAuth::new(Some(token))
            .call(client.call(Request::new(())).unwrap())
            .is_ok());

        let missing = AuthConfig {
            token_file: Some(dir.join("nope")),
            ..Default::default()
        };
        let e = format!("{:#}", Token::load(&missing).unwrap_err());
        assert!(e.contains("replay.auth.token_file"), "{e}");
        std::fs::write(&path, "short\n").unwrap();
        let e = format!("{:#}", Token::load(&cfg).unwrap_err());
        assert!(
            e.contains("replay.auth.token_file") && e.contains("16 characters"),
            "{e}"
        );
        let no_ca = AuthConfig {
            tls_ca: Some(dir.join("ca.pem")),
            ..cfg
        };
        std::fs::write(&path, format!("{SECRET}\n")).unwrap();
        let e = format!("{:#}", ClientOptions::load(&no_ca).unwrap_err());
        assert!(e.contains("replay.auth.tls_ca"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn tls_cert_and_key_go_together() {
        let both = AuthConfig {
            tls_cert: Some("c".into()),
            tls_key: Some("k".into()),
            ..Default::default()
        };
        assert!(both.validate("replay.auth").is_ok());
        let half = AuthConfig {
            tls_key: Some("k".into()),
            ..Default::default()
        };
        assert!(half
            .validate("replay.auth")
            .unwrap_err()
            .to_string()
            .contains("replay.auth.tls_cert"));
    }
}
