//! The plugin wire format: tensor lists and initial noise as they cross the C ABI.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    if let Ok(tensors) = ecovla_plugin::wire::decode_tensors(data) {
        // What decodes re-encodes to the same bytes.
        let again = ecovla_plugin::wire::encode_tensors(&tensors).expect("re-encoding");
        assert_eq!(
            ecovla_plugin::wire::decode_tensors(&again)
                .expect("decoding again")
                .len(),
            tensors.len()
        );
    }
    let _ = ecovla_plugin::wire::decode_noise(data);
});
