//! Roles: what each credential may call. Actors insert transitions and read weights; the
//! evaluator reads weights and reports evaluations; the learner samples, publishes weights,
//! updates the status and writes checkpoints; operators read stats and the status and write
//! checkpoints. The shared token of a local run holds every role.

use std::path::PathBuf;

use serde::{Deserialize, Serialize};

use proto::v1 as pb;

/// A role a credential holds.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    Actor,
    Evaluator,
    Learner,
    Operator,
}

impl Role {
    pub const ALL: [Role; 4] = [Role::Actor, Role::Evaluator, Role::Learner, Role::Operator];

    pub fn name(self) -> &'static str {
        match self {
            Role::Actor => "actor",
            Role::Evaluator => "evaluator",
            Role::Learner => "learner",
            Role::Operator => "operator",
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
    pub const ALL: Roles = Roles(0b1111);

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

use Role::*;

/// The roles that may call the gRPC method at `path` (`/package.Service/Method`): `None` for
/// a call any authenticated client may make (server reflection; an unknown method, which the
/// server answers UNIMPLEMENTED).
pub fn allowed(path: &str) -> Option<Roles> {
    let (service, method) = path.strip_prefix('/')?.split_once('/')?;
    let roles: &[Role] = match (service, method) {
        (pb::replay_server::SERVICE_NAME, "Insert") => &[Actor],
        (pb::replay_server::SERVICE_NAME, "Sample" | "SampleStream") => &[Learner],
        (pb::replay_server::SERVICE_NAME, "Info") => &[Learner, Operator],
        (pb::replay_server::SERVICE_NAME, "Checkpoint") => &[Learner, Operator],
        (pb::weights_server::SERVICE_NAME, "Publish") => &[Learner],
        (pb::weights_server::SERVICE_NAME, "Subscribe") => &[Actor, Evaluator],
        (pb::training_status_service_server::SERVICE_NAME, "Get") => &[Learner, Operator],
        (pb::training_status_service_server::SERVICE_NAME, "Update") => &[Learner],
        (pb::training_status_service_server::SERVICE_NAME, "ReportEvaluation") => {
            &[Evaluator, Learner]
        }
        _ => return None,
    };
    Some(Roles::of(roles))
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
}

impl RoleTokens {
    pub fn file(&self, role: Role) -> Option<&PathBuf> {
        match role {
            Actor => self.actor.as_ref(),
            Evaluator => self.evaluator.as_ref(),
            Learner => self.learner.as_ref(),
            Operator => self.operator.as_ref(),
        }
    }

    pub fn is_empty(&self) -> bool {
        Role::ALL.iter().all(|r| self.file(*r).is_none())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_method_of_the_api_has_its_roles() {
        let replay = pb::replay_server::SERVICE_NAME;
        let weights = pb::weights_server::SERVICE_NAME;
        let status = pb::training_status_service_server::SERVICE_NAME;
        let can = |path: String, role: Role| allowed(&path).unwrap().contains(role);
        assert!(can(format!("/{replay}/Insert"), Actor));
        assert!(!can(format!("/{replay}/Insert"), Learner));
        assert!(!can(format!("/{replay}/SampleStream"), Actor));
        assert!(!can(format!("/{weights}/Publish"), Actor));
        assert!(!can(format!("/{weights}/Publish"), Operator));
        assert!(can(format!("/{weights}/Subscribe"), Evaluator));
        assert!(!can(format!("/{status}/Update"), Evaluator));
        assert!(can(format!("/{status}/ReportEvaluation"), Evaluator));
        assert!(!can(format!("/{status}/ReportEvaluation"), Actor));
        assert!(can(format!("/{replay}/Checkpoint"), Operator));
        assert!(!can(format!("/{replay}/Info"), Actor));
        assert_eq!(
            allowed("/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"),
            None
        );
        assert_eq!(allowed("garbage"), None);
    }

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
}
