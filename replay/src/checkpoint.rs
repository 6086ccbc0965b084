//! Buffer checkpoints: every distinct frame once, in one contiguous little-endian file
//! (`frames.bin`), fixed-size item records referring to frames by index (`items.bin`), and
//! the counters in `meta.json`. Written to a temporary directory and renamed into place, so a
//! crash mid-write leaves the previous checkpoint intact. Restoring is two reads and a parse.

use std::collections::HashMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use types::obs::{Frame, Observation, PointCloud, Stages, Transition, Visual, ACTION_DIM};
use types::octree::{Octree, CHANNELS};

use crate::core::Core;

const FRAMES_MAGIC: &[u8; 8] = b"LGFRAME1";
const ITEMS_MAGIC: &[u8; 8] = b"LGITEMS1";
/// The checkpoint directory name inside `--checkpoint-dir`.
pub const NAME: &str = "replay-checkpoint";
static WRITING: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Where a client's `Checkpoint(dir)` writes: `root` for an empty name, else `root/name` for a
/// relative name of plain components that leads through no symbolic link; anything else (an
/// absolute path, `..`, a link out of the root) is refused with the reason. The service writes
/// nowhere but below its checkpoint root, whatever a client names.
pub fn confined_dir(root: &Path, name: &str) -> Result<PathBuf, String> {
    use std::path::Component;
    let refuse = |why: &str| Err(format!("checkpoint dir {name:?}: {why}"));
    if name.is_empty() {
        return Ok(root.to_path_buf());
    }
    let relative = Path::new(name);
    let mut dir = root.to_path_buf();
    for c in relative.components() {
        match c {
            Component::Normal(part) => dir.push(part),
            Component::CurDir => {}
            Component::ParentDir => return refuse("`..` is not allowed"),
            Component::RootDir | Component::Prefix(_) => {
                return refuse("must be a relative name below the checkpoint root")
            }
        }
        if std::fs::symlink_metadata(&dir).is_ok_and(|m| m.file_type().is_symlink()) {
            return refuse("leads through a symbolic link");
        }
    }
    Ok(dir)
}

#[derive(Debug, Serialize, Deserialize)]
pub struct Meta {
    pub format: u32,
    pub items: u64,
    pub frames: u64,
    pub inserts: u64,
    pub deletes: u64,
    pub samples: u64,
    /// Episodes the rate limiter credited (absent in checkpoints before the episode ratio).
    #[serde(default)]
    pub episodes: u64,
    /// The run's curriculum success rate (absent before it was kept here).
    #[serde(default)]
    pub success_episodes: u64,
    #[serde(default)]
    pub success_rate: f32,
    pub total_inserted: u64,
    pub total_rejected: u64,
}

