//! An observation file (`ecovla forward --obs`): the JSON, with one valid image beside it.
#![no_main]
use libfuzzer_sys::fuzz_target;

/// A valid 2×2 RGB PNG.
const PNG: &[u8] = include_bytes!("../corpus/image/seed-2x2.png");

fuzz_target!(|data: &[u8]| {
    let (_dir, root) = ecovla_fuzz::folder(&[("obs.json", data), ("a.png", PNG)]);
    let _ = ecovla_episode::read_observation(&root.join("obs.json"));
});
