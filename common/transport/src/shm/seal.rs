//! The run's secret on shared memory. Every message a run's process publishes ends in a
//! trailer — its publisher's random id, a sequence number and an HMAC-SHA256 tag of payload, id
//! and number under a key derived from the run's secret and the topic — and receivers drop
//! (and count) a message whose tag does not verify or whose number is not above the last one
//! accepted from that publisher. So a process without the secret can neither forge a message
//! (weights, stats, batches, sample requests, transitions) nor replay one it has read, nor move
//! one from a topic to another.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use anyhow::{bail, Context, Result};
use hmac::{Hmac, Mac};
use sha2::Sha256;

use super::Topic;

type HmacSha256 = Hmac<Sha256>;

/// Environment variable naming the file of the run's secret (64 hex characters, mode 0600).
pub const SECRET_FILE_ENV: &str = "LUNAR_GRASP_SHM_SECRET_FILE";
/// Environment variable holding the secret itself (compose passes it like the tokens).
pub const SECRET_ENV: &str = "LUNAR_GRASP_SHM_SECRET";
/// Publisher id (8 bytes), sequence number (8), tag (32).
pub const TRAILER_LEN: usize = 8 + 8 + 32;
/// How many publishers' last sequence numbers a receiver remembers (the least recently heard
/// one is forgotten beyond that; only publishers holding the secret get an entry).
const REMEMBERED_PUBLISHERS: usize = 1024;

/// The 32-byte secret a run's processes share.
#[derive(Clone)]
pub struct RunSecret([u8; 32]);

impl std::fmt::Debug for RunSecret {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("RunSecret(***)")
    }
}

impl RunSecret {
    /// 32 bytes from the operating system's generator.
    pub fn generate() -> Result<Self> {
        use rand::TryRngCore;
        let mut bytes = [0u8; 32];
        rand::rngs::OsRng
            .try_fill_bytes(&mut bytes)
            .map_err(|e| anyhow::anyhow!("the operating system's random number generator: {e}"))?;
        Ok(Self(bytes))
    }

    /// From 64 hex characters (surrounding whitespace ignored).
    pub fn from_hex(text: &str) -> Result<Self> {
        let text = text.trim();
        if text.len() != 64 || !text.bytes().all(|b| b.is_ascii_hexdigit()) {
            bail!("a shared-memory secret is 64 hex characters");
        }
        let mut bytes = [0u8; 32];
        for (i, b) in bytes.iter_mut().enumerate() {
            *b = u8::from_str_radix(&text[2 * i..2 * i + 2], 16).expect("hex digits");
        }
        Ok(Self(bytes))
    }

    pub fn to_hex(&self) -> String {
        self.0.iter().map(|b| format!("{b:02x}")).collect()
    }

    /// Writes the secret to `path`, readable by its owner only (mode 0600).
    pub fn write(&self, path: &Path) -> Result<()> {
        crate::auth::write_private(path, &self.to_hex(), "the shared-memory secret")
    }

