//! `[replay.auth]`: where each credential's token comes from, the roles a credential holds,
//! and TLS. Loading the tokens and checking them is the transport's (`transport::auth`).

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use super::{check_range, join, ConfigError, Validate};

/// `[replay.auth]`: where the tokens come from, and TLS. The shared token (every role): the
/// token file, else `$LUNAR_GRASP_TOKEN_FILE`, else `$LUNAR_GRASP_TOKEN`; a token per role:
/// [`RoleTokens`]. With none at all, authentication is off (only allowed on loopback: see
/// [`check_bind`]). TLS is on when the server has `tls_cert` and `tls_key`; clients verify
/// it with `tls_ca` and an `https://` endpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuthConfig {
    /// The shared token: every role (a local run, or a deployment without roles).
    pub token_file: Option<PathBuf>,
    /// A token per role (`[replay.auth.roles]`).
    pub roles: RoleTokens,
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
            roles: RoleTokens::default(),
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
        check_range(
            prefix,
            "rotation_overlap_s",
            self.rotation_overlap_s,
            0,
            86_400,
        )
    }
}

/// A role a credential holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    Actor,
    Evaluator,
    Learner,
    Operator,
    /// A robot controller asking a served policy for actions (`actor serve-policy`).
    Robot,
}

impl Role {
    pub const ALL: [Role; 5] = [
        Role::Actor,
        Role::Evaluator,
        Role::Learner,
        Role::Operator,
        Role::Robot,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Role::Actor => "actor",
            Role::Evaluator => "evaluator",
            Role::Learner => "learner",
            Role::Operator => "operator",
            Role::Robot => "robot",
        }
    }

    /// Index in [`Role::ALL`].
    pub fn index(self) -> usize {
        self as usize
    }

    /// The environment variables holding this role's token: a file, else the token itself
    /// (`LUNAR_GRASP_ACTOR_TOKEN_FILE`, `LUNAR_GRASP_ACTOR_TOKEN`, …).
    pub fn env(self) -> (String, String) {
        let upper = self.name().to_ascii_uppercase();
        (
            format!("LUNAR_GRASP_{upper}_TOKEN_FILE"),
            format!("LUNAR_GRASP_{upper}_TOKEN"),
        )
    }
}

/// A set of roles.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Roles(u8);

impl Roles {
    pub const ALL: Roles = Roles(0b11111);

    pub const fn of(roles: &[Role]) -> Roles {
        let mut bits = 0;
        let mut i = 0;
        while i < roles.len() {
            bits |= 1 << roles[i] as u8;
            i += 1;
        }
        Roles(bits)
    }

    pub fn contains(self, role: Role) -> bool {
        self.0 & (1 << role as u8) != 0
    }

    pub fn intersects(self, other: Roles) -> bool {
        self.0 & other.0 != 0
    }

    /// `actor, learner`; `every role` for [`Roles::ALL`].
    pub fn names(self) -> String {
        if self == Roles::ALL {
            return "every role".into();
        }
        let names: Vec<_> = Role::ALL
            .iter()
            .filter(|r| self.contains(**r))
            .map(|r| r.name())
            .collect();
        names.join(", ")
    }
}

/// `[replay.auth.roles]`: a token file per role. The service accepts each for its role only;
/// a client of a role reads its own (before the shared token). Unset, a role's token comes
/// from `$LUNAR_GRASP_<ROLE>_TOKEN_FILE`, else `$LUNAR_GRASP_<ROLE>_TOKEN`, else there is none.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RoleTokens {
    pub actor: Option<PathBuf>,
    pub evaluator: Option<PathBuf>,
    pub learner: Option<PathBuf>,
    pub operator: Option<PathBuf>,
    pub robot: Option<PathBuf>,
}

impl RoleTokens {
    pub fn file(&self, role: Role) -> Option<&PathBuf> {
        match role {
            Role::Actor => self.actor.as_ref(),
            Role::Evaluator => self.evaluator.as_ref(),
            Role::Learner => self.learner.as_ref(),
            Role::Operator => self.operator.as_ref(),
            Role::Robot => self.robot.as_ref(),
        }
    }

    pub fn is_empty(&self) -> bool {
        Role::ALL.iter().all(|r| self.file(*r).is_none())
    }
}

#[cfg(test)]
mod tests {
    use super::Role::*;
    use super::*;

    #[test]
    fn role_sets_name_their_members() {
        assert_eq!(Roles::of(&[Learner, Operator]).names(), "learner, operator");
        assert_eq!(Roles::of(&Role::ALL), Roles::ALL);
        assert_eq!(Roles::ALL.names(), "every role");
        assert!(!Roles::of(&[Actor]).intersects(Roles::of(&[Learner])));
        assert_eq!(
            Role::Operator.env().0,
            "LUNAR_GRASP_OPERATOR_TOKEN_FILE".to_string()
        );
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
