//! Access control for every gRPC endpoint: bearer tokens, read from files or environment
//! variables, each holding [`roles`] (the shared token of a local run holds all of them);
//! the service checks them in constant time and by method ([`server`]), clients attach theirs
//! ([`ClientAuth`]). Optional TLS (rustls) lives in [`tls`]. iceoryx2 needs neither: shared
//! memory never leaves the host, its files are its user's alone, and every message is sealed
//! with the run's secret ([`crate::shm::seal`]).

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::{Arc, RwLock};

use tonic::metadata::MetadataValue;
use tonic::{Request, Status};

use types::config::auth::{AuthConfig, Role};

pub mod roles;
pub mod rotation;
pub mod server;
pub mod tls;

pub use server::{Credential, ServerAuth};

/// Default environment variable holding the token.
pub const TOKEN_ENV: &str = "LUNAR_GRASP_TOKEN";
/// Environment variable naming a token file (read when no token file is configured).
pub const TOKEN_FILE_ENV: &str = "LUNAR_GRASP_TOKEN_FILE";
/// Environment variable naming the CA certificate clients trust (when `tls_ca` is unset).
pub const TLS_CA_ENV: &str = "LUNAR_GRASP_TLS_CA";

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

    /// The shared token: from `cfg.token_file`, else the file named by
    /// `$LUNAR_GRASP_TOKEN_FILE`, else `$LUNAR_GRASP_TOKEN`, else none.
    pub fn load(cfg: &AuthConfig) -> anyhow::Result<Option<Self>> {
        Lookup::shared(cfg).load()
    }

    /// `role`'s own token: from `[replay.auth.roles] <role>`, else the file named by
    /// `$LUNAR_GRASP_<ROLE>_TOKEN_FILE`, else `$LUNAR_GRASP_<ROLE>_TOKEN`, else none.
    pub fn load_role(cfg: &AuthConfig, role: Role) -> anyhow::Result<Option<Self>> {
        Lookup::role(cfg, role).load()
    }

    /// The file [`Token::load`] reads, if the shared token comes from one: the file a running
    /// service watches for a rotated token.
    pub fn source(cfg: &AuthConfig) -> Option<PathBuf> {
        Lookup::shared(cfg).file().map(|(path, _)| path)
    }

    /// The file [`Token::load_role`] reads, if `role`'s token comes from one.
    pub fn role_source(cfg: &AuthConfig, role: Role) -> Option<PathBuf> {
        Lookup::role(cfg, role).file().map(|(path, _)| path)
    }

    /// A token file (surrounding whitespace ignored); errors name `field`, where the path
    /// came from.
    pub fn read(path: &Path, field: &str) -> anyhow::Result<Self> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("{field} {}: {e}", path.display()))?;
        Self::new(&text).map_err(|e| e.context(format!("{field} {}", path.display())))
    }

    /// Whether `self` and `other` are the same secret (constant time).
    pub fn same(&self, other: &Token) -> bool {
        self.matches(other.0.as_bytes())
    }

    /// Whether `secret` is this token (constant time).
    pub fn matches(&self, secret: &[u8]) -> bool {
        same(self.0.as_bytes(), secret)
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
        write_private(path, &self.0, "token file")
    }

    fn header(&self) -> MetadataValue<tonic::metadata::Ascii> {
        format!("Bearer {}", self.0)
            .parse()
            .expect("token is printable ASCII")
    }
}

/// Replaces `path` by a file holding `secret` and a newline, created readable by its owner
/// only (mode 0600: never briefly readable by others); errors name `what`.
pub(crate) fn write_private(path: &Path, secret: &str, what: &str) -> anyhow::Result<()> {
    use std::os::unix::fs::OpenOptionsExt;
    let _ = std::fs::remove_file(path);
    let mut f = std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .mode(0o600)
        .open(path)
        .map_err(|e| anyhow::anyhow!("writing {what} {}: {e}", path.display()))?;
    writeln!(f, "{secret}")?;
    Ok(())
}

