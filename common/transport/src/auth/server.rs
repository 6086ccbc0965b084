//! The service's side of access control, a tower layer in front of every gRPC service but the
//! standard health service (probes ask without a token): the request's bearer token names its
//! credential, and the credential's role must be one that may call the method
//! ([`roles::allowed`](super::roles::allowed)). A missing, wrong or revoked token answers
//! UNAUTHENTICATED, a call outside the role (or to a method no role may call) PERMISSION_DENIED;
//! each is counted and logged with the peer, and nothing else changes for anyone.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, RwLock};
use std::task::{Context, Poll};
use std::time::{Duration, Instant};

use tonic::codegen::{http, BoxFuture, Service};
use tonic::Status;

use super::{roles, Token};
use types::config::auth::{AuthConfig, Role, Roles};

/// One accepted token: the shared one (every role) or a role's own.
#[derive(Clone, Debug)]
pub struct Credential {
    /// `None`: the shared token, holding every role.
    pub role: Option<Role>,
    pub token: Token,
    /// Where it was read from (watched for rotation), if a file.
    pub file: Option<PathBuf>,
}

impl Credential {
    /// `actor`, …, or `shared`.
    pub fn name(&self) -> &'static str {
        self.role.map_or("shared", Role::name)
    }

    fn roles(&self) -> Roles {
        self.role.map_or(Roles::ALL, |r| Roles::of(&[r]))
    }

    /// The shared token and each role's (see [`Token::load`], [`Token::load_role`]); fails
    /// naming the field of a missing or malformed one, or two credentials with the same token
    /// (a role's token must be its own).
    pub fn load_all(cfg: &AuthConfig) -> anyhow::Result<Vec<Credential>> {
        let mut all = Vec::new();
        if let Some(token) = Token::load(cfg)? {
            let file = Token::source(cfg);
            all.push(Credential {
                role: None,
                token,
                file,
            });
        }
        for role in Role::ALL {
            if let Some(token) = Token::load_role(cfg, role)? {
                let file = Token::role_source(cfg, role);
                if let Some(twin) = all.iter().find(|c| c.token.same(&token)) {
                    anyhow::bail!(
                        "replay.auth.roles.{}: the same token as the {} credential; each role \
                         needs its own",
                        role.name(),
                        twin.name()
                    );
                }
                all.push(Credential {
                    role: Some(role),
                    token,
                    file,
                });
            }
        }
        Ok(all)
    }
}

/// The credential a request was accepted under ([`Credential::name`], or `anyone` where the
/// service checks no token), in the request's extensions for the services behind the layer
/// (the insert streams are limited per credential).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Caller(pub &'static str);

impl Caller {
    pub const ANYONE: Caller = Caller("anyone");

    pub fn of<T>(req: &tonic::Request<T>) -> Caller {
        req.extensions()
            .get::<Caller>()
            .copied()
            .unwrap_or(Caller::ANYONE)
    }
}

/// Requests refused since start.
#[derive(Debug, Default)]
pub struct Refusals {
    /// A missing or wrong token.
    pub unauthenticated: AtomicU64,
    /// A method outside the credential's role, by [`Role::index`].
    denied: [AtomicU64; Role::ALL.len()],
    /// A method in no role's table, whatever the credential.
    pub unlisted: AtomicU64,
}

impl Refusals {
    pub fn denied(&self, role: Role) -> u64 {
        self.denied[role.index()].load(Ordering::Relaxed)
    }
}

/// An accepted credential: its current token and, during a rotation's overlap, the one before
/// it until its deadline; a revoked one accepts nothing.
struct Slot {
    credential: Credential,
    previous: Option<(Token, Instant)>,
    revoked: bool,
}

impl Slot {
    fn accepts(&self, secret: &[u8]) -> bool {
        !self.revoked && self.credential.token.matches(secret)
            || self
                .previous
                .as_ref()
                .is_some_and(|(t, until)| Instant::now() < *until && t.matches(secret))
    }
}

