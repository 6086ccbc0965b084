//! Compiles `v1/*.proto` with protox (pure Rust, no protoc) and tonic-prost-build.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let files = ["v1/transition.proto", "v1/replay.proto", "v1/weights.proto", "v1/status.proto"];
    for f in &files {
        println!("cargo:rerun-if-changed={f}");
    }
    let fds = protox::compile(files, ["."])?;
    tonic_prost_build::configure()
        // Large payloads decode into `bytes::Bytes` (reference-counted slices of the input).
        .bytes(".")
        .compile_fds(fds)?;
    Ok(())
}
