//! Writers for crafted checkpoint files: hand-built safetensors headers, pickle streams
//! and `torch.save`-shaped zip archives.

#![allow(dead_code)]

use std::io::Write;
use std::path::{Path, PathBuf};

pub fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/checkpoint")
}

/// A safetensors file: the 8-byte length, `header` verbatim, then `data`.
pub fn write_safetensors(path: &Path, header: &str, data: &[u8]) {
    let mut bytes = (header.len() as u64).to_le_bytes().to_vec();
    bytes.extend_from_slice(header.as_bytes());
    bytes.extend_from_slice(data);
    std::fs::write(path, bytes).unwrap();
}

/// A zip laid out like `torch.save` output: `<archive>/<name>` records, stored.
pub fn write_torch_zip(path: &Path, archive: &str, records: &[(&str, &[u8])]) {
    let mut out = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let options =
        zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, data) in records {
        out.start_file(format!("{archive}/{name}"), options)
            .unwrap();
        out.write_all(data).unwrap();
    }
    out.finish().unwrap();
}

/// The records of an existing `.pt` file, names without the archive folder.
pub fn read_torch_zip(path: &Path) -> Vec<(String, Vec<u8>)> {
    use std::io::Read;
    let mut archive = zip::ZipArchive::new(std::fs::File::open(path).unwrap()).unwrap();
    (0..archive.len())
        .map(|i| {
            let mut entry = archive.by_index(i).unwrap();
            let name = entry.name().unwrap().to_string();
            let (_, rest) = name.split_once('/').unwrap();
            let rest = rest.to_string();
            let mut data = Vec::new();
            entry.read_to_end(&mut data).unwrap();
            (rest, data)
        })
        .collect()
}

/// A pickle stream built opcode by opcode (protocol 2, as torch.save writes it).
#[derive(Default)]
pub struct PickleWriter(pub Vec<u8>);

impl PickleWriter {
    pub fn new() -> Self {
        Self(vec![0x80, 2])
    }

    pub fn op(&mut self, op: u8) -> &mut Self {
        self.0.push(op);
        self
    }

    pub fn str(&mut self, s: &str) -> &mut Self {
        self.0.push(b'X');
        self.0.extend((s.len() as u32).to_le_bytes());
        self.0.extend(s.as_bytes());
        self
    }

    pub fn int(&mut self, v: u8) -> &mut Self {
        self.0.extend([b'K', v]);
        self
    }

    pub fn global(&mut self, module: &str, name: &str) -> &mut Self {
        self.0.push(b'c');
        self.0.extend(format!("{module}\n{name}\n").as_bytes());
        self
    }

    /// A tuple of small ints.
    pub fn ints(&mut self, values: &[u8]) -> &mut Self {
        self.op(b'(');
        for &v in values {
            self.int(v);
        }
        self.op(b't')
    }

    /// `_rebuild_tensor_v2(storage(key, numel), offset, size, stride, False, OrderedDict())`.
    pub fn tensor(
        &mut self,
        storage_type: &str,
        key: &str,
        numel: u8,
        offset: u8,
        size: &[u8],
        stride: &[u8],
    ) -> &mut Self {
        self.global("torch._utils", "_rebuild_tensor_v2").op(b'(');
        self.op(b'(').str("storage").global("torch", storage_type);
        self.str(key).str("cpu").int(numel).op(b't').op(b'Q');
        self.int(offset).ints(size).ints(stride).op(0x89);
        self.global("collections", "OrderedDict").op(b')').op(b'R');
        self.op(b't').op(b'R')
    }

    /// `{name: tensor}` around one tensor, then STOP.
    pub fn state_dict_with_one_tensor(
        storage_type: &str,
        numel: u8,
        offset: u8,
        size: &[u8],
        stride: &[u8],
    ) -> Vec<u8> {
        let mut p = PickleWriter::new();
        p.op(b'}').str("w");
        p.tensor(storage_type, "0", numel, offset, size, stride);
        p.op(b's').op(b'.');
        p.0
    }
}

/// A tiny deterministic generator (xorshift64*), so the tests need no RNG crate.
pub struct Rng(pub u64);

impl Rng {
    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}
