//! The restricted pickle reader (`torch.save`'s `data.pkl`) on raw bytes.
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = ecovla_checkpoint::parse_pickle_for_fuzzing(data);
});
