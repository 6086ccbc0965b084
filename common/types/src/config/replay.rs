//! Replay-service and transport settings (`[replay]` in the run's TOML).

use serde::{Deserialize, Serialize};

use super::{check_range, join, ConfigError, Validate};
use crate::config::auth::AuthConfig;

/// Which transport a process uses.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TransportKind {
    /// iceoryx2 shared memory (same host).
    #[default]
    Iceoryx2,
    /// gRPC over HTTP/2 (across hosts).
    Grpc,
    /// The replay service serves both at once.
    Both,
}

/// The replay service: table, rate limiter, prefetch, checkpoints, transports.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ReplayConfig {
    /// Table capacity in transitions (FIFO eviction beyond it).
    pub capacity: usize,
    /// Seed of the uniform sampler.
    pub seed: u64,
    /// Rate limiter: sampling starts at this size (the learner's `learning_starts`).
    pub min_size_to_sample: u64,
    /// Rate limiter: sampled transitions per inserted transition (batch_size * gradient
    /// steps / train_freq for SB3-style training). 0 disables the ratio (MinSize limiter).
    pub samples_per_insert: f64,
    /// Rate limiter: sampled transitions per episode that ends once sampling is open,
    /// whatever its length (batch_size * gradient_steps / train_freq for SB3's
    /// `train_freq = (n, "episode")`); > 0 replaces `samples_per_insert`.
    pub samples_per_episode: f64,
    /// Rate limiter: tolerated deviation, in samples, from the configured ratio.
    pub error_buffer: f64,
    /// Batch size assembled by the prefetcher (requests of other sizes are cut on demand).
    pub prefetch_batch_size: usize,
    /// Batches kept ready ahead of the learner (0: no prefetch, every sample is cut on
    /// request). Prefetched batches count as sampled for the rate limiter.
    pub prefetch_depth: usize,
    /// gRPC: the learner keeps up to this many MiB of the frames its sample stream delivered,
    /// and the service sends each frame it holds once, then by number (0: every frame in full
    /// in every batch). iceoryx2 needs none.
    pub sample_frame_cache_mib: u32,
    /// gRPC listen address of `replay serve`.
    pub listen: String,
    /// Where `replay serve` answers Prometheus scrapes (`GET /metrics`, no token), e.g.
    /// 127.0.0.1:9464; "" = off. Beyond loopback only with `metrics_allow_remote`.
    pub metrics_listen: String,
    /// Lets `metrics_listen` be an address beyond loopback (0.0.0.0: a container's network),
    /// where anyone who reaches it reads the metrics.
    pub metrics_allow_remote: bool,
    /// Address clients connect to (`http://host:port`).
    pub endpoint: String,
    pub transport: TransportKind,
    /// iceoryx2 service names are `lunar_grasp/<run_id>/...`.
    pub run_id: String,
    /// Most actors (iceoryx2 publishers) a service accepts.
    pub max_actors: usize,
    /// Largest accepted gRPC / iceoryx2 message in MiB (weights, batches).
    pub max_message_mib: usize,
    /// The table's byte budget: beyond it the oldest items leave (as beyond `capacity`), so
    /// frames of any size cannot take more memory than this (payload and per-frame overhead).
    pub max_bytes: u64,
    /// Largest accepted insert request (gRPC) in MiB, at most `max_message_mib`; clients
    /// coalesce below 1 MiB.
    pub max_insert_message_mib: usize,
    /// gRPC: bytes of received requests one insert stream may hold unstored (waiting for the
    /// rate limiter or its storing thread), in MiB; beyond it the stream stops reading and HTTP/2
    /// flow control holds its sender back.
    pub max_stream_queue_mib: usize,
    /// gRPC: insert streams open at once, of all credentials; one more is refused
    /// (RESOURCE_EXHAUSTED, reason STREAM_LIMIT).
    pub max_insert_streams: usize,
    /// gRPC: insert streams open at once under one credential (every actor shares the actor
    /// token, so at least `max_actors`).
    pub max_insert_streams_per_credential: usize,
    /// Most points a point-cloud frame may carry (a run config sets it to `env.vision.points`);
    /// a larger frame is refused (OVERSIZED). Octree frames are bounded by their 4096 leaves.
    pub max_frame_points: usize,
    /// gRPC: each insert stream stores on its own thread at this `nice` (0–19; 0 = the
    /// process's priority), so a learner waiting for a batch is served before actors that
    /// send as fast as they can (their inserts wait in the stream's window meanwhile). The
    /// iceoryx2 drain keeps the process's priority: its batches have their own thread.
    pub grpc_ingest_nice: i32,
    /// Where `Checkpoint` and SIGTERM write, and where start-up restores from ("" = off).
    pub checkpoint_dir: String,
    /// Seconds between periodic checkpoints into `checkpoint_dir` (0 = only on request and at
    /// shutdown): a crash loses at most this much of acknowledged transitions.
    pub checkpoint_every_s: u64,
    /// An actor without an open insert stream (gRPC) or live node (iceoryx2) counts as gone
    /// once nothing came from it for this many seconds (`alive` in the stats and status).
    pub actor_timeout_s: u64,
    /// Learner: publish weights every this many gradient steps.
    pub weights_every_gradient_steps: u64,
    /// `Weights.Publish` refuses a version more than this far above the last published (0 at
    /// start): one wild version would otherwise block every later publish until a restart.
    pub max_version_gap: u64,
    /// Evaluations the training status keeps (`ReportEvaluation`); beyond it the oldest go.
    pub max_evaluations: usize,
    /// The run's curriculum success rate (kept here from every actor's episodes): episodes
    /// averaged plainly, then the moving average's weight (`env.curriculum`'s values).
    pub success_rate_warmup: u32,
    pub success_rate_ema: f32,
    /// `[replay.auth]`: bearer token and TLS of every gRPC endpoint.
    pub auth: AuthConfig,
}

