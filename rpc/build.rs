//! Generates the gRPC services of `proto/crowdnav_rpc.proto` with protox (no system `protoc`) and
//! tonic-prost-build. The messages it imports from `crowdnav.proto` are mapped onto the types
//! `crowdnav-proto` already generated, so both crates share one `WeightsChunk`.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    println!("cargo:rerun-if-changed=../proto/crowdnav_rpc.proto");
    println!("cargo:rerun-if-changed=../proto/crowdnav.proto");
    let descriptors = protox::compile(["crowdnav_rpc.proto"], ["../proto"])?;
    let mut builder = tonic_prost_build::configure()
        .bytes(".crowdnav.v1")
        .type_attribute(".crowdnav.v1.StatusSnapshot", "#[derive(serde::Serialize)]")
        .type_attribute(".crowdnav.v1.ActorStatus", "#[derive(serde::Serialize)]");
    for file in descriptors.file.iter().filter(|f| f.name() == "crowdnav.proto") {
        for message in &file.message_type {
            builder = builder.extern_path(format!(".crowdnav.v1.{}", message.name()), format!("::crowdnav_proto::v1::{}", message.name()));
        }
    }
    builder.compile_fds(descriptors)?;
    Ok(())
}
