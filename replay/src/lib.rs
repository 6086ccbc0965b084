//! The replay-buffer service: a Reverb-style table (uniform selector, FIFO remover) storing
//! each frame once, a Reverb-style rate limiter, background batch prefetch, checkpoints, and gRPC + iceoryx2 servers.

pub mod bench;
pub mod checkpoint;
pub mod core;
pub mod episodes;
pub mod frame_refs;
pub mod grpc;
pub mod health;
pub mod limiter;
pub mod metrics;
pub mod periodic;
pub mod procfs;
pub mod recent;
pub mod rotation;
pub mod sample_stream;
pub mod serve;
pub mod shm;
pub mod soak;
pub mod table;
