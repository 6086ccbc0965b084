//! What a policy export (the safetensors file the learner publishes and actors load) must look
//! like, checked without libtorch: the replay service refuses a `Publish` that is not one, or
//! whose tensors are not those of the run's policy, before any actor sees it.

use safetensors::{Dtype, SafeTensors};

/// The metadata key of the policy's description (kind, extractor, sizes) in an export.
pub const META_KEY: &str = "policy";

/// The names, dtypes and shapes of an export's tensors, sorted by name.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PolicyLayout(Vec<(String, Dtype, Vec<usize>)>);

impl PolicyLayout {
    /// Parses `bytes` as a policy export: a safetensors file with the policy metadata, at least
    /// one tensor, and only finite floating-point values. The error names what is wrong.
    pub fn of_export(bytes: &[u8]) -> Result<Self, String> {
        let st =
            SafeTensors::deserialize(bytes).map_err(|e| format!("not a safetensors file: {e}"))?;
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| format!("not a safetensors file: {e}"))?;
        let meta = header.metadata().as_ref().and_then(|m| m.get(META_KEY));
        match meta.map(|m| serde_json::from_str::<serde_json::Value>(m)) {
            Some(Ok(serde_json::Value::Object(_))) => {}
            Some(_) => return Err(format!("metadata `{META_KEY}` is not a JSON object")),
            None => return Err(format!("no `{META_KEY}` metadata: not a policy export")),
        }
        let mut tensors = Vec::new();
        for (name, view) in st.tensors() {
            let finite = match view.dtype() {
                Dtype::F32 => view
                    .data()
                    .chunks_exact(4)
                    .all(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]).is_finite()),
                Dtype::F64 => view
                    .data()
                    .chunks_exact(8)
                    .all(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")).is_finite()),
                _ => true,
            };
            if !finite {
                return Err(format!("tensor `{name}` holds a NaN or infinite value"));
            }
            tensors.push((name, view.dtype(), view.shape().to_vec()));
        }
        if tensors.is_empty() {
            return Err("no tensors".into());
        }
        tensors.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(Self(tensors))
    }

    /// How `other` differs from this layout (the first difference), if it does.
    pub fn mismatch(&self, other: &Self) -> Option<String> {
        let name = |t: &(String, Dtype, Vec<usize>)| t.0.clone();
        let (mine, theirs): (Vec<_>, Vec<_>) = (
            self.0.iter().map(name).collect(),
            other.0.iter().map(name).collect(),
        );
        if let Some(n) = mine.iter().find(|n| !theirs.contains(n)) {
            return Some(format!("tensor `{n}` is missing"));
        }
        if let Some(n) = theirs.iter().find(|n| !mine.contains(n)) {
            return Some(format!("tensor `{n}` is not one of the run's policy"));
        }
        self.0
            .iter()
            .zip(&other.0)
            .find(|(a, b)| a != b)
            .map(|(a, b)| {
                format!(
                    "tensor `{}` is {:?} {:?}, the run's policy has {:?} {:?}",
                    a.0, b.1, b.2, a.1, a.2
                )
            })
    }
}

/// Versioned policy weights as the learner publishes them.
#[derive(Clone, Debug, PartialEq)]
pub struct PolicyWeights {
    /// Monotonic version (the learner's publish counter); actors report it per transition.
    pub version: u64,
    /// The learner's count of environment steps consumed, which drives curriculum schedules.
    pub num_timesteps: u64,
    /// The policy export: a safetensors file (actor network + feature extractor).
    pub safetensors: Vec<u8>,
    /// The run's curriculum state, kept by the replay service (none: actors keep their own).
    pub curriculum: Option<crate::curriculum::SuccessRate>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    fn export(tensors: &[(&str, Vec<f32>, Vec<usize>)], meta: Option<&str>) -> Vec<u8> {
        let bytes: Vec<(String, Vec<u8>, Vec<usize>)> = tensors
            .iter()
            .map(|(n, v, s)| {
                let b = v.iter().flat_map(|x| x.to_le_bytes()).collect();
                (n.to_string(), b, s.clone())
            })
            .collect();
        let views: Vec<(String, safetensors::tensor::TensorView)> = bytes
            .iter()
            .map(|(n, b, s)| {
                let view = safetensors::tensor::TensorView::new(Dtype::F32, s.clone(), b).unwrap();
                (n.clone(), view)
            })
            .collect();
        let metadata = meta.map(|m| HashMap::from([(META_KEY.to_string(), m.to_string())]));
        safetensors::serialize(views, metadata).unwrap()
    }

    #[test]
    fn a_policy_export_is_parsed_and_anything_else_refused_with_the_reason() {
        let meta = Some(r#"{"kind":"test"}"#);
        let good = export(
            &[("w", vec![1.0, 2.0], vec![2]), ("b", vec![0.5], vec![1])],
            meta,
        );
        let layout = PolicyLayout::of_export(&good).unwrap();
        assert_eq!(layout.mismatch(&layout), None);
        let cases = [
            (b"not a safetensors file".to_vec(), "not a safetensors file"),
            (
                export(&[("w", vec![1.0], vec![1])], None),
                "no `policy` metadata",
            ),
            (
                export(&[("w", vec![1.0], vec![1])], Some("[1]")),
                "not a JSON object",
            ),
            (
                export(&[("w", vec![f32::NAN], vec![1])], meta),
                "`w` holds a NaN",
            ),
            (export(&[], meta), "no tensors"),
        ];
        for (bytes, why) in cases {
            let e = PolicyLayout::of_export(&bytes).unwrap_err();
            assert!(e.contains(why), "{why}: {e}");
        }
    }

    #[test]
    fn layouts_name_their_first_difference() {
        let meta = Some("{}");
        let run = PolicyLayout::of_export(&export(
            &[("w", vec![1.0, 2.0], vec![2]), ("b", vec![0.5], vec![1])],
            meta,
        ))
        .unwrap();
        let other = |t: &[(&str, Vec<f32>, Vec<usize>)]| {
            run.mismatch(&PolicyLayout::of_export(&export(t, meta)).unwrap())
                .unwrap()
        };
        assert!(other(&[("w", vec![1.0, 2.0], vec![2])]).contains("`b` is missing"));
        let extra = other(&[
            ("w", vec![1.0, 2.0], vec![2]),
            ("b", vec![0.5], vec![1]),
            ("x", vec![0.0], vec![1]),
        ]);
        assert!(
            extra.contains("`x` is not one of the run's policy"),
            "{extra}"
        );
        let shape = other(&[("w", vec![1.0, 2.0], vec![1, 2]), ("b", vec![0.5], vec![1])]);
        assert!(
            shape.contains("`w` is F32 [1, 2], the run's policy has F32 [2]"),
            "{shape}"
        );
    }
}