/// The checks of the service; a tower [`Layer`](tower_layer::Layer) (`Server::layer`).
#[derive(Clone)]
pub struct ServerAuth {
    slots: Arc<RwLock<Vec<Slot>>>,
    refusals: Arc<Refusals>,
}

impl ServerAuth {
    /// Accepts `credentials` (none: every request passes), counting refusals in `refusals`.
    pub fn new(credentials: Vec<Credential>, refusals: Arc<Refusals>) -> Self {
        let slots = credentials
            .into_iter()
            .map(|credential| Slot {
                credential,
                previous: None,
                revoked: false,
            })
            .collect();
        Self {
            slots: Arc::new(RwLock::new(slots)),
            refusals,
        }
    }

    /// Whether requests are checked at all.
    pub fn enabled(&self) -> bool {
        !self.read().is_empty()
    }

    pub fn refusals(&self) -> &Refusals {
        &self.refusals
    }

    /// Makes `token` the one of the credential `name` ([`Credential::name`]), its current one
    /// still accepted for `overlap` (a revoked one is not): `Ok(false)` when nothing changes
    /// (the same token, or no such credential), an error when another credential has that token.
    pub fn rotate(&self, name: &str, token: Token, overlap: Duration) -> Result<bool, String> {
        let mut slots = self.slots.write().unwrap_or_else(|p| p.into_inner());
        if let Some(twin) = slots
            .iter()
            .find(|s| s.credential.name() != name && !s.revoked && s.credential.token.same(&token))
        {
            return Err(format!(
                "the same token as the {} credential; each role needs its own",
                twin.credential.name()
            ));
        }
        let Some(slot) = slots.iter_mut().find(|s| s.credential.name() == name) else {
            return Ok(false);
        };
        if std::mem::take(&mut slot.revoked) {
            slot.credential.token = token;
            return Ok(true);
        }
        if slot.credential.token.same(&token) {
            return Ok(false);
        }
        let old = std::mem::replace(&mut slot.credential.token, token);
        slot.previous = Some((old, Instant::now() + overlap));
        Ok(true)
    }

    /// Refuses the credential `name`'s token, and the previous one of an overlap, from now
    /// until [`rotate`](Self::rotate) gives it a new one: `false` when it already was revoked
    /// (or there is no such credential).
    pub fn revoke(&self, name: &str) -> bool {
        let mut slots = self.slots.write().unwrap_or_else(|p| p.into_inner());
        match slots.iter_mut().find(|s| s.credential.name() == name) {
            Some(slot) if !slot.revoked => {
                (slot.revoked, slot.previous) = (true, None);
                true
            }
            _ => false,
        }
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, Vec<Slot>> {
        self.slots.read().unwrap_or_else(|p| p.into_inner())
    }

    /// Whether the request to `path` with `authorization` (the header's bytes) may go on, and
    /// under which credential.
    pub fn check(
        &self,
        path: &str,
        authorization: Option<&[u8]>,
        peer: Option<SocketAddr>,
    ) -> Result<Caller, Status> {
        let slots = self.read();
        if slots.is_empty() {
            return Ok(Caller::ANYONE);
        }
        let credential = authorization
            .and_then(|h| h.strip_prefix(b"Bearer "))
            .and_then(|secret| slots.iter().find(|s| s.accepts(secret)))
            .map(|s| (s.credential.role, s.credential.roles()));
        let caller = Caller(credential.map_or("", |(role, _)| role.map_or("shared", Role::name)));
        drop(slots);
        let peer = || peer.map_or_else(|| "unknown".into(), |a| a.to_string());
        let Some((role, held)) = credential else {
            let peer = peer();
            let n = self
                .refusals
                .unauthenticated
                .fetch_add(1, Ordering::Relaxed)
                + 1;
            tracing::warn!(%peer, method = path, refused_total = n, "refused request: missing, wrong or revoked bearer token");
            return Err(Status::unauthenticated(
                "missing, wrong or revoked bearer token",
            ));
        };
        let Some(allowed) = roles::allowed(path) else {
            let n = self.refusals.unlisted.fetch_add(1, Ordering::Relaxed) + 1;
            let why = format!("{path} is not a method any role may call");
            let peer = peer();
            tracing::warn!(%peer, method = path, denied_total = n, "permission denied: {why}");
            return Err(Status::permission_denied(why));
        };
        match role {
            Some(role) if !held.intersects(allowed) => {
                let n = self.refusals.denied[role.index()].fetch_add(1, Ordering::Relaxed) + 1;
                let why = format!(
                    "the {} credential may not call {path} (allowed: {})",
                    role.name(),
                    allowed.names()
                );
                let peer = peer();
                tracing::warn!(%peer, role = role.name(), method = path, denied_total = n, "permission denied: {why}");
                Err(Status::permission_denied(why))
            }
            _ => Ok(caller),
        }
    }
}

/// The standard health service answers everyone.
pub(crate) const HEALTH_PREFIX: &str = "/grpc.health.v1.Health/";

impl<S> tower_layer::Layer<S> for ServerAuth {
    type Service = Checked<S>;