/// Constant-time comparison (no early exit on the first differing byte).
fn same(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

/// Where one credential comes from: a configured file, else an environment variable naming a
/// file, else one holding the token itself.
struct Lookup {
    configured: Option<PathBuf>,
    field: String,
    file_env: String,
    value_env: String,
}

impl Lookup {
    fn shared(cfg: &AuthConfig) -> Self {
        Self {
            configured: cfg.token_file.clone(),
            field: "replay.auth.token_file".into(),
            file_env: TOKEN_FILE_ENV.into(),
            value_env: TOKEN_ENV.into(),
        }
    }

    fn role(cfg: &AuthConfig, role: Role) -> Self {
        let (file_env, value_env) = role.env();
        Self {
            configured: cfg.roles.file(role).cloned(),
            field: format!("replay.auth.roles.{}", role.name()),
            file_env,
            value_env,
        }
    }

    /// The file and the name of where its path came from.
    fn file(&self) -> Option<(PathBuf, String)> {
        if let Some(p) = &self.configured {
            return Some((p.clone(), self.field.clone()));
        }
        std::env::var_os(&self.file_env)
            .filter(|p| !p.is_empty())
            .map(|p| (PathBuf::from(p), format!("${}", self.file_env)))
    }

    fn load(&self) -> anyhow::Result<Option<Token>> {
        if let Some((path, field)) = self.file() {
            return Token::read(&path, &field).map(Some);
        }
        match std::env::var(&self.value_env) {
            Ok(s) if !s.trim().is_empty() => Token::new(&s)
                .map(Some)
                .map_err(|e| e.context(format!("${}", self.value_env))),
            _ => Ok(None),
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
    /// From `[replay.auth]` and the environment: the token of `role` where it has one
    /// ([`Token::load_role`]), else the shared one ([`Token::load`]); the CA from `tls_ca`,
    /// else `$LUNAR_GRASP_TLS_CA`.
    pub fn load(cfg: &AuthConfig, role: Option<Role>) -> anyhow::Result<Self> {
        let own = match role {
            Some(role) => Token::load_role(cfg, role)?,
            None => None,
        };
        let token = match own {
            Some(t) => Some(t),
            None => Token::load(cfg)?,
        };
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
    ClientOptions::load(&AuthConfig::default(), None)
}

/// Refuses to serve without credentials on a non-loopback address.
pub fn check_bind(addr: &std::net::SocketAddr, credentials: &[Credential]) -> anyhow::Result<()> {
    if credentials.is_empty() && !addr.ip().is_loopback() {
        anyhow::bail!(
            "refusing to listen on {addr} without an auth token: set replay.auth.token_file \
             (--token-file, ${TOKEN_FILE_ENV}) or ${TOKEN_ENV}, or tokens per role \
             ([replay.auth.roles], $LUNAR_GRASP_<ROLE>_TOKEN_FILE), or listen on 127.0.0.1"
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor;
    use types::config::auth::RoleTokens;

    const SECRET: &str = "0123456789abcdef-secret";
    const INSERT: &str = "/lunar_grasp.v1.Replay/Insert";

    fn shared(token: Token) -> ServerAuth {
        let c = Credential {
            role: None,
            token,
            file: None,
        };
        ServerAuth::new(vec![c], Arc::default())
    }

    /// What the server sees of a client's request.
    fn accepted(server: &ServerAuth, req: Request<()>) -> bool {
        let h = req.metadata().get("authorization").map(|v| v.as_bytes());
        server.check(INSERT, h, None).is_ok()
    }

    #[test]
    fn client_attaches_what_server_expects() {
        let token = Token::new(SECRET).unwrap();
        let mut client = ClientAuth::new(Some(token.clone()));
        let req = client.call(Request::new(())).unwrap();
        assert!(accepted(&shared(token), req));
    }

    #[test]
    fn short_tokens_and_open_non_loopback_binds_are_rejected() {
        assert!(Token::new("short").is_err());
        let open: std::net::SocketAddr = "0.0.0.0:50051".parse().unwrap();
        let local: std::net::SocketAddr = "127.0.0.1:50051".parse().unwrap();
        assert!(check_bind(&open, &[]).is_err());
        assert!(check_bind(&local, &[]).is_ok());
        let c = Credential {
            role: None,
            token: Token::new(SECRET).unwrap(),
            file: None,
        };
        assert!(check_bind(&open, &[c]).is_ok());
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
        let loaded = ClientOptions::load(&cfg, None).unwrap().token.unwrap();
        let mut client = ClientAuth::new(Some(loaded));
        assert!(accepted(
            &shared(token),
            client.call(Request::new(())).unwrap()
        ));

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
        let e = format!("{:#}", ClientOptions::load(&no_ca, None).unwrap_err());
        assert!(e.contains("replay.auth.tls_ca"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn a_role_client_prefers_its_own_token_and_twins_fail_at_start() {
        let dir = std::env::temp_dir().join(format!("lg_auth_roles_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let (shared_file, actor_file) = (dir.join("shared"), dir.join("actor"));
        std::fs::write(&shared_file, "0123456789abcdef-shared\n").unwrap();
        std::fs::write(&actor_file, "0123456789abcdef-actor\n").unwrap();
        let mut cfg = AuthConfig {
            token_file: Some(shared_file),
            roles: RoleTokens {
                actor: Some(actor_file.clone()),
                ..Default::default()
            },
            ..Default::default()
        };
        let token = |role| ClientOptions::load(&cfg, role).unwrap().token.unwrap();
        assert!(token(Some(Role::Actor)).same(&Token::new("0123456789abcdef-actor").unwrap()));
        assert!(token(Some(Role::Learner)).same(&Token::new("0123456789abcdef-shared").unwrap()));
        let names: Vec<_> = Credential::load_all(&cfg)
            .unwrap()
            .iter()
            .map(|c| c.name())
            .collect();
        assert!(
            names.contains(&"shared") && names.contains(&"actor"),
            "{names:?}"
        );
        cfg.roles.learner = Some(actor_file);
        let e = format!("{:#}", Credential::load_all(&cfg).unwrap_err());
        assert!(
            e.contains("replay.auth.roles.learner") && e.contains("actor"),
            "{e}"
        );
        cfg.roles.learner = Some(dir.join("missing"));
        let e = format!("{:#}", Credential::load_all(&cfg).unwrap_err());
        assert!(e.contains("replay.auth.roles.learner"), "{e}");
        let _ = std::fs::remove_dir_all(&dir);
    }
}
