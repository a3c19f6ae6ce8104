//! A folder episode: `episode.json` and `states.jsonl` (split at the first NUL byte), with
//! one camera of two valid frames.
#![no_main]
use libfuzzer_sys::fuzz_target;

const PNG: &[u8] = include_bytes!("../corpus/image/seed-2x2.png");

fuzz_target!(|data: &[u8]| {
    let (meta, states) = match data.iter().position(|&b| b == 0) {
        Some(i) => (&data[..i], Some(&data[i + 1..])),
        None => (data, None),
    };
    let mut files: Vec<(&str, &[u8])> = vec![
        ("episode.json", meta),
        ("third_person/000000.png", PNG),
        ("third_person/000001.png", PNG),
    ];
    if let Some(s) = states {
        files.push(("states.jsonl", s));
    }
    let (_dir, root) = ecovla_fuzz::folder(&files);
    if let Ok(episode) = ecovla_episode::FolderEpisode::open(&root) {
        for t in 0..episode.len().min(4) {
            let _ = episode.frame(t);
        }
    }
});
