//! Checkpoint format 1, read only: every distinct frame once in `frames.bin` (its own
//! little-endian encoding, after the magic `LGFRAME1`), fixed-size item records referring to
//! frames by index in `items.bin` (after `LGITEMS1`). Format 2 stores frames as the wire does.

use std::path::Path;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use types::obs::{Frame, Observation, PointCloud, Stages, Transition, Visual, ACTION_DIM};
use types::octree::{Octree, CHANNELS};

const FRAMES_MAGIC: &[u8; 8] = b"LGFRAME1";
const ITEMS_MAGIC: &[u8; 8] = b"LGITEMS1";

/// The items of the format-1 checkpoint in `dir` (`frame_count`: meta.json's, a capacity
/// hint), oldest first, sharing their frames.
pub fn read(dir: &Path, frame_count: usize) -> Result<Vec<Transition>> {
    let fbuf = std::fs::read(dir.join("frames.bin")).context("frames.bin")?;
    let ibuf = std::fs::read(dir.join("items.bin")).context("items.bin")?;
    let mut fr = Reader::new(&fbuf, "frames.bin", FRAMES_MAGIC)?;
    let mut frames = Vec::with_capacity(frame_count);
    while !fr.done() {
        frames.push(Arc::new(decode_frame(&mut fr)?));
    }
    let mut ir = Reader::new(&ibuf, "items.bin", ITEMS_MAGIC)?;
    let mut items = Vec::new();
    while !ir.done() {
        let actor_id = ir.u32()?;
        let episode_id = ir.u64()?;
        let step = ir.u32()?;
        let policy_version = ir.u64()?;
        let action: [f32; ACTION_DIM] = ir.f32s(ACTION_DIM)?.try_into().expect("ACTION_DIM");
        let reward = ir.f32s(1)?[0];
        let flags = ir.u8()?;
        let stages = Stages(ir.u8()?);
        let (no, nn) = (ir.u8()? as usize, ir.u8()? as usize);
        let mut stack = |k: usize| -> Result<Observation> {
            let frames = (0..k)
                .map(|_| {
                    let i = ir.u32()? as usize;
                    frames
                        .get(i)
                        .cloned()
                        .with_context(|| format!("items.bin: frame index {i} out of range"))
                })
                .collect::<Result<_>>()?;
            Ok(Observation { frames })
        };
        let obs = stack(no)?;
        let next_obs = stack(nn)?;
        items.push(Transition {
            actor_id,
            episode_id,
            step,
            policy_version,
            obs,
            action,
            reward,
            terminated: flags & 1 != 0,
            truncated: flags & 2 != 0,
            next_obs,
            stages,
        });
    }
    Ok(items)
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    file: &'static str,
}

