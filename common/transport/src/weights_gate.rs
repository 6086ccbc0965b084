//! What weights must be to reach the actors, on either transport: the replay service's
//! `Publish` (gRPC) and an actor's shared-memory subscriber apply the same gate. Only a policy
//! export with only finite values, the tensors of the run's policy (fixed by the first one
//! accepted) and a newer version at most `max_gap` above the last is let through, so neither a
//! broken export nor a wild version (`u64::MAX` would freeze every later one) gets past it.

use types::policy_export::PolicyLayout;

/// Why weights were not let through.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    pub why: String,
    /// The version jumped more than `max_gap` (counted apart: `weights_version_gap`).
    pub version_gap: bool,
}

/// The last version let through and the run's policy layout.
#[derive(Debug)]
pub struct WeightsGate {
    last: u64,
    layout: Option<PolicyLayout>,
    max_gap: u64,
}

impl WeightsGate {
    /// `max_gap`: `replay.max_version_gap`.
    pub fn new(max_gap: u64) -> Self {
        Self {
            last: 0,
            layout: None,
            max_gap,
        }
    }

    /// The last version let through (0 before any).
    pub fn last(&self) -> u64 {
        self.last
    }

    /// Lets `version` with export `safetensors` through, or says why not.
    pub fn admit(&mut self, version: u64, safetensors: &[u8]) -> Result<(), Refusal> {
        let refuse = |why: String| Refusal {
            why,
            version_gap: false,
        };
        let current = self.last;
        if version <= current {
            return Err(refuse(format!(
                "weights version {version} is not newer than the last published, {current}"
            )));
        }
        if version - current > self.max_gap {
            return Err(Refusal {
                why: format!(
                    "weights version {version} is more than replay.max_version_gap = {} above \
                     the last published, {current}",
                    self.max_gap
                ),
                version_gap: true,
            });
        }
        let layout = PolicyLayout::of_export(safetensors)
            .map_err(|e| refuse(format!("weights version {version}: {e}")))?;
        if let Some(e) = self.layout.as_ref().and_then(|run| run.mismatch(&layout)) {
            return Err(refuse(format!("weights version {version}: {e}")));
        }
        self.layout.get_or_insert(layout);
        self.last = version;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wild_versions_broken_exports_and_other_layouts_are_refused() {
        let export = types::synthetic::policy_export(8, 1);
        let mut gate = WeightsGate::new(1_000);
        assert_eq!(gate.admit(1, &export), Ok(()));
        for wild in [u64::MAX, 1_002] {
            let e = gate.admit(wild, &export).unwrap_err();
            assert!(
                e.version_gap && e.why.contains("max_version_gap = 1000"),
                "{e:?}"
            );
        }
        assert!(
            !gate.admit(1, &export).unwrap_err().version_gap,
            "not newer"
        );
        assert!(gate
            .admit(2, b"garbage")
            .unwrap_err()
            .why
            .contains("safetensors"));
        let other = types::synthetic::policy_export(12, 1);
        assert!(gate.admit(2, &other).unwrap_err().why.contains("tensor"));
        assert_eq!(gate.admit(1_001, &export), Ok(()));
        assert_eq!(gate.last(), 1_001);
    }
}
