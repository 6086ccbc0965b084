//! Roles: what each credential may call. Actors insert transitions and read weights; the
//! evaluator reads weights and reports evaluations; the learner samples, publishes weights,
//! updates the status and writes checkpoints; operators read stats and the status and write
//! checkpoints; robots ask a served policy for actions. The shared token of a local run holds
//! every role. A method missing from
//! [`TABLE`] is denied to every credential (the standard health service never gets here: it
//! answers everyone).

use proto::v1 as pb;
use tonic_reflection::pb::{v1 as reflection_v1, v1alpha as reflection_v1alpha};
use types::config::auth::{Role, Roles};

use Role::*;

const REPLAY: &str = pb::replay_server::SERVICE_NAME;
const WEIGHTS: &str = pb::weights_server::SERVICE_NAME;
const STATUS: &str = pb::training_status_service_server::SERVICE_NAME;
const POLICY: &str = pb::policy_server::SERVICE_NAME;
const ALL: &[Role] = &Role::ALL;

/// Every method served behind the access control, `(service, method, roles)`: server
/// reflection (both versions grpcurl and grpcio-reflection speak) is open to any credential.
pub const TABLE: &[(&str, &str, &[Role])] = &[
    (REPLAY, "Insert", &[Actor]),
    (REPLAY, "Sample", &[Learner]),
    (REPLAY, "SampleStream", &[Learner]),
    (REPLAY, "Info", &[Learner, Operator]),
    (REPLAY, "Checkpoint", &[Learner, Operator]),
    (WEIGHTS, "Publish", &[Learner]),
    (WEIGHTS, "Subscribe", &[Actor, Evaluator]),
    (STATUS, "Get", &[Learner, Operator]),
    (STATUS, "Update", &[Learner]),
    (STATUS, "ReportEvaluation", &[Evaluator, Learner]),
    // `actor serve-policy`.
    (POLICY, "Act", &[Robot]),
    (POLICY, "Reset", &[Robot]),
    (POLICY, "Describe", &[Robot, Operator]),
    (
        reflection_v1::server_reflection_server::SERVICE_NAME,
        "ServerReflectionInfo",
        ALL,
    ),
    (
        reflection_v1alpha::server_reflection_server::SERVICE_NAME,
        "ServerReflectionInfo",
        ALL,
    ),
];

/// The roles that may call the gRPC method at `path` (`/package.Service/Method`); `None`
/// for a method not in [`TABLE`] (denied to everyone).
pub fn allowed(path: &str) -> Option<Roles> {
    let (service, method) = path.strip_prefix('/')?.split_once('/')?;
    TABLE
        .iter()
        .find(|(s, m, _)| *s == service && *m == method)
        .map(|(_, _, roles)| Roles::of(roles))
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost::Message;

    #[test]
    fn every_method_of_the_api_has_its_roles() {
        let can = |path: String, role: Role| allowed(&path).unwrap().contains(role);
        assert!(can(format!("/{REPLAY}/Insert"), Actor));
        assert!(!can(format!("/{REPLAY}/Insert"), Learner));
        assert!(!can(format!("/{REPLAY}/SampleStream"), Actor));
        assert!(!can(format!("/{WEIGHTS}/Publish"), Actor));
        assert!(!can(format!("/{WEIGHTS}/Publish"), Operator));
        assert!(can(format!("/{WEIGHTS}/Subscribe"), Evaluator));
        assert!(!can(format!("/{STATUS}/Update"), Evaluator));
        assert!(can(format!("/{STATUS}/ReportEvaluation"), Evaluator));
        assert!(!can(format!("/{STATUS}/ReportEvaluation"), Actor));
        assert!(can(format!("/{REPLAY}/Checkpoint"), Operator));
        assert!(!can(format!("/{REPLAY}/Info"), Actor));
        assert!(can(format!("/{POLICY}/Act"), Robot));
        assert!(!can(format!("/{POLICY}/Act"), Actor));
        assert!(!can(format!("/{POLICY}/Act"), Operator));
        assert!(can(format!("/{POLICY}/Describe"), Operator));
        assert!(!can(format!("/{REPLAY}/Insert"), Robot));
        for v in ["v1", "v1alpha"] {
            let path = format!("/grpc.reflection.{v}.ServerReflection/ServerReflectionInfo");
            assert_eq!(allowed(&path), Some(Roles::ALL), "{path}");
        }
        assert_eq!(allowed(&format!("/{REPLAY}/NoSuchMethod")), None);
        assert_eq!(allowed("garbage"), None);
    }

    /// `/package.Service/Method` of every method of every service the server registers (its
    /// own proto/, health, both reflection versions), from their file descriptor sets.
    fn served_methods() -> Vec<String> {
        let sets = [
            proto::FILE_DESCRIPTOR_SET,
            tonic_health::pb::FILE_DESCRIPTOR_SET,
            reflection_v1::FILE_DESCRIPTOR_SET,
            reflection_v1alpha::FILE_DESCRIPTOR_SET,
        ];
        let mut paths = Vec::new();
        for set in sets {
            for file in prost_types::FileDescriptorSet::decode(set).unwrap().file {
                for service in &file.service {
                    for method in &service.method {
                        paths.push(format!(
                            "/{}.{}/{}",
                            file.package(),
                            service.name(),
                            method.name()
                        ));
                    }
                }
            }
        }
        paths
    }

    /// A new RPC can become neither open nor closed unnoticed: every method served is in the
    /// table (but health's, which the access control lets through), and every entry is a
    /// method served (a renamed one would be denied).
    #[test]
    fn the_role_table_is_exactly_the_served_methods() {
        let served = served_methods();
        assert!(served.len() >= TABLE.len() + 2, "{served:?}");
        for path in &served {
            let open = path.starts_with(crate::auth::server::HEALTH_PREFIX);
            assert_eq!(
                allowed(path).is_some(),
                !open,
                "{path}: add it to roles::TABLE"
            );
        }
        for (service, method, _) in TABLE {
            let path = format!("/{service}/{method}");
            assert!(served.contains(&path), "{path} is not a served method");
        }
    }
}
