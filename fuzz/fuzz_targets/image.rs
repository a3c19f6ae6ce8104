//! Frame decoding (PNG, JPEG) with the declared-size limits.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = ecovla_episode::decode_rgb(data, std::path::Path::new("frame.png"));
});
