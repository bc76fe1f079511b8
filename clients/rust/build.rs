// The message types come from the one schema, protocol/idf.proto, compiled by protox (a
// protobuf compiler in Rust: no protoc needed) into prost structs.
fn main() {
    let proto = "../../protocol/idf.proto";
    println!("cargo:rerun-if-changed={proto}");
    let fds = protox::compile([proto], ["../../protocol"]).expect("protocol/idf.proto does not compile");
    prost_build::Config::new()
        .btree_map(["."]) // maps in key order: deterministic encodings, as the test vectors
        .compile_fds(fds)
        .expect("prost code generation failed");
}