    fn layer(&self, inner: S) -> Checked<S> {
        Checked {
            inner,
            auth: self.clone(),
        }
    }
}

/// A service behind [`ServerAuth`].
#[derive(Clone)]
pub struct Checked<S> {
    inner: S,
    auth: ServerAuth,
}

fn peer_of<B>(req: &http::Request<B>) -> Option<SocketAddr> {
    use tonic::transport::server::{TcpConnectInfo, TlsConnectInfo};
    let ext = req.extensions();
    ext.get::<TcpConnectInfo>()
        .and_then(|i| i.remote_addr())
        .or_else(|| {
            ext.get::<TlsConnectInfo<TcpConnectInfo>>()
                .and_then(|i| i.get_ref().remote_addr())
        })
}

impl<S, B> Service<http::Request<B>> for Checked<S>
where
    S: Service<http::Request<B>, Response = http::Response<tonic::body::Body>>,
    S::Future: Send + 'static,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = BoxFuture<Self::Response, S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), S::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut req: http::Request<B>) -> Self::Future {
        let path = req.uri().path();
        if !path.starts_with(HEALTH_PREFIX) {
            let authorization = req.headers().get("authorization").map(|v| v.as_bytes());
            match self.auth.check(path, authorization, peer_of(&req)) {
                Ok(caller) => {
                    req.extensions_mut().insert(caller);
                }
                Err(status) => return Box::pin(async move { Ok(status.into_http()) }),
            }
        }
        Box::pin(self.inner.call(req))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proto::v1 as pb;

    const SHARED: &str = "0123456789abcdef-shared";
    const ACTOR: &str = "0123456789abcdef-actor";

    fn header(t: &str) -> Vec<u8> {
        format!("Bearer {t}").into_bytes()
    }

    fn auth() -> ServerAuth {
        let credential = |role, t: &str| Credential {
            role,
            token: Token::new(t).unwrap(),
            file: None,
        };
        ServerAuth::new(
            vec![
                credential(None, SHARED),
                credential(Some(Role::Actor), ACTOR),
            ],
            Arc::default(),
        )
    }

    #[test]
    fn an_accepted_request_names_its_credential() {
        let path = format!("/{}/Insert", "lunar_grasp.v1.Replay");
        let caller = |t: &str| auth().check(&path, Some(&header(t)), None).unwrap();
        assert_eq!(caller(ACTOR), Caller("actor"));
        assert_eq!(caller(SHARED), Caller("shared"));
        let open = ServerAuth::new(vec![], Arc::default());
        assert_eq!(open.check(&path, None, None).unwrap(), Caller::ANYONE);
    }

    #[test]
    fn a_wrong_or_missing_token_is_unauthenticated_and_counted() {
        let auth = auth();
        let path = format!("/{}/Insert", pb::replay_server::SERVICE_NAME);
        assert!(auth.check(&path, Some(&header(SHARED)), None).is_ok());
        let e = auth
            .check(&path, Some(&header("0123456789abcdef-wrong!")), None)
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        assert!(auth.check(&path, None, None).is_err());
        assert_eq!(auth.refusals().unauthenticated.load(Ordering::Relaxed), 2);
    }