    /// Reads a secret file, refusing one that its group or others may read (errors name `field`).
    pub fn read(path: &Path, field: &str) -> Result<Self> {
        use std::os::unix::fs::PermissionsExt;
        let meta =
            std::fs::metadata(path).with_context(|| format!("{field} {}", path.display()))?;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            bail!(
                "{field} {}: mode {mode:03o} lets other users read the run's secret (chmod 600 it)",
                path.display()
            );
        }
        let text =
            std::fs::read_to_string(path).with_context(|| format!("{field} {}", path.display()))?;
        Self::from_hex(&text).with_context(|| format!("{field} {}", path.display()))
    }

    /// The secret the environment names: the file of `$LUNAR_GRASP_SHM_SECRET_FILE`, else
    /// `$LUNAR_GRASP_SHM_SECRET`, else none.
    pub fn from_env() -> Result<Option<Self>> {
        if let Some(p) = std::env::var_os(SECRET_FILE_ENV).filter(|p| !p.is_empty()) {
            return Self::read(&PathBuf::from(p), &format!("${SECRET_FILE_ENV}")).map(Some);
        }
        match std::env::var(SECRET_ENV) {
            Ok(s) if !s.trim().is_empty() => Self::from_hex(&s)
                .map(Some)
                .with_context(|| format!("${SECRET_ENV}")),
            _ => Ok(None),
        }
    }

    /// [`RunSecret::from_env`], failing with what to set when there is none.
    pub fn required() -> Result<Self> {
        Self::from_env()?.with_context(|| {
            format!(
                "the iceoryx2 transport needs the run's shared-memory secret: set ${SECRET_FILE_ENV} \
                 to a file of 64 hex characters, mode 0600 (`lunar-grasp tokens --roles shm` \
                 writes one; `lunar-grasp train` makes its own), or ${SECRET_ENV}"
            )
        })
    }

    /// The MAC keyed for `topic`: HMAC(secret, "lunar_grasp/shm/v1/<topic>").
    fn topic_mac(&self, topic: Topic) -> HmacSha256 {
        let mut kdf = HmacSha256::new_from_slice(&self.0).expect("HMAC takes any key length");
        kdf.update(b"lunar_grasp/shm/v1/");
        kdf.update(topic.name().as_bytes());
        let key = kdf.finalize().into_bytes();
        HmacSha256::new_from_slice(&key).expect("HMAC takes any key length")
    }
}

/// A publisher's side: stamps each payload with its id, the next sequence number and the tag.
pub struct Sealer {
    mac: HmacSha256,
    publisher_id: u64,
    seq: AtomicU64,
}

impl Sealer {
    pub fn new(secret: &RunSecret, topic: Topic) -> Self {
        Self {
            mac: secret.topic_mac(topic),
            // Random per publisher (a restarted process numbers its messages from 1 again).
            publisher_id: rand::random(),
            seq: AtomicU64::new(0),
        }
    }

    /// The trailer of the next message, whose payload is `payload`.
    pub fn trailer(&self, payload: &[u8]) -> [u8; TRAILER_LEN] {
        let seq = self.seq.fetch_add(1, Ordering::Relaxed) + 1;
        let mut out = [0u8; TRAILER_LEN];
        out[..8].copy_from_slice(&self.publisher_id.to_le_bytes());
        out[8..16].copy_from_slice(&seq.to_le_bytes());
        let mut mac = self.mac.clone();
        mac.update(payload);
        mac.update(&out[..16]);
        out[16..].copy_from_slice(&mac.finalize().into_bytes());
        out
    }
}

/// Why a received message was dropped.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum OpenError {
    #[error("a shared-memory message of {0} bytes is shorter than its {TRAILER_LEN}-byte trailer")]
    Short(usize),
    #[error("a shared-memory message whose tag does not verify under the run's secret")]
    BadTag,
    #[error("a replayed shared-memory message (number {seq} after {last} from its publisher)")]
    Replayed { seq: u64, last: u64 },
}

/// A receiver's side: verifies tags and sequence numbers.
pub struct Opener {
    mac: HmacSha256,
    /// Publisher id → (last sequence number accepted, when it was heard: a counter).
    last: HashMap<u64, (u64, u64)>,
    heard: u64,
}

impl Opener {
    pub fn new(secret: &RunSecret, topic: Topic) -> Self {
        Self {
            mac: secret.topic_mac(topic),
            last: HashMap::new(),
            heard: 0,
        }
    }

