//! Compiles `proto/` with the pure-Rust `protox` (no system protoc) and writes the descriptor
//! set for server reflection.

use std::path::PathBuf;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let files = [
        "proto/handmodel/v1/common.proto",
        "proto/handmodel/v1/patient.proto",
        "proto/handmodel/v1/model.proto",
        "proto/handmodel/v1/kinematics.proto",
        "proto/handmodel/v1/calibration.proto",
        "proto/handmodel/v1/session.proto",
        "proto/handmodel/v1/clinic.proto",
    ];
    println!("cargo:rerun-if-changed=proto");
    println!("cargo:rerun-if-changed=migrations");
    let fds = protox::compile(files, ["proto"])?;
    let out = PathBuf::from(std::env::var("OUT_DIR")?);
    // Unlink what an earlier run wrote instead of overwriting it in place: a target directory
    // copied with hard links (`cp -al`) then keeps its own generated files.
    for entry in std::fs::read_dir(&out)? {
        let path = entry?.path();
        if path.is_file() {
            std::fs::remove_file(&path)?;
        }
    }
    std::fs::write(
        out.join("handmodel_descriptor.bin"),
        prost::Message::encode_to_vec(&fds),
    )?;
    tonic_prost_build::configure()
        .build_server(true)
        .build_client(true)
        .compile_fds(fds)?;
    Ok(())
}
