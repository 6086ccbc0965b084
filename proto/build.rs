//! Compiles `v1/*.proto` with protox (pure Rust, no protoc) and tonic-prost-build.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let files = [
        "v1/transition.proto",
        "v1/replay.proto",
        "v1/weights.proto",
        "v1/status.proto",
        "v1/policy.proto",
    ];
    for f in &files {
        println!("cargo:rerun-if-changed={f}");
    }
    let fds = protox::compile(files, ["."])?;
    // For server reflection (`proto::FILE_DESCRIPTOR_SET`).
    let out = std::path::PathBuf::from(std::env::var("OUT_DIR")?);
    std::fs::write(
        out.join("lunar_grasp_v1.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    tonic_prost_build::configure()
        // Large payloads decode into `bytes::Bytes` (reference-counted slices of the input).
        .bytes(".")
        // Malformed messages are INVALID_ARGUMENT (proto/src/codec.rs).
        .codec_path("crate::codec::StrictCodec")
        // The messages alone need no tonic: the services are behind the `grpc` feature.
        .server_mod_attribute(".", "#[cfg(feature = \"grpc\")]")
        .client_mod_attribute(".", "#[cfg(feature = \"grpc\")]")
        .compile_fds(fds)?;
    Ok(())
}