    #[test]
    fn a_role_calls_its_methods_only_and_refusals_count_by_role() {
        let auth = auth();
        let insert = format!("/{}/Insert", pb::replay_server::SERVICE_NAME);
        let publish = format!("/{}/Publish", pb::weights_server::SERVICE_NAME);
        assert!(auth.check(&insert, Some(&header(ACTOR)), None).is_ok());
        let e = auth
            .check(&publish, Some(&header(ACTOR)), None)
            .unwrap_err();
        assert_eq!(e.code(), tonic::Code::PermissionDenied);
        assert!(
            e.message().contains("actor") && e.message().contains("learner"),
            "{}",
            e.message()
        );
        assert!(auth.check(&publish, Some(&header(SHARED)), None).is_ok());
        assert_eq!(auth.refusals().denied(Role::Actor), 1);
        assert_eq!(auth.refusals().denied(Role::Learner), 0);
    }

    #[test]
    fn rotation_keeps_the_old_token_for_the_overlap_and_refuses_a_twin() {
        let auth = auth();
        let path = format!("/{}/Insert", pb::replay_server::SERVICE_NAME);
        let next = Token::new("0123456789abcdef-actor-2").unwrap();
        assert_eq!(
            auth.rotate("actor", next.clone(), Duration::from_secs(60)),
            Ok(true)
        );
        assert_eq!(auth.rotate("actor", next, Duration::ZERO), Ok(false));
        assert!(auth.check(&path, Some(&header(ACTOR)), None).is_ok());
        assert!(auth
            .check(&path, Some(&header("0123456789abcdef-actor-2")), None)
            .is_ok());
        let twin = Token::new(SHARED).unwrap();
        assert!(auth
            .rotate("actor", twin, Duration::ZERO)
            .unwrap_err()
            .contains("shared"));
    }

    #[test]
    fn a_revoked_token_is_refused_until_a_new_one_comes() {
        let auth = auth();
        let path = format!("/{}/Insert", pb::replay_server::SERVICE_NAME);
        let next = "0123456789abcdef-actor-2";
        let overlap = Duration::from_secs(60);
        assert_eq!(
            auth.rotate("actor", Token::new(next).unwrap(), overlap),
            Ok(true)
        );
        assert!(auth.revoke("actor"));
        assert!(!auth.revoke("actor"), "already revoked");
        for t in [ACTOR, next] {
            let e = auth.check(&path, Some(&header(t)), None).unwrap_err();
            assert_eq!(e.code(), tonic::Code::Unauthenticated, "{t}");
        }
        assert!(auth.enabled(), "a revoked credential opens nothing");
        assert!(auth.check(&path, Some(&header(SHARED)), None).is_ok());
        // A revoked token is nobody's twin; the new one is taken without an overlap.
        let third = "0123456789abcdef-actor-3";
        assert_eq!(
            auth.rotate("actor", Token::new(third).unwrap(), overlap),
            Ok(true)
        );
        assert!(auth.check(&path, Some(&header(third)), None).is_ok());
        assert!(auth.check(&path, Some(&header(next)), None).is_err());
        assert!(auth.revoke("shared"));
        assert!(auth.check(&path, Some(&header(SHARED)), None).is_err());
    }

    #[test]
    fn a_method_in_no_roles_table_is_denied_to_every_credential() {
        let auth = auth();
        let path = format!("/{}/Drop", pb::replay_server::SERVICE_NAME);
        for t in [SHARED, ACTOR] {
            let e = auth.check(&path, Some(&header(t)), None).unwrap_err();
            assert_eq!(e.code(), tonic::Code::PermissionDenied, "{t}");
            assert!(e.message().contains(&path), "{}", e.message());
        }
        assert_eq!(auth.refusals().unlisted.load(Ordering::Relaxed), 2);
        let e = auth.check(&path, None, None).unwrap_err();
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
    }

    #[test]
    fn without_credentials_everything_passes() {
        let auth = ServerAuth::new(Vec::new(), Arc::default());
        assert!(!auth.enabled());
        assert!(auth.check("/x/y", None, None).is_ok());
    }
}
