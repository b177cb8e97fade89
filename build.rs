//! Compiles `proto/htsched.proto` into Rust types with prost, using `protox` (a pure-Rust
//! protobuf compiler) for the descriptors, so the build needs no `protoc` binary.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=proto/htsched.proto");
    let descriptors = protox::compile(["proto/htsched.proto"], ["proto"])?;
    prost_build::Config::new()
        // Serialize lets tests compare a protobuf answer with the JSON one, key for key.
        .type_attribute(".", "#[derive(serde::Serialize)]")
        .compile_fds(descriptors)?;
    Ok(())
}
