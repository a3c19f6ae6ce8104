//! The checkpoints' JSON: OpenVLA-OFT's, π0.5's and CogACT's `config.json`, and
//! `dataset_statistics.json` (the first byte picks which reader gets the rest).
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Some((&which, rest)) = data.split_first() else {
        return;
    };
    let path = Path::new("config.json");
    match which % 4 {
        0 => {
            if let Ok(cfg) =
                serde_json::from_slice::<ecovla_openvla_oft::config::OpenVlaConfig>(rest)
            {
                let _ = cfg.validate(path);
            }
        }
        1 => {
            if let Ok(v) = serde_json::from_slice::<serde_json::Value>(rest) {
                let _ = ecovla_pi05::config::Pi05Config::from_value(path, &v);
            }
        }
        3 => {
            if let Ok(cfg) = serde_json::from_slice::<ecovla_cogact::config::CogactConfig>(rest) {
                if cfg.validate(path).is_ok() {
                    let _ = cfg.llama(path);
                    let _ = cfg.dit_heads(path, 12, 768);
                    let _ = cfg.dit_heads(path, 2, 30);
                }
            }
        }
        _ => {
            if let Ok(text) = std::str::from_utf8(rest) {
                if let Ok(stats) = ecovla_nn::openvla::DatasetStatistics::parse(text, path) {
                    let _ = stats.select(None);
                }
            }
        }
    }
});
