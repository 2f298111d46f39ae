//! Generates the message types from `crowdnav.proto` with a pure-Rust protobuf compiler (protox),
//! so building needs no system `protoc`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=crowdnav.proto");
    let descriptors = protox::compile(["crowdnav.proto"], ["."])?;
    prost_build::Config::new().bytes(["."]).compile_fds(descriptors)?;
    Ok(())
}