impl<'a> Reader<'a> {
    /// Reads `buf`, the contents of `file`, after its magic.
    fn new(buf: &'a [u8], file: &'static str, magic: &[u8; 8]) -> Result<Self> {
        let mut r = Self { buf, pos: 0, file };
        if r.take(8)? != magic {
            bail!("{file}: bad magic");
        }
        Ok(r)
    }
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if self.pos + n > self.buf.len() {
            bail!("{}: truncated at byte {}", self.file, self.pos);
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into()?))
    }
    fn u64(&mut self) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into()?))
    }
    fn f32s(&mut self, n: usize) -> Result<Vec<f32>> {
        Ok(self
            .take(n * 4)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
    fn done(&self) -> bool {
        self.pos == self.buf.len()
    }
}

fn decode_frame(r: &mut Reader) -> Result<Frame> {
    let kind = r.u8()?;
    let (n, m, vec_len) = (r.u32()? as usize, r.u32()? as usize, r.u32()? as usize);
    let visual = match kind {
        0 => Visual::None,
        1 => {
            let keys = r
                .take(n * 2)?
                .chunks_exact(2)
                .map(|c| u16::from_le_bytes([c[0], c[1]]))
                .collect();
            let flat = r.f32s(n * CHANNELS)?;
            Visual::Octree(Octree {
                keys,
                features: flat
                    .chunks_exact(CHANNELS)
                    .map(|c| c.try_into().expect("7"))
                    .collect(),
            })
        }
        2 => Visual::Points(PointCloud {
            xyz: r.f32s(n * 3)?,
            rgb: r.f32s(m * 3)?,
        }),
        k => bail!("frames.bin: unknown frame kind {k} at byte {}", r.pos),
    };
    Ok(Frame {
        visual,
        vector: r.f32s(vec_len)?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::HashMap;

    use proto::v1 as pb;
    use types::synthetic::SyntheticActor;
    use types::wire::TransitionEncoder;

    use crate::checkpoint::{restore, Meta, NAME};
    use crate::core::{Core, Snapshot};
    use transport::backend::Wait;

    /// Format 1's writer, as it was.
    fn write(snapshot: &Snapshot, dir: &Path) {
        let items = &snapshot.items;
        let mut index: HashMap<*const Frame, u32> = HashMap::with_capacity(items.len() * 2);
        let mut frames = Vec::with_capacity(64 << 20);
        frames.extend_from_slice(FRAMES_MAGIC);
        let mut records = Vec::with_capacity(items.len() * 64);
        records.extend_from_slice(ITEMS_MAGIC);
        for t in items {
            records.extend_from_slice(&t.actor_id.to_le_bytes());
            records.extend_from_slice(&t.episode_id.to_le_bytes());
            records.extend_from_slice(&t.step.to_le_bytes());
            records.extend_from_slice(&t.policy_version.to_le_bytes());
            put_f32s(&mut records, &t.action);
            records.extend_from_slice(&t.reward.to_le_bytes());
            records.push(t.terminated as u8 | (t.truncated as u8) << 1);
            records.push(t.stages.0);
            records.push(t.obs.frames.len() as u8);
            records.push(t.next_obs.frames.len() as u8);
            for f in t.obs.frames.iter().chain(&t.next_obs.frames) {
                let next = index.len() as u32;
                let i = *index.entry(Arc::as_ptr(f)).or_insert_with(|| {
                    encode_frame(&mut frames, f);
                    next
                });
                records.extend_from_slice(&i.to_le_bytes());
            }
        }
        let meta = Meta {
            format: 1,
            items: items.len() as u64,
            frames: index.len() as u64,
            counters: snapshot.counters,
        };
        std::fs::create_dir_all(dir).unwrap();
        std::fs::write(dir.join("frames.bin"), frames).unwrap();
        std::fs::write(dir.join("items.bin"), records).unwrap();
        std::fs::write(dir.join("meta.json"), serde_json::to_vec(&meta).unwrap()).unwrap();
    }

    fn put_f32s(out: &mut Vec<u8>, v: &[f32]) {
        for x in v {
            out.extend_from_slice(&x.to_le_bytes());
        }
    }

    fn encode_frame(out: &mut Vec<u8>, f: &Frame) {
        let vec_len = f.vector.len() as u32;
        match &f.visual {
            Visual::None => {
                out.push(0);
                out.extend_from_slice(&[0u8; 8]);
            }
            Visual::Octree(o) => {
                out.push(1);
                out.extend_from_slice(&(o.keys.len() as u32).to_le_bytes());
                out.extend_from_slice(&0u32.to_le_bytes());
            }
            Visual::Points(p) => {
                out.push(2);
                out.extend_from_slice(&(p.len() as u32).to_le_bytes());
                out.extend_from_slice(&((p.rgb.len() / 3) as u32).to_le_bytes());
            }
        }
        out.extend_from_slice(&vec_len.to_le_bytes());
        match &f.visual {
            Visual::None => {}
            Visual::Octree(o) => {
                for k in &o.keys {
                    out.extend_from_slice(&k.to_le_bytes());
                }
                put_f32s(out, o.features.as_flattened());
            }
            Visual::Points(p) => {
                put_f32s(out, &p.xyz);
                put_f32s(out, &p.rgb);
            }
        }
        put_f32s(out, &f.vector);
    }

    /// A format-1 checkpoint restores the same items, sharing the same frames, and counters.
    #[test]
    fn format_1_checkpoints_still_restore() {
        let config = types::config::replay::ReplayConfig {
            capacity: 100,
            min_size_to_sample: 1,
            ..Default::default()
        };
        let core = Core::new(config.clone());
        let (mut actor, mut enc) = (SyntheticActor::new(4, 2, 12, 6), TransitionEncoder::new());
        for seq in 0..130 {
            let req = pb::InsertRequest {
                seq,
                transitions: vec![enc.encode(&actor.next_transition())],
            };
            assert!(core.insert(&req, Wait::Never, "").rejections.is_empty());
        }
        let dir = std::env::temp_dir().join(format!("replay-format1-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let before = core.snapshot();
        write(&before, &dir.join(NAME));
        let restored = Core::new(config);
        let (n, _) = restore(&restored, &dir).unwrap().unwrap();
        assert_eq!(n, 100);
        let after = restored.snapshot();
        assert!(before.items == after.items);
        assert_eq!(before.counters, after.counters);
        assert_eq!(core.stats().frames, restored.stats().frames);
        // A format this build does not know is refused, naming it.
        let meta = dir.join(NAME).join("meta.json");
        let json = std::fs::read_to_string(&meta).unwrap();
        std::fs::write(&meta, json.replace("\"format\":1", "\"format\":9")).unwrap();
        let e = restore(&Core::new(Default::default()), &dir).unwrap_err();
        assert!(format!("{e:#}").contains("checkpoint format 9"), "{e:#}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
