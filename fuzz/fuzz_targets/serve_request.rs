//! `ecovla serve`'s request path: a websocket frame through the msgpack-numpy decoder and
//! the observation keys of each preset (what a hostile client can send).
#![no_main]
use ecovla_core::config::{ServeConfig, ServePreset};
use ecovla_server::mapping::{Cameras, KeyMap};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(request) = ecovla_server::wire::decode(data) else {
        return;
    };
    for preset in [ServePreset::Libero, ServePreset::Aloha, ServePreset::Droid] {
        let serve = ServeConfig {
            preset,
            default_prompt: Some("p".into()),
            ..ServeConfig::default()
        };
        for cameras in [Cameras::All, Cameras::Exactly(1), Cameras::Slots(3)] {
            let _ = KeyMap::new(&serve, cameras).observation(&request);
        }
    }
});
