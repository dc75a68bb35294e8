//! Compiles the .proto files with protox (pure Rust, so no system protoc is needed) and generates
//! tonic clients and servers from the resulting FileDescriptorSet.

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let protos = ["protos/replay.proto", "protos/learner.proto"];
    for p in protos {
        println!("cargo:rerun-if-changed={p}");
    }
    let fds = protox::compile(protos, ["protos"])?;
    // Weights travel to every subscriber: `bytes::Bytes` makes each copy a reference count.
    tonic_prost_build::configure()
        .bytes(".ubrl.learner.v1.Weights")
        .compile_fds(fds)?;
    Ok(())
}
