//! The documents that cross the plugin boundary as bytes: JSON for structured values, a
//! small binary container for tensors. Floats travel as their IEEE bit patterns (`u32`)
//! so values arrive bit-identical, not re-parsed from decimal text.

use serde::{Deserialize, Serialize};

use ecovla_core::eap::{
    BlockDescriptor, BlockKind, EnergySet, FinalWeightStats, GroupStructure, PruningPattern,
};
use ecovla_core::model::ModelSummary;
use ecovla_core::registry::AdapterInfo;
use ecovla_kernels::tensor::{DType, Tensor};

/// What `describe` returns: the exported adapter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AdapterWire {
    pub name: String,
    pub description: String,
    pub info: AdapterInfo,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SummaryWire {
    pub adapter: String,
    pub description: String,
    pub dims: Vec<(String, usize)>,
    pub prunable_blocks: usize,
    pub prunable_groups: usize,
}

impl From<&ModelSummary> for SummaryWire {
    fn from(s: &ModelSummary) -> Self {
        Self {
            adapter: s.adapter.clone(),
            description: s.description.clone(),
            dims: s.dims.clone(),
            prunable_blocks: s.prunable_blocks,
            prunable_groups: s.prunable_groups,
        }
    }
}

impl From<SummaryWire> for ModelSummary {
    fn from(s: SummaryWire) -> Self {
        Self {
            adapter: s.adapter,
            description: s.description,
            dims: s.dims,
            prunable_blocks: s.prunable_blocks,
            prunable_groups: s.prunable_groups,
        }
    }
}

fn bits(v: &[f32]) -> Vec<u32> {
    v.iter().map(|x| x.to_bits()).collect()
}

fn floats(v: &[u32]) -> Vec<f32> {
    v.iter().map(|&b| f32::from_bits(b)).collect()
}

/// A [`BlockDescriptor`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BlockWire {
    pub layer: usize,
    /// `mlp` or `attn`.
    pub kind: String,
    /// MLP: `channels`; attention: `heads` × `head_dim`.
    pub channels: Option<usize>,
    pub heads: Option<usize>,
    pub head_dim: Option<usize>,
    pub l4_squared_bits: Vec<u32>,
    pub mean_abs_bits: Vec<u32>,
}

impl From<&BlockDescriptor> for BlockWire {
    fn from(b: &BlockDescriptor) -> Self {
        let (channels, heads, head_dim) = match b.structure {
            GroupStructure::Channels { channels } => (Some(channels), None, None),
            GroupStructure::Heads { heads, head_dim } => (None, Some(heads), Some(head_dim)),
        };
        Self {
            layer: b.layer,
            kind: b.kind.name().to_string(),
            channels,
            heads,
            head_dim,
            l4_squared_bits: bits(&b.weight_stats.l4_squared),
            mean_abs_bits: bits(&b.weight_stats.mean_abs),
        }
    }
}

impl TryFrom<BlockWire> for BlockDescriptor {
    type Error = String;

    fn try_from(w: BlockWire) -> Result<Self, String> {
        let structure = match (w.channels, w.heads, w.head_dim) {
            (Some(channels), None, None) => GroupStructure::Channels { channels },
            (None, Some(heads), Some(head_dim)) => GroupStructure::Heads { heads, head_dim },
            _ => {
                return Err(format!(
                    "block layer {}: neither channels nor heads",
                    w.layer
                ))
            }
        };
        let kind = match w.kind.as_str() {
            "mlp" => BlockKind::Mlp,
            "attn" => BlockKind::Attention,
            other => return Err(format!("block layer {}: unknown kind `{other}`", w.layer)),
        };
        let n = structure.channels();
        if w.l4_squared_bits.len() != n || w.mean_abs_bits.len() != n {
            return Err(format!(
                "block layer {}: {n} channels but {} / {} weight statistics",
                w.layer,
                w.l4_squared_bits.len(),
                w.mean_abs_bits.len()
            ));
        }
        Ok(BlockDescriptor {
            layer: w.layer,
            kind,
            structure,
            weight_stats: FinalWeightStats {
                l4_squared: floats(&w.l4_squared_bits),
                mean_abs: floats(&w.mean_abs_bits),
            },
        })
    }
}

/// A [`PruningPattern`]: per block the kept groups, `None` when dense.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PatternWire {
    pub generation: u64,
    pub kept: Vec<Option<Vec<u32>>>,
}

impl From<&PruningPattern> for PatternWire {
    fn from(p: &PruningPattern) -> Self {
        Self {
            generation: p.generation(),
            kept: (0..p.blocks())
                .map(|b| p.kept(b).map(<[u32]>::to_vec))
                .collect(),
        }
    }
}

impl PatternWire {
    /// The pattern over `blocks` (whose structures size its buffers).
    pub fn into_pattern(self, blocks: &[BlockDescriptor]) -> Result<PruningPattern, String> {
        if self.kept.len() != blocks.len() {
            return Err(format!(
                "pattern has {} blocks, the policy {}",
                self.kept.len(),
                blocks.len()
            ));
        }
        let structures: Vec<GroupStructure> = blocks.iter().map(|b| b.structure).collect();
        let mut p = PruningPattern::dense(&structures);
        for (b, kept) in self.kept.iter().enumerate() {
            if let Some(k) = kept {
                let groups = structures[b].groups();
                if k.iter().any(|&g| g as usize >= groups) {
                    return Err(format!("pattern block {b}: group index ≥ {groups}"));
                }
                p.set_kept(b, k);
            }
        }
        p.set_generation(self.generation);
        Ok(p)
    }
}