impl Default for ReplayConfig {
    fn default() -> Self {
        Self {
            capacity: 50_000,
            seed: 0,
            min_size_to_sample: 1_000,
            samples_per_insert: 64.0,
            samples_per_episode: 0.0,
            error_buffer: 6_400.0,
            prefetch_batch_size: 64,
            prefetch_depth: 8,
            sample_frame_cache_mib: 256,
            listen: "127.0.0.1:50051".into(),
            metrics_listen: String::new(),
            metrics_allow_remote: false,
            endpoint: "http://127.0.0.1:50051".into(),
            transport: TransportKind::Iceoryx2,
            run_id: "default".into(),
            max_actors: 64,
            max_message_mib: 64,
            max_bytes: 4 << 30,
            max_insert_message_mib: 4,
            max_stream_queue_mib: 8,
            max_insert_streams: 128,
            max_insert_streams_per_credential: 96,
            max_frame_points: 4_096,
            grpc_ingest_nice: 10,
            checkpoint_dir: String::new(),
            checkpoint_every_s: 60,
            actor_timeout_s: 10,
            weights_every_gradient_steps: 100,
            max_version_gap: 1_000_000,
            max_evaluations: 1_000,
            success_rate_warmup: 100,
            success_rate_ema: 0.01,
            auth: AuthConfig::default(),
        }
    }
}

