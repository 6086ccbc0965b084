//! The replay service as both transports' service ends see it
//! ([`transport::backend::ReplayBackend`]): the [`Core`], and checkpoints that clients
//! request written below the checkpoint root.

use std::collections::HashSet;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use proto::v1 as pb;
use transport::auth::server::Refusals;
use transport::backend::{CheckpointError, Cut, ReplayBackend, SampleError, Wait};
use types::config::replay::ReplayConfig;
use types::wire::WireError;

use crate::core::Core;

pub struct Backend {
    pub core: Arc<Core>,
    /// The checkpoint root (`--checkpoint-dir`); none: checkpoints are off.
    pub checkpoint_dir: Option<PathBuf>,
}

impl Backend {
    pub fn new(core: Arc<Core>, checkpoint_dir: Option<PathBuf>) -> Arc<Self> {
        Arc::new(Self {
            core,
            checkpoint_dir,
        })
    }
}

impl ReplayBackend for Backend {
    fn config(&self) -> &ReplayConfig {
        &self.core.config
    }
    fn is_shutdown(&self) -> bool {
        self.core.is_shutdown()
    }

    fn insert(&self, req: &pb::InsertRequest, wait: Wait<'_>, host: &str) -> pb::InsertResponse {
        self.core.insert(req, wait, host)
    }
    fn can_insert(&self) -> bool {
        self.core.can_insert()
    }
    fn count_rejection(&self, actor_id: u32, e: &WireError) {
        self.core.count_rejection(actor_id, e)
    }
    fn count_limit_refusal(&self, limit: &'static str) {
        self.core.count_limit_refusal(limit)
    }
    fn set_open_insert_streams(&self, open: u32) {
        self.core.set_open_insert_streams(open)
    }

    fn sample(&self, n: usize, timeout: Option<Duration>) -> Result<Cut, SampleError> {
        self.core.sample(n, timeout)
    }
    fn stats(&self) -> pb::ReplayStats {
        self.core.stats()
    }
    fn checkpoint(&self, dir: &str) -> Result<pb::CheckpointResponse, CheckpointError> {
        let root = self.checkpoint_dir.as_ref().ok_or(CheckpointError::Off)?;
        let dir = crate::checkpoint::confined_dir(root, dir).map_err(CheckpointError::Refused)?;
        let w = crate::checkpoint::write(&self.core, &dir)
            .map_err(|e| CheckpointError::Failed(format!("{e:#}")))?;
        Ok(pb::CheckpointResponse {
            path: w.path.display().to_string(),
            items: w.items,
            frames: w.frames,
            bytes: w.bytes,
            seconds: w.seconds,
        })
    }

    fn stream_opened(&self, actor_id: u32) {
        self.core.stream_opened(actor_id)
    }
    fn stream_closed(&self, actor_id: u32) {
        self.core.stream_closed(actor_id)
    }
    fn heard_from(&self, actor_id: u32) {
        self.core.heard_from(actor_id)
    }
    fn claim_actor(&self, actor_id: u32, stream: u64) -> Result<(), WireError> {
        self.core.claim_actor(actor_id, stream)
    }
    fn holds_actor(&self, actor_id: u32, stream: u64) -> bool {
        self.core.holds_actor(actor_id, stream)
    }
    fn release_actor(&self, actor_id: u32, stream: u64) {
        self.core.release_actor(actor_id, stream)
    }
    fn set_shm_nodes_alive(&self, alive: &HashSet<u32>) {
        self.core.set_shm_nodes_alive(alive)
    }
    fn auth_refusals(&self) -> Arc<Refusals> {
        self.core.auth_refusals.clone()
    }
}
