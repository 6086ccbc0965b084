//! The replay-buffer service: a Reverb-style table (uniform selector, FIFO remover) storing
//! each frame once, a Reverb-style rate limiter, background batch prefetch, checkpoints; the gRPC and iceoryx2 servers (in the transport crate) serve it through [`backend`].

pub mod backend;
pub mod bench;
pub mod checkpoint;
pub mod core;
pub mod episodes;
pub mod frame_refs;
pub mod limiter;
pub mod metrics;
pub mod periodic;
pub mod procfs;
pub mod recent;
pub mod serve;
pub mod soak;
pub mod table;