impl Validate for ReplayConfig {
    fn validate(&self, prefix: &str) -> Result<(), ConfigError> {
        check_range(prefix, "capacity", self.capacity, 1, 10_000_000)?;
        check_range(
            prefix,
            "min_size_to_sample",
            self.min_size_to_sample,
            1,
            self.capacity as u64,
        )?;
        check_range(
            prefix,
            "samples_per_insert",
            self.samples_per_insert,
            0.0,
            1e6,
        )?;
        check_range(
            prefix,
            "samples_per_episode",
            self.samples_per_episode,
            0.0,
            1e9,
        )?;
        check_range(prefix, "error_buffer", self.error_buffer, 0.0, 1e12)?;
        check_range(prefix, "success_rate_ema", self.success_rate_ema, 0.0, 1.0)?;
        check_range(
            prefix,
            "sample_frame_cache_mib",
            self.sample_frame_cache_mib,
            0,
            1 << 20,
        )?;
        // Reverb: the buffer must at least admit one insert (or one episode) between samples.
        let (name, earned) = match self.samples_per_episode > 0.0 {
            true => ("samples_per_episode", self.samples_per_episode),
            false => ("samples_per_insert", self.samples_per_insert),
        };
        if earned > 0.0 && self.error_buffer < earned.max(1.0) {
            return Err(ConfigError::invalid(
                join(prefix, "error_buffer"),
                self.error_buffer,
                format!("must be >= max(1, {name}) = {}", earned.max(1.0)),
            ));
        }
        check_range(
            prefix,
            "prefetch_batch_size",
            self.prefetch_batch_size,
            1,
            65_536,
        )?;
        check_range(prefix, "prefetch_depth", self.prefetch_depth, 0, 1024)?;
        check_range(prefix, "max_actors", self.max_actors, 1, 1024)?;
        check_range(prefix, "max_message_mib", self.max_message_mib, 1, 2047)?;
        check_range(prefix, "max_bytes", self.max_bytes, 16 << 20, 1 << 40)?;
        check_range(
            prefix,
            "max_insert_message_mib",
            self.max_insert_message_mib,
            1,
            2047,
        )?;
        check_range(
            prefix,
            "max_stream_queue_mib",
            self.max_stream_queue_mib,
            1,
            1024,
        )?;
        check_range(
            prefix,
            "max_insert_streams",
            self.max_insert_streams,
            1,
            4096,
        )?;
        let per_credential = self.max_insert_streams_per_credential;
        if per_credential < self.max_actors || per_credential > self.max_insert_streams {
            return Err(ConfigError::invalid(
                join(prefix, "max_insert_streams_per_credential"),
                per_credential,
                format!(
                    "must be at least max_actors ({}: every actor shares the actor credential) \
                     and at most max_insert_streams ({})",
                    self.max_actors, self.max_insert_streams
                ),
            ));
        }
        check_range(
            prefix,
            "max_frame_points",
            self.max_frame_points,
            1,
            crate::wire::MAX_POINTS,
        )?;
        // One transition (two stacks of frames) must fit an insert request.
        let largest_transition = 2 * crate::obs::STACK * self.largest_frame_bytes();
        if largest_transition > self.insert_message_bytes() {
            return Err(ConfigError::invalid(
                join(prefix, "max_insert_message_mib"),
                self.max_insert_message_mib,
                format!(
                    "a transition of max_frame_points = {} takes up to {largest_transition} \
                     bytes, above the insert limit of {} bytes (it and max_message_mib); raise \
                     them or lower max_frame_points",
                    self.max_frame_points,
                    self.insert_message_bytes()
                ),
            ));
        }
        check_range(prefix, "grpc_ingest_nice", self.grpc_ingest_nice, 0, 19)?;
        check_range(
            prefix,
            "checkpoint_every_s",
            self.checkpoint_every_s,
            0,
            86_400,
        )?;
        check_range(prefix, "actor_timeout_s", self.actor_timeout_s, 1, 86_400)?;
        self.auth.validate(&join(prefix, "auth"))?;
        check_range(
            prefix,
            "weights_every_gradient_steps",
            self.weights_every_gradient_steps,
            1,
            u64::MAX,
        )?;
        if self.listen.parse::<std::net::SocketAddr>().is_err() {
            return Err(ConfigError::invalid(
                join(prefix, "listen"),
                &self.listen,
                "must be host:port, e.g. 0.0.0.0:50051",
            ));
        }
        check_range(
            prefix,
            "max_version_gap",
            self.max_version_gap,
            1,
            1_000_000_000_000,
        )?;
        check_range(prefix, "max_evaluations", self.max_evaluations, 1, 100_000)?;
        if !self.metrics_listen.is_empty() {
            let Ok(addr) = self.metrics_listen.parse::<std::net::SocketAddr>() else {
                return Err(ConfigError::invalid(
                    join(prefix, "metrics_listen"),
                    &self.metrics_listen,
                    "must be host:port, e.g. 127.0.0.1:9464, or empty (off)",
                ));
            };
            if !addr.ip().is_loopback() && !self.metrics_allow_remote {
                return Err(ConfigError::invalid(
                    join(prefix, "metrics_listen"),
                    &self.metrics_listen,
                    format!(
                        "/metrics has no token: listen on loopback, or set {} = true \
                         (--metrics-allow-remote) to serve it to everyone who reaches this address",
                        join(prefix, "metrics_allow_remote")
                    ),
                ));
            }
        }
        if !(self.endpoint.starts_with("http://") || self.endpoint.starts_with("https://")) {
            return Err(ConfigError::invalid(
                join(prefix, "endpoint"),
                &self.endpoint,
                "must start with http:// or https://",
            ));
        }
        let ok = !self.run_id.is_empty()
            && self.run_id.len() <= 64
            && self
                .run_id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_');
        if !ok {
            return Err(ConfigError::invalid(
                join(prefix, "run_id"),
                &self.run_id,
                "1-64 characters of [A-Za-z0-9_-]",
            ));
        }
        Ok(())
    }
}

impl ReplayConfig {
    /// The largest insert request the service decodes: `max_insert_message_mib`, at most
    /// `max_message_mib`.
    pub fn insert_message_bytes(&self) -> usize {
        self.max_insert_message_mib.min(self.max_message_mib) << 20
    }

    /// Wire bytes of the largest frame these limits admit (a full octree, or a point cloud of
    /// `max_frame_points` with colour) with the longest proprioception.
    pub fn largest_frame_bytes(&self) -> usize {
        let octree = crate::wire::MAX_LEAVES * (2 + 4 * crate::octree::CHANNELS);
        octree.max(self.max_frame_points * 24) + crate::wire::MAX_VECTOR * 4
    }
}

