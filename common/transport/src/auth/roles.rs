//! Roles: what each credential may call. Actors insert transitions and read weights; the
//! evaluator reads weights and reports evaluations; the learner samples, publishes weights,
//! updates the status and writes checkpoints; operators read stats and the status and write
//! checkpoints. The shared token of a local run holds every role.

use proto::v1 as pb;
use types::config::auth::{Role, Roles};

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
}
