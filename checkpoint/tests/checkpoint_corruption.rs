//! Randomized corruption: flipped, overwritten and truncated bytes of real fixture files
//! must give `Ok` or `Err`, never a panic. Loaded tensors are read in full, so any range
//! the loaders hand out is exercised too.

mod checkpoint_support;

use std::path::Path;

use checkpoint_support::{fixtures, read_torch_zip, write_torch_zip, Rng};
use ecovla_checkpoint::Checkpoint;

fn mutate(rng: &mut Rng, original: &[u8], protect_prefix: usize) -> Vec<u8> {
    let mut bytes = original.to_vec();
    let span = bytes.len().saturating_sub(protect_prefix).max(1);
    match rng.below(4) {
        0 => {
            for _ in 0..1 + rng.below(4) {
                let i = protect_prefix + rng.below(span);
                if let Some(b) = bytes.get_mut(i) {
                    *b ^= 1 << rng.below(8);
                }
            }
        }
        1 => {
            let i = protect_prefix + rng.below(span);
            if let Some(b) = bytes.get_mut(i) {
                *b = [0x00, 0xff, 0x7f, 0x80][rng.below(4)];
            }
        }
        2 => {
            let start = rng.below(bytes.len());
            let end = (start + 1 + rng.below(16)).min(bytes.len());
            for b in &mut bytes[start..end] {
                *b = rng.next() as u8;
            }
        }
        _ => bytes.truncate(rng.below(bytes.len())),
    }
    bytes
}

fn load_and_touch(path: &Path) {
    if let Ok(ckpt) = Checkpoint::open(path) {
        for (_, tensor) in ckpt.iter() {
            let values = tensor.to_f32_vec().unwrap();
            assert_eq!(values.len(), tensor.numel());
            if let Ok(view) = tensor.weight_view() {
                assert_eq!(view.len(), tensor.numel());
            }
        }
    }
}

#[test]
fn corrupted_whole_files_never_panic() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Rng(0x9e37_79b9_7f4a_7c15);
    for (fixture, ext) in [
        ("nested_state.pt", "pt"),
        ("action_head--10_checkpoint.pt", "pt"),
        ("single/model.safetensors", "safetensors"),
        ("sharded/model-00001-of-00002.safetensors", "safetensors"),
    ] {
        let original = std::fs::read(fixtures().join(fixture)).unwrap();
        let path = dir.path().join(format!("corrupt.{ext}"));
        for _ in 0..300 {
            std::fs::write(&path, mutate(&mut rng, &original, 0)).unwrap();
            load_and_touch(&path);
        }
    }
}

#[test]
fn corrupted_pickles_in_valid_archives_never_panic() {
    // The zip CRC would catch most byte flips in a whole-file test before the pickle is
    // read, so the pickle is mutated and re-archived with a correct CRC.
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Rng(0x2545_f491_4f6c_dd1d);
    for fixture in ["nested_state.pt", "proprio_projector--10_checkpoint.pt"] {
        let records = read_torch_zip(&fixtures().join(fixture));
        let pickle = &records.iter().find(|(n, _)| n == "data.pkl").unwrap().1;
        let path = dir.path().join("corrupt.pt");
        for _ in 0..500 {
            // Keep PROTO so the stream is at least recognisably a pickle.
            let bad = mutate(&mut rng, pickle, 2);
            let refs: Vec<(&str, &[u8])> = records
                .iter()
                .map(|(n, d)| {
                    let data = if n == "data.pkl" { &bad[..] } else { &d[..] };
                    (n.as_str(), data)
                })
                .collect();
            write_torch_zip(&path, "corrupt", &refs);
            load_and_touch(&path);
        }
    }
}
