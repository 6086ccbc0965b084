//! Buffer checkpoints: the items as one `pb::Batch` in `buffer.pb`, the wire's sampled-batch
//! message (every distinct frame once, as the wire encodes frames; the items referring to
//! them by index), and the counters in `meta.json`. Written to a temporary directory and
//! renamed into place, so a crash mid-write leaves the previous checkpoint intact. Restoring
//! is a read, a decode and the wire's validation. Format 1 (its own frame encoding in
//! `frames.bin` and `items.bin`) is still read, by [`format1`].

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use prost::Message;
use proto::v1 as pb;
use serde::{Deserialize, Serialize};
use types::wire;

use crate::core::{Core, Counters, Snapshot};

mod format1;

/// The format [`write`] writes; [`restore`] reads it and format 1.
pub const FORMAT: u32 = 2;
/// The checkpoint directory name inside `--checkpoint-dir`.
pub const NAME: &str = "replay-checkpoint";
/// The buffer's file inside the checkpoint directory.
pub const BUFFER: &str = "buffer.pb";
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
    #[serde(flatten)]
    pub counters: Counters,
}

#[derive(Debug)]
pub struct Written {
    pub path: PathBuf,
    pub items: u64,
    pub frames: u64,
    pub bytes: u64,
    pub seconds: f64,
}

/// Writes the core's buffer under `dir/replay-checkpoint`. The table lock is held only while
/// copying references; encoding and I/O happen outside it.
pub fn write(core: &Core, dir: &Path) -> Result<Written> {
    // One writer at a time (Checkpoint RPC, the periodic writer, shutdown share the paths).
    let _writing = WRITING.lock().unwrap_or_else(|p| p.into_inner());
    let start = Instant::now();
    let Snapshot { items, counters } = core.snapshot();
    let batch = wire::encode_batch(&items);
    let meta = Meta {
        format: FORMAT,
        items: items.len() as u64,
        frames: batch.frames.len() as u64,
        counters,
    };
    drop(items);
    let final_dir = dir.join(NAME);
    let tmp = dir.join(format!("{NAME}.tmp"));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("create {}", tmp.display()))?;
    let bytes = write_batch(&tmp.join(BUFFER), batch)?;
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
    core.set_last_checkpoint(&final_dir);
    Ok(Written {
        path: final_dir,
        items: meta.items,
        frames: meta.frames,
        bytes,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Writes `batch`'s encoding to `path` a field at a time (each frame's copy is freed once
/// written, so the payload is never held a third time) and syncs it. Returns its size.
fn write_batch(path: &Path, batch: pb::Batch) -> Result<u64> {
    let file = std::fs::File::create(path).with_context(|| format!("create {}", path.display()))?;
    let mut out = std::io::BufWriter::with_capacity(1 << 20, file);
    let (mut buf, mut bytes) = (Vec::new(), 0);
    // A message's repeated fields may come in any order: the frames (tag 1), the items (2).
    for f in batch.frames {
        bytes += put_field(&mut out, &mut buf, 1, &f)?;
    }
    for t in &batch.transitions {
        bytes += put_field(&mut out, &mut buf, 2, t)?;
    }
    out.into_inner()?.sync_all()?;
    Ok(bytes)
}

/// Writes `m` as field `tag` of the enclosing message (encoded in `buf`); returns its bytes.
fn put_field(
    out: &mut impl Write,
    buf: &mut Vec<u8>,
    tag: u32,
    m: &impl Message,
) -> std::io::Result<u64> {
    buf.clear();
    prost::encoding::message::encode(tag, m, buf);
    out.write_all(buf)?;
    Ok(buf.len() as u64)
}

/// Makes renames inside `dir` durable (best effort: not every file system supports it).
fn sync_dir(dir: &Path) {
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
}

/// Restores `dir/replay-checkpoint` into `core` (which must be empty). Returns the number
/// of items and the seconds it took, or `None` when there is no checkpoint.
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
    let items = match meta.format {
        FORMAT => {
            let buf = std::fs::read(path.join(BUFFER)).with_context(|| ctx(BUFFER))?;
            // Decoded from `Bytes`, the frames' byte fields are views of the file's buffer.
            let batch = pb::Batch::decode(bytes::Bytes::from(buf)).with_context(|| ctx(BUFFER))?;
            wire::decode_batch(&batch).with_context(|| ctx(BUFFER))?
        }
        1 => format1::read(&path, meta.frames as usize).with_context(|| ctx("format 1"))?,
        f => bail!(
            "{}: checkpoint format {f} is not one this build reads ({FORMAT} and 1)",
            ctx("meta.json")
        ),
    };
    let n = items.len() as u64;
    core.restore(
        Snapshot {
            items,
            counters: meta.counters,
        },
        &path,
    );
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