impl std::str::FromStr for TransportKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "iceoryx2" | "shm" => Ok(Self::Iceoryx2),
            "grpc" => Ok(Self::Grpc),
            "both" => Ok(Self::Both),
            _ => Err(format!("unknown transport `{s}` (iceoryx2, grpc or both)")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::from_toml;

    #[test]
    fn defaults_validate_and_parse() {
        ReplayConfig::default().validate("replay").unwrap();
        let c: ReplayConfig =
            from_toml("capacity = 100\nmin_size_to_sample = 10\ntransport = \"grpc\"").unwrap();
        assert_eq!((c.capacity, c.transport), (100, TransportKind::Grpc));
        let c: ReplayConfig =
            from_toml("checkpoint_every_s = 5\n[auth]\ntoken_file = \"/run/secrets/t\"").unwrap();
        assert_eq!(c.checkpoint_every_s, 5);
        assert_eq!(
            c.auth.token_file.as_deref(),
            Some(std::path::Path::new("/run/secrets/t"))
        );
        assert!(from_toml::<ReplayConfig>("[auth]\ntoken = \"x\"").is_err());
    }

    #[test]
    fn serialized_configs_parse_back_with_and_without_auth() {
        // The launcher writes the run's config with toml::to_string for its child processes.
        let mut c = ReplayConfig::default();
        let back: ReplayConfig = from_toml(&toml::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
        c.auth.token_file = Some("/run/secrets/t".into());
        c.auth.tls_ca = Some("ca.pem".into());
        let back: ReplayConfig = from_toml(&toml::to_string(&c).unwrap()).unwrap();
        assert_eq!(back, c);
    }

    #[test]
    fn bad_values_name_the_field() {
        let c = ReplayConfig {
            metrics_listen: "9464".into(),
            ..Default::default()
        };
        assert!(c
            .validate("replay")
            .unwrap_err()
            .to_string()
            .contains("replay.metrics_listen"));
        let mut c = ReplayConfig {
            metrics_listen: "0.0.0.0:9464".into(),
            ..Default::default()
        };
        let e = c.validate("replay").unwrap_err().to_string();
        assert!(
            e.contains("replay.metrics_listen") && e.contains("replay.metrics_allow_remote"),
            "{e}"
        );
        c.metrics_allow_remote = true;
        c.validate("replay").unwrap();
        c.metrics_listen = "127.0.0.1:9464".into();
        c.metrics_allow_remote = false;
        c.validate("replay").unwrap();
        for (c, field) in [
            (
                ReplayConfig {
                    max_version_gap: 0,
                    ..Default::default()
                },
                "replay.max_version_gap",
            ),
            (
                ReplayConfig {
                    max_evaluations: 0,
                    ..Default::default()
                },
                "replay.max_evaluations",
            ),
        ] {
            let e = c.validate("replay").unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
        // The stream limits: all actors share the actor credential.
        let c = ReplayConfig {
            max_actors: 100,
            ..Default::default()
        };
        let e = c.validate("replay").unwrap_err().to_string();
        assert!(
            e.contains("replay.max_insert_streams_per_credential") && e.contains("max_actors (100"),
            "{e}"
        );
        // One transition of the largest frames must fit a request.
        let c = ReplayConfig {
            max_frame_points: 65_536,
            ..Default::default()
        };
        let e = c.validate("replay").unwrap_err().to_string();
        assert!(e.contains("replay.max_insert_message_mib"), "{e}");
        for (c, field) in [
            (
                ReplayConfig {
                    max_bytes: 1 << 20,
                    ..Default::default()
                },
                "replay.max_bytes",
            ),
            (
                ReplayConfig {
                    max_insert_message_mib: 0,
                    ..Default::default()
                },
                "replay.max_insert_message_mib",
            ),
        ] {
            let e = c.validate("replay").unwrap_err().to_string();
            assert!(e.contains(field), "{e}");
        }
        let c = ReplayConfig {
            min_size_to_sample: 60_000,
            ..Default::default()
        };
        assert!(c
            .validate("replay")
            .unwrap_err()
            .to_string()
            .contains("replay.min_size_to_sample"));
        let c = ReplayConfig {
            run_id: "a/b".into(),
            ..Default::default()
        };
        assert!(c
            .validate("replay")
            .unwrap_err()
            .to_string()
            .contains("replay.run_id"));
        let c = ReplayConfig {
            checkpoint_every_s: 100_000,
            ..Default::default()
        };
        assert!(c
            .validate("replay")
            .unwrap_err()
            .to_string()
            .contains("replay.checkpoint_every_s"));
        let mut c = ReplayConfig::default();
        c.auth.tls_cert = Some("cert.pem".into());
        assert!(c
            .validate("replay")
            .unwrap_err()
            .to_string()
            .contains("replay.auth.tls_key"));
        let c = ReplayConfig {
            error_buffer: 1.0,
            ..Default::default()
        };
        assert!(c
            .validate("replay")
            .unwrap_err()
            .to_string()
            .contains("replay.error_buffer"));
    }
}