    /// The payload of `message` if it carries a valid tag and a new sequence number.
    pub fn open<'a>(&mut self, message: &'a [u8]) -> Result<&'a [u8], OpenError> {
        let Some(split) = message.len().checked_sub(TRAILER_LEN) else {
            return Err(OpenError::Short(message.len()));
        };
        let (payload, trailer) = message.split_at(split);
        let mut mac = self.mac.clone();
        mac.update(payload);
        mac.update(&trailer[..16]);
        mac.verify_slice(&trailer[16..])
            .map_err(|_| OpenError::BadTag)?;
        let publisher = u64::from_le_bytes(trailer[..8].try_into().expect("8 bytes"));
        let seq = u64::from_le_bytes(trailer[8..16].try_into().expect("8 bytes"));
        self.heard += 1;
        let last = self.last.get(&publisher).map_or(0, |e| e.0);
        if seq <= last {
            return Err(OpenError::Replayed { seq, last });
        }
        if self.last.len() >= REMEMBERED_PUBLISHERS && !self.last.contains_key(&publisher) {
            let oldest = self.last.iter().min_by_key(|(_, e)| e.1).map(|(id, _)| *id);
            oldest.map(|id| self.last.remove(&id));
        }
        self.last.insert(publisher, (seq, self.heard));
        Ok(payload)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sealed(sealer: &Sealer, payload: &[u8]) -> Vec<u8> {
        let mut m = payload.to_vec();
        m.extend_from_slice(&sealer.trailer(payload));
        m
    }

    #[test]
    fn only_the_secrets_holder_of_the_same_topic_gets_through_once() {
        let secret = RunSecret::generate().unwrap();
        let sealer = Sealer::new(&secret, Topic::Weights);
        let mut opener = Opener::new(&secret, Topic::Weights);
        let first = sealed(&sealer, b"weights v1");
        assert_eq!(opener.open(&first).unwrap(), b"weights v1");
        assert_eq!(
            opener.open(&first),
            Err(OpenError::Replayed { seq: 1, last: 1 })
        );
        let second = sealed(&sealer, b"weights v2");
        assert_eq!(opener.open(&second).unwrap(), b"weights v2");

        // Another secret, another topic, a flipped payload bit, a truncated message.
        let foreign = Sealer::new(&RunSecret::generate().unwrap(), Topic::Weights);
        assert_eq!(opener.open(&sealed(&foreign, b"x")), Err(OpenError::BadTag));
        let stats = Sealer::new(&secret, Topic::Stats);
        assert_eq!(opener.open(&sealed(&stats, b"x")), Err(OpenError::BadTag));
        let mut tampered = sealed(&sealer, b"weights v3");
        tampered[0] ^= 1;
        assert_eq!(opener.open(&tampered), Err(OpenError::BadTag));
        assert_eq!(opener.open(b"short"), Err(OpenError::Short(5)));
        // A second publisher of the run has its own numbers.
        let other = Sealer::new(&secret, Topic::Weights);
        assert_eq!(opener.open(&sealed(&other, b"y")).unwrap(), b"y");
    }

    #[test]
    fn the_tag_is_hmac_sha256_under_the_topic_key() {
        // Hand-computed: key = HMAC(secret, "lunar_grasp/shm/v1/weights"), tag = HMAC(key,
        // payload ‖ id ‖ seq), checked against an independent computation.
        let secret = RunSecret([7u8; 32]);
        let sealer = Sealer::new(&secret, Topic::Weights);
        let t = sealer.trailer(b"abc");
        let mut kdf = HmacSha256::new_from_slice(&[7u8; 32]).unwrap();
        kdf.update(b"lunar_grasp/shm/v1/weights");
        let key = kdf.finalize().into_bytes();
        let mut mac = HmacSha256::new_from_slice(&key).unwrap();
        mac.update(b"abc");
        mac.update(&t[..16]);
        assert_eq!(&t[16..], mac.finalize().into_bytes().as_slice());
        assert_eq!(u64::from_le_bytes(t[8..16].try_into().unwrap()), 1);
    }

    #[test]
    fn secret_files_must_be_private_and_hex() {
        use std::os::unix::fs::PermissionsExt;
        let dir = std::env::temp_dir().join(format!("lg_shm_secret_{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("shm.secret");
        let secret = RunSecret::generate().unwrap();
        secret.write(&path).unwrap();
        assert_eq!(RunSecret::read(&path, "f").unwrap().0, secret.0);
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o644)).unwrap();
        let e = format!("{:#}", RunSecret::read(&path, "$X").unwrap_err());
        assert!(e.contains("$X") && e.contains("644"), "{e}");
        assert!(RunSecret::from_hex("abcd").is_err());
        assert!(RunSecret::from_hex(&"g".repeat(64)).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
