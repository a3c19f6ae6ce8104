//! A sharded checkpoint's `model.safetensors.index.json` beside two small valid shards.
#![no_main]
use libfuzzer_sys::fuzz_target;

/// A valid one-tensor shard holding `name` (f32, shape [2]).
fn shard(name: &str) -> Vec<u8> {
    let header = format!(r#"{{"{name}":{{"dtype":"F32","shape":[2],"data_offsets":[0,8]}}}}"#);
    let mut out = (header.len() as u64).to_le_bytes().to_vec();
    out.extend(header.as_bytes());
    out.extend([0u8; 8]);
    out
}

fuzz_target!(|data: &[u8]| {
    let (a, b) = (shard("a"), shard("b"));
    let (_dir, root) = ecovla_fuzz::folder(&[
        ("model.safetensors.index.json", data),
        ("model-00001-of-00002.safetensors", &a),
        ("model-00002-of-00002.safetensors", &b),
    ]);
    ecovla_fuzz::load_checkpoint(&root);
});
