//! A whole `.pt` file: zip archive, pickle, storages, strided views.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let (_dir, root) = ecovla_fuzz::folder(&[("model.pt", data)]);
    ecovla_fuzz::load_checkpoint(&root.join("model.pt"));
});