/// What `calibrate` returns.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EnergiesWire {
    pub frames: usize,
    pub blocks_bits: Vec<Vec<u32>>,
}

impl EnergiesWire {
    pub fn new(e: &EnergySet, frames: usize) -> Self {
        Self {
            frames,
            blocks_bits: (0..e.blocks()).map(|b| bits(e.block(b))).collect(),
        }
    }

    pub fn into_energies(self, blocks: &[BlockDescriptor]) -> Result<(EnergySet, usize), String> {
        let structures: Vec<GroupStructure> = blocks.iter().map(|b| b.structure).collect();
        let mut e = EnergySet::new(&structures);
        if self.blocks_bits.len() != structures.len() {
            return Err(format!(
                "energies for {} blocks, the policy has {}",
                self.blocks_bits.len(),
                structures.len()
            ));
        }
        for (b, v) in self.blocks_bits.iter().enumerate() {
            let dst = e.block_mut(b);
            if dst.len() != v.len() {
                return Err(format!(
                    "energies of block {b}: {} values, expected {}",
                    v.len(),
                    dst.len()
                ));
            }
            for (d, &s) in dst.iter_mut().zip(v) {
                *d = f32::from_bits(s);
            }
        }
        Ok((e, self.frames))
    }
}

#[derive(Serialize, Deserialize)]
struct TensorEntry {
    name: String,
    dtype: String,
    shape: Vec<usize>,
    offset: usize,
    len: usize,
}

const DTYPES: [DType; 10] = [
    DType::F64,
    DType::F32,
    DType::F16,
    DType::BF16,
    DType::I64,
    DType::I32,
    DType::I16,
    DType::I8,
    DType::U8,
    DType::Bool,
];

fn dtype_from(name: &str) -> Option<DType> {
    DTYPES.into_iter().find(|d| d.name() == name)
}

/// Named tensors as `u64 LE header length | JSON header | data`; the header lists name,
/// dtype, shape and the byte range of each tensor in the data, in order. A tensor whose
/// bytes cannot be read on the host is an error naming it.
pub fn encode_tensors(tensors: &[(String, Tensor)]) -> Result<Vec<u8>, String> {
    encode(tensors.iter().map(|(n, t)| (n.as_str(), t)))
}

/// [`encode_tensors`] over borrowed names and tensors.
fn encode<'a>(
    tensors: impl ExactSizeIterator<Item = (&'a str, &'a Tensor)>,
) -> Result<Vec<u8>, String> {
    let mut data = Vec::new();
    let mut entries = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let bytes = t.bytes().map_err(|e| format!("tensor `{name}`: {e}"))?;
        entries.push(TensorEntry {
            name: name.to_string(),
            dtype: t.dtype().name().to_string(),
            shape: t.shape().to_vec(),
            offset: data.len(),
            len: bytes.len(),
        });
        data.extend_from_slice(bytes);
    }
    let header = serde_json::to_vec(&entries).expect("tensor headers serialize");
    let mut out = Vec::with_capacity(8 + header.len() + data.len());
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(&header);
    out.extend_from_slice(&data);
    Ok(out)
}

/// The inverse of [`encode_tensors`].
pub fn decode_tensors(bytes: &[u8]) -> Result<Vec<(String, Tensor)>, String> {
    let n = bytes
        .get(..8)
        .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes")) as usize)
        .ok_or("tensor container shorter than its header length")?;
    let header = bytes
        .get(8..8usize.saturating_add(n))
        .ok_or("tensor container header past the end")?;
    let data = &bytes[8 + n..];
    let entries: Vec<TensorEntry> =
        serde_json::from_slice(header).map_err(|e| format!("tensor header: {e}"))?;
    entries
        .into_iter()
        .map(|e| {
            let dtype = dtype_from(&e.dtype)
                .ok_or_else(|| format!("tensor {}: unknown dtype {}", e.name, e.dtype))?;
            let raw = data
                .get(e.offset..e.offset.saturating_add(e.len))
                .ok_or_else(|| format!("tensor {} past the end of the data", e.name))?;
            let t = Tensor::from_bytes(e.shape, dtype, raw.to_vec())
                .map_err(|err| format!("tensor {}: {err}", e.name))?;
            Ok((e.name, t))
        })
        .collect()
}

/// The name of the one tensor in the container `set_initial_noise` sends.
pub const NOISE_TENSOR: &str = "noise";

/// What `set_initial_noise` sends: a container ([`encode_tensors`]) holding exactly one
/// tensor, `noise` as given (dtype, shape and bytes), named [`NOISE_TENSOR`].
pub fn encode_noise(noise: &Tensor) -> Result<Vec<u8>, String> {
    encode(std::iter::once((NOISE_TENSOR, noise)))
}

/// The inverse of [`encode_noise`]: a container that does not decode, or that holds anything
/// but exactly one tensor named [`NOISE_TENSOR`], is an error saying so.
pub fn decode_noise(bytes: &[u8]) -> Result<Tensor, String> {
    let mut tensors = decode_tensors(bytes).map_err(|e| format!("initial noise container: {e}"))?;
    match tensors.as_slice() {
        [(name, _)] if name == NOISE_TENSOR => Ok(tensors.remove(0).1),
        _ => Err(format!(
            "initial noise container: expected exactly one tensor named `{NOISE_TENSOR}`, found {} [{}]",
            tensors.len(),
            tensors
                .iter()
                .map(|(n, _)| format!("`{n}`"))
                .collect::<Vec<_>>()
                .join(", ")
        )),
    }
}