#[derive(Debug)]
pub struct Written {
    pub path: PathBuf,
    pub items: u64,
    pub frames: u64,
    pub bytes: u64,
    pub seconds: f64,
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

/// Writes the core's buffer under `dir/replay-checkpoint`. The table lock is held only while
/// copying references; encoding and I/O happen outside it.
pub fn write(core: &Core, dir: &Path) -> Result<Written> {
    // One writer at a time (Checkpoint RPC, the periodic writer, shutdown share the paths).
    let _writing = WRITING.lock().unwrap_or_else(|p| p.into_inner());
    let start = Instant::now();
    let (items, meta): (Vec<Transition>, Meta) = {
        let inner = core.lock();
        let st = inner.limiter.state(0, 0, 0);
        let items: Vec<Transition> = inner.table.iter().cloned().collect();
        let meta = Meta {
            format: 1,
            items: items.len() as u64,
            frames: 0,
            inserts: st.inserts,
            deletes: st.deletes,
            samples: st.samples,
            episodes: st.episodes,
            success_episodes: inner.episodes.success_rate.episodes,
            success_rate: inner.episodes.success_rate.value,
            total_inserted: inner.total_inserted,
            total_rejected: inner.total_rejected,
        };
        (items, meta)
    };
    let mut index: HashMap<*const Frame, u32> = HashMap::with_capacity(items.len() * 2);
    let mut frames = Vec::with_capacity(64 << 20);
    frames.extend_from_slice(FRAMES_MAGIC);
    let mut records = Vec::with_capacity(items.len() * 64);
    records.extend_from_slice(ITEMS_MAGIC);
    for t in &items {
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
        frames: index.len() as u64,
        ..meta
    };
    let final_dir = dir.join(NAME);
    let tmp = dir.join(format!("{NAME}.tmp"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("create {}", tmp.display()))?;
    for (name, bytes) in [("frames.bin", &frames), ("items.bin", &records)] {
        let mut f = std::fs::File::create(tmp.join(name))?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    // meta.json last: a directory without it is never restored.
    let mut f = std::fs::File::create(tmp.join("meta.json"))?;
    f.write_all(&serde_json::to_vec_pretty(&meta)?)?;
    f.sync_all()?;
    sync_dir(&tmp);
    // The last good checkpoint moves aside until the new one is in place; a crash between
    // the two renames leaves it as `.old`, which `restore` falls back to.
    let old = dir.join(format!("{NAME}.old"));
    if final_dir.join("meta.json").exists() {
        let _ = std::fs::remove_dir_all(&old);
        std::fs::rename(&final_dir, &old)?;
    } else {
        let _ = std::fs::remove_dir_all(&final_dir);
    }
    std::fs::rename(&tmp, &final_dir)?;
    sync_dir(dir);
    let _ = std::fs::remove_dir_all(&old);
    let w = Written {
        path: final_dir,
        items: meta.items,
        frames: meta.frames,
        bytes: (frames.len() + records.len()) as u64,
        seconds: start.elapsed().as_secs_f64(),
    };
    core.lock().last_checkpoint = w.path.display().to_string();
    Ok(w)
}

/// Makes renames inside `dir` durable (best effort: not every file system supports it).
fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    file: &'static str,
}

impl<'a> Reader<'a> {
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

/// Restores `dir/replay-checkpoint` into `core` (which must be empty). Returns the number
/// of items, or `None` when there is no checkpoint.
pub fn restore(core: &Core, dir: &Path) -> Result<Option<(u64, f64)>> {
    let start = Instant::now();
    let mut path = dir.join(NAME);
    if !path.join("meta.json").exists() {
        // A crash between a write's two renames leaves only the previous checkpoint.
        let old = dir.join(format!("{NAME}.old"));
        if !old.join("meta.json").exists() {
            return Ok(None);
        }
        tracing::warn!(
            "{} missing: restoring the previous checkpoint {}",
            path.display(),
            old.display()
        );
        path = old;
    }
    let ctx = |f: &str| {
        format!(
            "checkpoint {}: {f} (delete the directory to start empty)",
            path.display()
        )
    };
    let meta: Meta = serde_json::from_slice(
        &std::fs::read(path.join("meta.json")).with_context(|| ctx("meta.json"))?,
    )
    .with_context(|| ctx("meta.json"))?;
    if meta.format != 1 {
        bail!("{}: unknown format {}", ctx("meta.json"), meta.format);
    }
    let fbuf = std::fs::read(path.join("frames.bin")).with_context(|| ctx("frames.bin"))?;
    let ibuf = std::fs::read(path.join("items.bin")).with_context(|| ctx("items.bin"))?;
    let mut fr = Reader {
        buf: &fbuf,
        pos: 0,
        file: "frames.bin",
    };
    if fr.take(8)? != FRAMES_MAGIC {
        bail!("{}: bad magic", ctx("frames.bin"));
    }
    let mut frames = Vec::with_capacity(meta.frames as usize);
    while !fr.done() {
        frames.push(Arc::new(
            decode_frame(&mut fr).with_context(|| ctx("frames.bin"))?,
        ));
    }
    let mut ir = Reader {
        buf: &ibuf,
        pos: 0,
        file: "items.bin",
    };
    if ir.take(8)? != ITEMS_MAGIC {
        bail!("{}: bad magic", ctx("items.bin"));
    }
    let mut inner = core.lock();
    let mut n = 0u64;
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
        let t = Transition {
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
        };
        inner.recent.insert(actor_id, episode_id, step);
        inner.table.push(t).map_err(|e| anyhow::anyhow!("{e}"))?;
        n += 1;
    }
    inner
        .limiter
        .restore(meta.inserts, meta.deletes, meta.samples, meta.episodes);
    inner.episodes.success_rate = types::curriculum::SuccessRate {
        episodes: meta.success_episodes,
        value: meta.success_rate,
    };
    inner.total_inserted = meta.total_inserted;
    inner.total_rejected = meta.total_rejected;
    inner.last_checkpoint = path.display().to_string();
    Ok(Some((n, start.elapsed().as_secs_f64())))
}

#[cfg(test)]
mod tests {
    use super::confined_dir;

    #[test]
    fn client_named_dirs_stay_below_the_root() {
        let root = std::env::temp_dir().join(format!("lg_confined_{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(root.join("runs")).unwrap();
        assert_eq!(confined_dir(&root, "").unwrap(), root);
        assert_eq!(confined_dir(&root, "runs/a").unwrap(), root.join("runs/a"));
        assert_eq!(confined_dir(&root, "./b").unwrap(), root.join("b"));
        for (name, why) in [
            ("/tmp/x", "relative name"),
            ("../../../../tmp/y", "`..`"),
            ("runs/../../y", "`..`"),
        ] {
            let e = confined_dir(&root, name).unwrap_err();
            assert!(e.contains(why) && e.contains(name), "{name}: {e}");
        }
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink(std::env::temp_dir(), root.join("out")).unwrap();
            let e = confined_dir(&root, "out/z").unwrap_err();
            assert!(e.contains("symbolic link"), "{e}");
        }
        std::fs::remove_dir_all(&root).unwrap();
    }
}
