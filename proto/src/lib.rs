//! Wire format v1 (`proto/v1/*.proto`): the prost messages, and with the `grpc` feature the
//! generated tonic clients and servers. The encoding is documented in the proto comments and
//! `docs/wire.md`.

#![allow(clippy::large_enum_variant, clippy::doc_lazy_continuation)]

#[cfg(feature = "grpc")]
pub mod codec;

pub mod v1 {
    include!(concat!(env!("OUT_DIR"), "/lunar_grasp.v1.rs"));
}

/// The encoded descriptors of `v1/*.proto`, served by gRPC server reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/lunar_grasp_v1.bin"));

/// The only wire version this build reads and writes.
pub const WIRE_VERSION: u32 = 1;
