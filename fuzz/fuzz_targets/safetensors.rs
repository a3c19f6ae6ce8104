//! A safetensors file: length prefix, JSON header, data offsets.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let (_dir, root) = ecovla_fuzz::folder(&[("model.safetensors", data)]);
    ecovla_fuzz::load_checkpoint(&root.join("model.safetensors"));
});
