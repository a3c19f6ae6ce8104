//! `ecovla bench kernels`: GEMM and fused gated-MLP kernels on the shapes of a Llama-2
//! block at 605 tokens (and of a smaller block), dense and with kept channels, with f32 and
//! bf16 weights, and with weights packed once (`packed`, what never-pruned layers use);
//! attention on the shapes of π0.5's prefix and expert (MQA, head_dim 256) and of
//! Llama-2 (MHA, 32 × 128), dense and with pruned query heads.
//!
//! Cases are timed in groups (all the cases of one op and shape: dense and sparse, f32 and
//! bf16), round-robin: one run of each case in turn, `--runs` times, after a warm-up, so
//! that the ratios between a case and its baseline are measured under the same load. The
//! median is reported (and the minimum in the JSON). GFLOPS
//! count only the FLOPs the kept channels need (`2·m·k·n` over the kept dimension).
//! `gated_mlp` is the fused gate+up+activation+product (`k` = hidden, `n` = intermediate,
//! `2·(2·m·k·n')` FLOPs); it does **not** include the down projection, which is the
//! `k = intermediate → n = hidden` GEMM case.
//!
//! Attention cases: `m` queries, `k` = head_dim, `n` keys, `layout` names the shape
//! (heads : kv heads), `kept` the query heads kept; GFLOPS count `4·m·n·k` per kept head.
//!
//! Weight layouts: `rows` sparsity uses the nn.Linear `N × K` layout with kept output rows;
//! `cols` sparsity uses the transposed `K × N` storage with kept input channels (X holds
//! only those channels). A dense case is measured for each layout so that every sparse
//! case has its dense baseline in the same run.
//!
//! `--device wgpu` runs the same cases (but `packed`) through the device ops on a GPU
//! ([`gpu`]), with the adapter in the report.
//!
//! `--compare numpy` times numpy/OpenBLAS on each dense f32 GEMM shape in a child process
//! right after ecovla's own cases of that shape ([`crate::numpy_reference`]) and prints
//! `ecovla / numpy` in the relative column.

use std::collections::HashMap;
use std::io::IsTerminal;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{Context, Result};
use ecovla_kernels::cpu::attention::{attention, AttentionParams, HeadLayout, KvHeads, Mask};
use ecovla_kernels::cpu::{
    gated_mlp, gemm, gemm_packed, transpose, Cpu, GateActivation, OwnedMat, PackedWeight,
    WeightOperand,
};
use ecovla_kernels::{FloatDType as DType, Isa, MatRef, WeightView};
use serde::Serialize;

use crate::numpy_reference::{NumpyFigure, NumpyReference};

mod gpu;

#[derive(clap::Args, Debug)]
pub struct BenchKernelsArgs {
    /// write results as JSON
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// timed runs per case (the median is reported)
    #[arg(long, default_value_t = 7)]
    pub runs: usize,
    /// worker threads (default: ECOVLA_THREADS, else one per logical CPU)
    #[arg(long)]
    pub threads: Option<usize>,
    /// the CPU kernels' instruction set instead of the best this CPU has: `avx2` measures
    /// the AVX2 kernels on an AVX-512 machine (and pins `--compare numpy`'s OpenBLAS to its
    /// AVX2 kernel, Haswell); `avx512f`, `portable`
    #[arg(long, value_parser = parse_isa)]
    pub isa: Option<Isa>,
    /// small shapes only (a smoke test)
    #[arg(long)]
    pub quick: bool,
    /// only cases whose name contains this substring (e.g. `gated_mlp`, `bf16`, `k4096`)
    #[arg(long)]
    pub filter: Option<String>,
    /// tokens (rows of X) of the GEMM and gated-MLP cases instead of 605 (37 with --quick):
    /// e.g. 50 for π0.5's expert, or a FastV-shortened sequence
    #[arg(long, value_parser = clap::value_parser!(u64).range(1..))]
    pub m: Option<u64>,
    /// a Llama-style block `HIDDEN x INTERMEDIATE` (e.g. `512x1376`, OpenVLA-OFT-mini's
    /// LLM), repeatable, instead of the Llama-2-7B and 1024 × 2816 blocks: its q/o, up and
    /// down GEMMs and its gated MLP
    #[arg(long = "block", value_parser = parse_block)]
    pub blocks: Vec<(usize, usize)>,
    /// an attention shape `SQxSKxHEADSxKV_HEADSxHEAD_DIM` (e.g. `257x257x4x4x32`, a
    /// 128-wide ViT), repeatable, instead of the π0.5 and Llama-2 shapes
    #[arg(long = "attention", value_parser = parse_attention)]
    pub attention: Vec<[usize; 5]>,
    /// where the kernels run: `cpu`, or `wgpu` (a GPU through Vulkan, Metal or DX12)
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: BenchDevice,
    /// with `--device wgpu`: only adapters whose name contains this (see `ecovla devices`)
    #[arg(long)]
    pub adapter: Option<String>,
    /// also time each dense f32 GEMM shape with this reference, alternating shape by shape
    #[arg(long, value_enum)]
    pub compare: Option<Reference>,
    /// the Python that runs the numpy reference (with numpy; threadpoolctl to name the BLAS)
    #[arg(long, default_value = "python3")]
    pub python: PathBuf,
    /// the numpy reference script
    #[arg(long, default_value = crate::numpy_reference::DEFAULT_SCRIPT)]
    pub numpy_script: PathBuf,
}

/// An instruction set by name (`avx512f`, `avx2`, `portable`).
fn parse_isa(s: &str) -> Result<Isa, String> {
    Isa::from_name(s).ok_or_else(|| {
        format!(
            "`{s}` is not an instruction set: expected {}",
            Isa::ALL.map(Isa::name).join(", ")
        )
    })
}

/// The OpenBLAS kernel that uses the instruction set `isa` forces (`None`: OpenBLAS picks
/// the best its CPU has, as it does when ecovla picks too).
fn openblas_coretype(isa: Option<Isa>) -> Option<&'static str> {
    match isa {
        Some(Isa::Avx2Fma) => Some("Haswell"),
        Some(Isa::Avx512F | Isa::Portable) | None => None,
    }
}

/// `HIDDEN x INTERMEDIATE`, both positive.
fn parse_block(s: &str) -> Result<(usize, usize), String> {
    let bad = || format!("`{s}`: expected HIDDENxINTERMEDIATE with positive sizes, e.g. 512x1376");
    let (h, i) = s.split_once(['x', 'X', '×']).ok_or_else(bad)?;
    match (h.trim().parse::<usize>(), i.trim().parse::<usize>()) {
        (Ok(h), Ok(i)) if h > 0 && i > 0 => Ok((h, i)),
        _ => Err(bad()),
    }
}

/// `SQxSKxHEADSxKV_HEADSxHEAD_DIM`, all positive, the query heads a multiple of the K/V
/// heads.
fn parse_attention(s: &str) -> Result<[usize; 5], String> {
    let bad = |why: &str| {
        format!("`{s}`: expected SQxSKxHEADSxKV_HEADSxHEAD_DIM, e.g. 257x257x4x4x32 ({why})")
    };
    let parts: Vec<&str> = s.split(['x', 'X', '×']).collect();
    let dims: Vec<usize> = parts
        .iter()
        .map(|p| p.trim().parse::<usize>().ok().filter(|&v| v > 0))
        .collect::<Option<_>>()
        .ok_or_else(|| bad("positive integers"))?;
    let dims: [usize; 5] = dims.try_into().map_err(|_| bad("five sizes"))?;
    if !dims[2].is_multiple_of(dims[3]) {
        return Err(bad("the query heads must be a multiple of the K/V heads"));
    }
    Ok(dims)
}

/// `--device`.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum BenchDevice {
    Cpu,
    Wgpu,
}

/// The CPU contexts of a run, on one thread pool: f32 compute, and bf16 compute where the
/// CPU has it.
struct CpuContexts {
    f32: Cpu,
    bf16: Option<Cpu>,
}

impl CpuContexts {
    /// On `isa` (`None`: the best this CPU has); an error naming the missing features when
    /// the CPU cannot run it. bf16 compute runs on the AVX-512 kernels only.
    fn new(threads: Option<usize>, isa: Option<Isa>) -> Result<Self> {
        let f32 = Cpu::open(isa, threads).context("--isa")?;
        let bf16 = f32.with_compute(ecovla_kernels::Compute::Bf16).ok();
        Ok(Self { f32, bf16 })
    }
}

/// What the cases run on: the CPU kernels directly, or the device ops of a GPU.
enum Target<'a> {
    Cpu(&'a CpuContexts),
    Gpu(ecovla_kernels::Device),
}

/// A library to compare against.
#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reference {
    /// numpy's matmul (OpenBLAS in the PyPI wheels)
    Numpy,
}

#[derive(Serialize, Debug, Clone)]
struct Case {
    op: &'static str,
    /// `row_major` (N × K) or `transposed` (K × N).
    layout: &'static str,
    m: usize,
    k: usize,
    n: usize,
    weight_dtype: &'static str,
    /// The precision the kernel multiplies in: `f32`, or `bf16` (`[model] compute`).
    compute: &'static str,
    sparsity: &'static str,
    ratio: f64,
    /// Size of the kept dimension (`n` for rows, `k` for cols).
    kept: usize,
    median_s: f64,
    min_s: f64,
    gflops: f64,
    runs: usize,
    /// `--compare numpy`: the same shape in numpy, timed right after.
    #[serde(skip_serializing_if = "Option::is_none")]
    numpy: Option<NumpyFigure>,
}

impl Case {
    /// A dense f32 GEMM in the nn.Linear layout: what numpy's `X @ W.T` computes.
    fn has_numpy_twin(&self) -> bool {
        (
            self.op,
            self.layout,
            self.sparsity,
            self.weight_dtype,
            self.compute,
        ) == ("gemm", "row_major", "none", "f32", "f32")
    }

    fn name(&self) -> String {
        format!(
            "{} {} m{} k{} n{} {}{} {}{}",
            self.op,
            self.layout,
            self.m,
            self.k,
            self.n,
            self.weight_dtype,
            if self.compute == "f32" {
                ""
            } else {
                " bf16-compute"
            },
            self.sparsity,
            if self.ratio > 0.0 {
                format!(" r{}", self.ratio)
            } else {
                String::new()
            }
        )
    }
}

#[derive(Serialize, Debug)]
struct Report {
    /// `cpu`, or `wgpu (<adapter>, <backend>)`.
    device: String,
    /// The GPU adapter, with `--device wgpu`.
    #[serde(skip_serializing_if = "Option::is_none")]
    gpu: Option<ecovla_kernels::wgpu::AdapterEntry>,
    threads: usize,
    isa: String,
    /// The machine (`ecovla devices`' CPU entry), so a figure names where it came from.
    cpu: crate::devices::CpuEntry,
    cases: Vec<Case>,
}

/// The shapes: `m` tokens and `(hidden, intermediate)` blocks; attention shapes.
struct Shapes {
    m: usize,
    blocks: Vec<(usize, usize)>,
    attention: Vec<AttentionShape>,
}

/// One attention call: `sq` queries over `sk` keys, `heads : kv_heads` of `head_dim`.
struct AttentionShape {
    name: &'static str,
    sq: usize,
    sk: usize,
    heads: usize,
    kv_heads: usize,
    head_dim: usize,
}

fn shapes(quick: bool) -> Shapes {
    let attn = |name, sq, sk, heads, kv_heads, head_dim| AttentionShape {
        name,
        sq,
        sk,
        heads,
        kv_heads,
        head_dim,
    };
    if quick {
        Shapes {
            m: 37,
            blocks: vec![(64, 96)],
            attention: vec![
                attn("mqa4:1", 37, 45, 4, 1, 16),
                attn("mha2", 21, 21, 2, 2, 8),
            ],
        }
    } else {
        Shapes {
            m: 605,
            blocks: vec![(4096, 11008), (1024, 2816)],
            // π0.5: 3 cameras × 256 + a 48-token prompt; the expert's 50 actions after it.
            attention: vec![
                attn("pi05-prefix8:1", 816, 816, 8, 1, 256),
                attn("pi05-expert8:1", 50, 866, 8, 1, 256),
                attn("llama2-32", 605, 605, 32, 32, 128),
            ],
        }
    }
}

/// The shapes with the command line's `--m`, `--block`s and `--attention` shapes applied.
fn shapes_for(args: &BenchKernelsArgs) -> Shapes {
    let mut sh = shapes(args.quick);
    if let Some(m) = args.m {
        sh.m = m as usize;
    }
    if !args.blocks.is_empty() {
        sh.blocks.clone_from(&args.blocks);
    }
    if !args.attention.is_empty() {
        sh.attention = args
            .attention
            .iter()
            .map(|&[sq, sk, heads, kv_heads, head_dim]| AttentionShape {
                // The shape's name is its layout column; a command line's few shapes are
                // leaked once, for the process, to sit beside the built-in `&'static` ones.
                name: Box::leak(format!("{heads}:{kv_heads}x{head_dim}").into_boxed_str()),
                sq,
                sk,
                heads,
                kv_heads,
                head_dim,
            })
            .collect();
    }
    sh
}

const RATIOS: [f64; 2] = [0.25, 0.4];
const DTYPES: [DType; 2] = [DType::F32, DType::BF16];

fn dtype_name(d: DType) -> &'static str {
    match d {
        DType::F32 => "f32",
        DType::BF16 => "bf16",
        DType::F16 => "f16",
    }
}

/// Deterministic values in [-1, 1) (xorshift), fast enough for 45 M weights.
fn fill_random(n: usize, seed: u64) -> Vec<f32> {
    let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    (0..n)
        .map(|_| {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

/// A realistic pruning pattern: a sorted, scattered random subset of `0..n` keeping
/// `round((1 − ratio)·n)` indices (a partial Fisher–Yates shuffle, then sorted).
fn kept_indices(n: usize, ratio: f64, seed: u64) -> Vec<u32> {
    let keep = ((1.0 - ratio) * n as f64).round() as usize;
    let mut all: Vec<u32> = (0..n as u32).collect();
    let mut s = seed.wrapping_mul(0xD1B5_4A32_D192_ED03) | 1;
    for i in 0..keep {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        let j = i + (s % (n - i) as u64) as usize;
        all.swap(i, j);
    }
    let mut kept = all[..keep].to_vec();
    kept.sort_unstable();
    kept
}

/// Weight bytes in `dtype` (bf16 rounded from f32).
fn encode(v: &[f32], dtype: DType) -> Vec<u8> {
    match dtype {
        DType::F32 => v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        DType::BF16 => v
            .iter()
            .flat_map(|&x| f32_to_bf16_bits(x).to_le_bytes())
            .collect(),
        DType::F16 => unreachable!("the benchmark measures f32 and bf16 weights"),
    }
}

/// f32 → bf16 bits, round to nearest even (NaN-free inputs).
fn f32_to_bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    ((b + 0x7FFF + ((b >> 16) & 1)) >> 16) as u16
}

fn mat(bytes: &[u8], dtype: DType, rows: usize, cols: usize) -> Result<MatRef<'_>> {
    Ok(MatRef::new(WeightView::new(bytes, dtype)?, rows, cols)?)
}

/// Median of sorted timings.
fn median(t: &[f64]) -> f64 {
    let n = t.len();
    if n % 2 == 1 {
        t[n / 2]
    } else {
        0.5 * (t[n / 2 - 1] + t[n / 2])
    }
}

/// One planned case before it is timed.
struct Plan {
    case: Case,
    block: usize,
}

/// The cases of a run; `bf16_compute`: also the bf16-weight GEMMs and gated MLPs
/// multiplying in bf16 (where the CPU has AVX-512-BF16), beside their f32-compute twins.
fn plan(args: &BenchKernelsArgs, sh: &Shapes, bf16_compute: bool) -> Vec<Plan> {
    let mut out = Vec::new();
    let mut push = |block: usize, case: Case| {
        if args
            .filter
            .as_deref()
            .is_none_or(|f| case.name().contains(f))
        {
            out.push(Plan { case, block });
        }
    };
    let base = |op, layout, k, n, dtype, sparsity, ratio, kept| Case {
        op,
        layout,
        m: sh.m,
        k,
        n,
        weight_dtype: dtype_name(dtype),
        compute: "f32",
        sparsity,
        ratio,
        kept,
        median_s: 0.0,
        min_s: 0.0,
        gflops: 0.0,
        runs: args.runs.max(1),
        numpy: None,
    };
    // (weight dtype, compute) of the GEMM and gated-MLP cases: both dtypes in f32, then
    // the bf16 weights once more multiplied in bf16.
    let variants: Vec<(DType, &'static str)> = DTYPES
        .iter()
        .map(|&d| (d, "f32"))
        .chain(bf16_compute.then_some((DType::BF16, "bf16")))
        .collect();
    for (bi, &(h, i)) in sh.blocks.iter().enumerate() {
        for (k, n) in [(h, h), (h, i), (i, h)] {
            for &(dtype, compute) in &variants {
                let gemm_case = |layout, sparsity, ratio, kept| Case {
                    compute,
                    ..base("gemm", layout, k, n, dtype, sparsity, ratio, kept)
                };
                push(bi, gemm_case("row_major", "none", 0.0, n));
                for r in RATIOS {
                    push(
                        bi,
                        gemm_case("row_major", "rows", r, kept_indices(n, r, 0).len()),
                    );
                }
                push(bi, gemm_case("packed", "none", 0.0, n));
                push(bi, gemm_case("transposed", "none", 0.0, k));
                for r in RATIOS {
                    push(
                        bi,
                        gemm_case("transposed", "cols", r, kept_indices(k, r, 0).len()),
                    );
                }
            }
        }
        for &(dtype, compute) in &variants {
            let gated_case = |sparsity, ratio, kept| Case {
                compute,
                ..base("gated_mlp", "row_major", h, i, dtype, sparsity, ratio, kept)
            };
            push(bi, gated_case("none", 0.0, i));
            for r in RATIOS {
                push(bi, gated_case("rows", r, kept_indices(i, r, 0).len()));
            }
        }
    }
    for (ai, a) in sh.attention.iter().enumerate() {
        let bi = sh.blocks.len() + ai;
        let case = |sparsity, ratio, kept| Case {
            m: a.sq,
            ..base(
                "attention",
                a.name,
                a.head_dim,
                a.sk,
                DType::F32,
                sparsity,
                ratio,
                kept,
            )
        };
        push(bi, case("none", 0.0, a.heads));
        for r in RATIOS {
            push(bi, case("heads", r, kept_indices(a.heads, r, 0).len()));
        }
    }
    out
}

/// A prepared case: one call of the kernel on its own buffers.
type Runner<'a> = Box<dyn FnMut() -> Result<()> + Send + 'a>;

/// Weights shared by the cases of one group (dense and sparse cases read the same ones).
#[derive(Default)]
struct WeightCache {
    row_major: HashMap<(&'static str, u64), Arc<Vec<u8>>>,
    transposed: HashMap<&'static str, Arc<OwnedMat>>,
}

impl WeightCache {
    fn row_major(&mut self, dtype: DType, rows: usize, cols: usize, seed: u64) -> Arc<Vec<u8>> {
        self.row_major
            .entry((dtype_name(dtype), seed))
            .or_insert_with(|| Arc::new(encode(&fill_random(rows * cols, seed), dtype)))
            .clone()
    }

    fn transposed(&mut self, dtype: DType, n: usize, k: usize, seed: u64) -> Result<Arc<OwnedMat>> {
        if let Some(t) = self.transposed.get(dtype_name(dtype)) {
            return Ok(t.clone());
        }
        let w = self.row_major(dtype, n, k, seed);
        let t = Arc::new(transpose(mat(&w, dtype, n, k)?)?);
        self.transposed.insert(dtype_name(dtype), t.clone());
        Ok(t)
    }
}

/// Builds the buffers of one case and returns a closure that runs it once.
fn prepare<'a>(
    cpus: &'a CpuContexts,
    case: &Case,
    sh: &Shapes,
    cache: &mut WeightCache,
) -> Result<Runner<'a>> {
    let cpu = match case.compute {
        "bf16" => cpus
            .bf16
            .as_ref()
            .context("a bf16-compute case on a CPU without AVX-512-BF16")?,
        _ => &cpus.f32,
    };
    let (m, k, n) = (case.m, case.k, case.n);
    let dtype = if case.weight_dtype == "bf16" {
        DType::BF16
    } else {
        DType::F32
    };
    let seed = (k * 31 + n) as u64;
    let sparse = case.sparsity != "none";
    Ok(match (case.op, case.layout) {
        ("gemm", "row_major") => {
            let w = cache.row_major(dtype, n, k, seed);
            let idx = kept_indices(n, case.ratio, 0);
            let x = fill_random(m * k, 1);
            let mut y = vec![0.0; m * idx.len()];
            Box::new(move || {
                let op = WeightOperand::RowMajor {
                    w: mat(&w, dtype, n, k)?,
                    kept_rows: sparse.then_some(&idx[..]),
                };
                Ok(gemm(cpu, &x, m, op, None, &mut y)?)
            })
        }
        ("gemm", "packed") => {
            let w = cache.row_major(dtype, n, k, seed);
            let packed = PackedWeight::pack(cpu, WeightOperand::row_major(mat(&w, dtype, n, k)?))?;
            let x = fill_random(m * k, 1);
            let mut y = vec![0.0; m * n];
            Box::new(move || Ok(gemm_packed(cpu, &x, m, &packed, None, &mut y)?))
        }
        ("attention", name) => {
            let a = sh
                .attention
                .iter()
                .find(|a| a.name == name)
                .context("an attention shape of this run")?;
            let kept = kept_indices(a.heads, case.ratio, 0);
            let q_heads = if sparse { kept.len() } else { a.heads };
            // Pruned MHA drops the heads' k/v rows too; GQA/MQA keep every kv head.
            let mha_pruned = sparse && a.heads == a.kv_heads;
            let kv_heads = if mha_pruned { q_heads } else { a.kv_heads };
            let d = a.head_dim;
            let q = fill_random(a.sq * q_heads * d, 1);
            let kk = fill_random(a.sk * kv_heads * d, 2);
            let v = fill_random(a.sk * kv_heads * d, 3);
            let mut out = vec![0.0; a.sq * q_heads * d];
            let (heads, n_kv, sq, sk) = (a.heads, a.kv_heads, a.sq, a.sk);
            Box::new(move || {
                let layout = HeadLayout {
                    n_q_heads: heads,
                    n_kv_heads: n_kv,
                    head_dim: d,
                    q_heads: sparse.then_some(&kept[..]),
                    kv: if mha_pruned {
                        KvHeads::SameAsQuery
                    } else {
                        KvHeads::All
                    },
                };
                let p = AttentionParams::new(layout, Mask::Full);
                Ok(attention(
                    cpu, &p, &q, &kk, &v, sq, sk, &mut out, None, None,
                )?)
            })
        }
        ("gemm", _) => {
            let wt = cache.transposed(dtype, n, k, seed)?;
            let idx = kept_indices(k, case.ratio, 0);
            let x = fill_random(m * idx.len(), 1);
            let mut y = vec![0.0; m * n];
            Box::new(move || {
                let op = WeightOperand::Transposed {
                    wt: wt.as_mat(),
                    kept_cols: sparse.then_some(&idx[..]),
                };
                Ok(gemm(cpu, &x, m, op, None, &mut y)?)
            })
        }
        _ => {
            let g = cache.row_major(dtype, n, k, seed);
            let u = cache.row_major(dtype, n, k, seed + 1);
            let idx = kept_indices(n, case.ratio, 0);
            let x = fill_random(m * k, 1);
            let mut h = vec![0.0; m * idx.len()];
            Box::new(move || {
                let (g, u) = (mat(&g, dtype, n, k)?, mat(&u, dtype, n, k)?);
                let kept = sparse.then_some(&idx[..]);
                let act = GateActivation::Silu;
                Ok(gated_mlp(cpu, &x, m, g, u, kept, act, &mut h, None)?)
            })
        }
    })
}

/// Times a group of cases round-robin (one run of each, `runs` times, after a warm-up),
/// so that a sparse case and its dense baseline see the same machine load.
fn run_group(target: &Target<'_>, cases: &mut [Case], sh: &Shapes, runs: usize) -> Result<()> {
    let mut cache = WeightCache::default();
    let mut runners = Vec::with_capacity(cases.len());
    for c in cases.iter() {
        let r = match target {
            Target::Cpu(cpus) => prepare(cpus, c, sh, &mut cache),
            Target::Gpu(device) => gpu::prepare(device, c, sh),
        }
        .with_context(|| format!("case {}", c.name()))?;
        runners.push(r);
    }
    drop(cache);
    let mut time_all = || -> Result<Vec<Vec<f64>>> {
        for r in runners.iter_mut() {
            r()?;
        }
        let mut times = vec![Vec::with_capacity(runs); runners.len()];
        for _ in 0..runs.max(1) {
            for (r, t) in runners.iter_mut().zip(&mut times) {
                let start = Instant::now();
                r()?;
                t.push(start.elapsed().as_secs_f64());
            }
        }
        Ok(times)
    };
    // On the calling thread, which takes part in each kernel's work, as the engine's stages
    // do (`Device::install`).
    let mut times = time_all()?;
    for (case, t) in cases.iter_mut().zip(&mut times) {
        t.sort_by(f64::total_cmp);
        let (m, k, n) = (case.m, case.k, case.n);
        // Only the kept dimension counts: rows shrink n, cols shrink k.
        let (k_eff, n_eff) = match case.sparsity {
            "rows" => (k, case.kept),
            "cols" => (case.kept, n),
            _ => (k, n),
        };
        let flops = match case.op {
            // q·kᵀ and p·v for every kept head.
            "attention" => 4.0 * (m * k * n * case.kept) as f64,
            "gated_mlp" => 2.0 * 2.0 * (m * k_eff * n_eff) as f64,
            _ => 2.0 * (m * k_eff * n_eff) as f64,
        };
        case.median_s = median(t);
        case.min_s = t[0];
        case.gflops = flops / case.median_s / 1e9;
    }
    Ok(())
}

/// The time of `c` relative to its baseline in `done`: the dense case of the same op,
/// layout, shape and dtype for sparse cases; the f32 case for dense bf16 cases. Shown as
/// the ratio of medians and, after `/`, of minima (the less load-sensitive estimate on a
/// shared machine), next to the target.
fn relative(c: &Case, done: &[Case]) -> String {
    let same = |o: &&Case| {
        o.op == c.op && o.layout == c.layout && o.k == c.k && o.n == c.n && o.compute == c.compute
    };
    if let Some(np) = &c.numpy {
        return format!(
            "{:.3}× numpy ({:.1} GFLOPS, ≥1.000)",
            c.gflops / np.gflops,
            np.gflops
        );
    }
    let (base, what, target) = if c.layout == "packed" {
        let b = done.iter().find(|o| {
            o.op == c.op
                && o.layout == "row_major"
                && (o.k, o.n) == (c.k, c.n)
                && o.sparsity == "none"
                && o.weight_dtype == c.weight_dtype
                && o.compute == c.compute
        });
        (b, "per-call packing", Some(1.0))
    } else if c.sparsity != "none" {
        let b = done
            .iter()
            .filter(same)
            .find(|o| o.sparsity == "none" && o.weight_dtype == c.weight_dtype);
        (b, "dense", Some(1.08 * (1.0 - c.ratio)))
    } else if c.compute == "bf16" {
        // Its twin multiplying in f32 on the same bf16 weights; no target is set (the
        // instruction's own bound is 0.5: twice the multiply-adds of an f32 FMA).
        let b = done.iter().find(|o| {
            (
                o.op,
                o.layout,
                o.k,
                o.n,
                o.sparsity,
                o.weight_dtype,
                o.compute,
            ) == (c.op, c.layout, c.k, c.n, "none", c.weight_dtype, "f32")
        });
        (b, "f32 compute", None)
    } else if c.weight_dtype == "bf16" {
        let b = done
            .iter()
            .filter(same)
            .find(|o| o.sparsity == "none" && o.weight_dtype == "f32");
        (b, "f32", Some(1.15))
    } else {
        (None, "", None)
    };
    let target = target.map_or(String::new(), |t: f64| format!(" (≤{t:.3})"));
    match base {
        Some(b) => format!(
            "{:.3}/{:.3}× {what}{target}",
            c.median_s / b.median_s,
            c.min_s / b.min_s
        ),
        None => String::new(),
    }
}

fn row(c: &Case, rel: &str) -> String {
    format!(
        "{:<9} {:<10} {:>4} {:>6} {:>6} {:<5} {:<4} {:<5} {:>4} {:>10.2} {:>8.1}  {}",
        c.op,
        c.layout,
        c.m,
        c.k,
        c.n,
        c.weight_dtype,
        c.compute,
        c.sparsity,
        c.ratio,
        c.median_s * 1e3,
        c.gflops,
        rel
    )
}

pub fn run(args: &BenchKernelsArgs) -> Result<()> {
    let cpus = CpuContexts::new(args.threads, args.isa)?;
    let cpu = &cpus.f32;
    let sh = shapes_for(args);
    let bf16_compute = args.device == BenchDevice::Cpu && cpus.bf16.is_some();
    let mut plans = plan(args, &sh, bf16_compute);
    let info = ecovla_kernels::cpu::CpuInfo::detect();
    let target = match args.device {
        BenchDevice::Cpu => Target::Cpu(&cpus),
        BenchDevice::Wgpu => {
            let device = ecovla_kernels::Device::wgpu(&ecovla_kernels::wgpu::AdapterRequest {
                name_contains: args.adapter.clone(),
                ..Default::default()
            })
            .context("--device wgpu")?;
            // The GPU kernels read the stored layout; there is nothing to pack.
            plans.retain(|p| p.case.layout != "packed");
            Target::Gpu(device)
        }
    };
    let device_name = match &target {
        Target::Cpu(_) => "cpu".to_string(),
        Target::Gpu(d) => d.describe(),
    };
    println!(
        "ecovla bench kernels on {device_name}: {} threads, isa {}, {} cases, median of {} runs\ncpu: {}",
        cpu.threads(),
        cpu.isa(),
        plans.len(),
        args.runs.max(1),
        info.summary()
    );
    let header = format!(
        "{:<9} {:<10} {:>4} {:>6} {:>6} {:<5} {:<4} {:<5} {:>4} {:>10} {:>8}  relative: median/min",
        "op", "layout", "m", "k", "n", "dtype", "mul", "kept", "r", "median ms", "GFLOPS"
    );
    let bar = std::io::stdout().is_terminal().then(|| {
        let pb = indicatif::ProgressBar::new(plans.len() as u64);
        pb.set_style(
            indicatif::ProgressStyle::with_template("{bar:40} {pos}/{len} {msg}")
                .expect("a valid progress template"),
        );
        pb
    });
    let say = |s: &str| match &bar {
        Some(pb) => pb.println(s),
        None => println!("{s}"),
    };
    say(&header);
    let numpy = (args.compare == Some(Reference::Numpy)).then(|| NumpyReference {
        python: args.python.clone(),
        script: args.numpy_script.clone(),
        threads: cpu.threads(),
        runs: args.runs,
        coretype: openblas_coretype(args.isa),
    });
    let mut numpy_library: Option<String> = None;
    let mut done: Vec<Case> = Vec::with_capacity(plans.len());
    let mut last_block = usize::MAX;
    let mut rest = &mut plans[..];
    while !rest.is_empty() {
        let key = |p: &Plan| (p.block, p.case.op, p.case.k, p.case.n);
        let len = rest.iter().take_while(|p| key(p) == key(&rest[0])).count();
        let (group, tail) = rest.split_at_mut(len);
        rest = tail;
        if let Some(pb) = &bar {
            pb.set_message(group[0].case.name());
        }
        if group[0].block != last_block && last_block != usize::MAX {
            say("");
        }
        last_block = group[0].block;
        let mut cases: Vec<Case> = group.iter().map(|p| p.case.clone()).collect();
        run_group(&target, &mut cases, &sh, args.runs)?;
        if let Some(reference) = &numpy {
            for c in cases.iter_mut().filter(|c| c.has_numpy_twin()) {
                let figure = reference.gemm(c.m, c.k, c.n)?;
                if numpy_library.as_ref() != Some(&figure.library) {
                    say(&format!("numpy reference: {}", figure.library));
                    numpy_library = Some(figure.library.clone());
                }
                c.numpy = Some(figure);
            }
        }
        for c in cases {
            say(&row(&c, &relative(&c, &done)));
            done.push(c);
        }
        if let Some(pb) = &bar {
            pb.inc(len as u64);
        }
    }
    if let Some(pb) = bar {
        pb.finish_and_clear();
    }
    let report = Report {
        device: device_name,
        gpu: match &target {
            Target::Gpu(d) => d.gpu_adapter().cloned(),
            Target::Cpu(_) => None,
        },
        threads: cpu.threads(),
        isa: cpu.isa().to_string(),
        cpu: crate::devices::CpuEntry::new(&info, cpu),
        cases: done,
    };
    if let Some(path) = &args.json {
        crate::run::write_json(path, &report)?;
        println!("wrote {}", path.display());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Wrap {
        #[command(flatten)]
        args: BenchKernelsArgs,
    }

    #[test]
    fn kept_indices_are_sorted_scattered_and_sized() {
        let k = kept_indices(1000, 0.4, 0);
        assert_eq!(k.len(), 600);
        assert!(k.windows(2).all(|w| w[0] < w[1]));
        assert!(*k.last().unwrap() > 900, "not a prefix");
        assert!(k.iter().zip(0..).any(|(&a, b)| a != b), "not a prefix");
    }

    #[test]
    fn quick_run_writes_the_json_fields() {
        let path = std::env::temp_dir().join(format!("ecovla-bench-{}.json", std::process::id()));
        let w = Wrap::parse_from([
            "x",
            "--quick",
            "--runs",
            "2",
            "--threads",
            "2",
            "--json",
            path.to_str().unwrap(),
        ]);
        run(&w.args).unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        std::fs::remove_file(&path).ok();
        assert_eq!(v["threads"], 2);
        assert!(v["isa"].is_string());
        assert!(v["cpu"]["model_name"].is_string());
        assert_eq!(v["cpu"]["isa"], v["isa"]);
        let cases = v["cases"].as_array().unwrap();
        // 3 GEMM shapes × 2 dtypes × (3 dense + 4 sparse) + 2 dtypes × 3 gated cases
        // + 2 attention shapes × 3 cases; where the CPU computes in bf16, the bf16-weight
        // GEMMs (7 per shape) and gated MLP (3) once more multiplying in bf16.
        let bf16 = ecovla_kernels::Compute::Bf16.is_supported();
        let twins = if bf16 { 3 * 7 + 3 } else { 0 };
        assert_eq!(cases.len(), 3 * 2 * 7 + 2 * 3 + 2 * 3 + twins);
        let bf16_compute = cases.iter().filter(|c| c["compute"] == "bf16").count();
        assert_eq!(bf16_compute, twins);
        assert!(cases
            .iter()
            .all(|c| c["compute"] == "f32" || c["weight_dtype"] == "bf16"));
        for c in cases {
            for key in ["m", "k", "n", "ratio", "median_s", "gflops", "runs"] {
                assert!(c[key].is_number(), "{key} in {c}");
            }
            let op = c["op"].as_str().unwrap();
            assert!(["gemm", "gated_mlp", "attention"].contains(&op));
            let sparsity = c["sparsity"].as_str().unwrap();
            assert!(["none", "rows", "cols", "heads"].contains(&sparsity));
            assert_eq!(
                op == "attention",
                ["mqa4:1", "mha2"].contains(&c["layout"].as_str().unwrap())
            );
            assert!(["f32", "bf16"].contains(&c["weight_dtype"].as_str().unwrap()));
            assert!(c["median_s"].as_f64().unwrap() > 0.0);
            assert!(c["gflops"].as_f64().unwrap() > 0.0);
            assert_eq!(c["runs"], 2);
        }
        assert!(cases
            .iter()
            .any(|c| c["op"] == "gated_mlp" && c["sparsity"] == "rows" && c["ratio"] == 0.4));
        assert!(cases.iter().any(|c| c["layout"] == "packed"));
        // MQA 4:1 at ratio 0.25 keeps 3 of 4 heads; MHA 2 at 0.4 keeps 1.
        assert!(cases
            .iter()
            .any(|c| c["layout"] == "mqa4:1" && c["ratio"] == 0.25 && c["kept"] == 3));
        assert!(cases
            .iter()
            .any(|c| c["layout"] == "mha2" && c["ratio"] == 0.4 && c["kept"] == 1));
    }

    #[test]
    fn wgpu_runs_every_case_but_packed_and_names_the_adapter() {
        if ecovla_kernels::wgpu::adapters().is_empty() {
            assert!(
                std::env::var_os("ECOVLA_REQUIRE_WGPU").is_none(),
                "ECOVLA_REQUIRE_WGPU is set but wgpu finds no adapter"
            );
            eprintln!("SKIPPED: no wgpu adapter on this machine");
            return;
        }
        let path =
            std::env::temp_dir().join(format!("ecovla-bench-gpu-{}.json", std::process::id()));
        let w = Wrap::parse_from([
            "x",
            "--quick",
            "--runs",
            "1",
            "--device",
            "wgpu",
            "--filter",
            "k64 n96",
            "--json",
            path.to_str().unwrap(),
        ]);
        run(&w.args).unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        std::fs::remove_file(&path).ok();
        assert!(
            v["device"].as_str().unwrap().starts_with("wgpu ("),
            "{}",
            v["device"]
        );
        assert!(v["gpu"]["name"].is_string() && v["gpu"]["backend"].is_string());
        let cases = v["cases"].as_array().unwrap();
        // The 64 → 96 GEMM (2 dtypes × (2 dense + 4 sparse), no packed) and the gated MLP
        // (2 dtypes × 3).
        assert_eq!(cases.len(), 2 * 6 + 2 * 3, "{cases:?}");
        assert!(cases
            .iter()
            .all(|c| c["layout"] != "packed" && c["median_s"].as_f64().unwrap() > 0.0));
    }

    /// Each bf16-compute case is compared with its f32-compute twin on the same bf16
    /// weights, its sparse cases with its own dense case.
    #[test]
    fn bf16_compute_cases_compare_with_their_twins() {
        let w = Wrap::parse_from(["x", "--quick"]);
        let p = plan(&w.args, &shapes(true), true);
        let timed = |c: &Case, s: f64| Case {
            median_s: s,
            min_s: s,
            ..c.clone()
        };
        let done: Vec<Case> = p
            .iter()
            .map(|p| timed(&p.case, if p.case.compute == "bf16" { 1.0 } else { 2.0 }))
            .collect();
        let twins: Vec<&Case> = done.iter().filter(|c| c.compute == "bf16").collect();
        assert_eq!(twins.len(), 3 * 7 + 3);
        for c in twins {
            let rel = relative(c, &done);
            let want = match (c.layout, c.sparsity) {
                ("packed", _) => "1.000/1.000× per-call packing (≤1.000)",
                (_, "none") => "0.500/0.500× f32 compute",
                _ => "1.000/1.000× dense",
            };
            assert!(rel.starts_with(want), "{}: {rel}", c.name());
            assert!(c.name().contains("bf16-compute"), "{}", c.name());
        }
    }

    #[test]
    fn filter_selects_cases() {
        let w = Wrap::parse_from(["x", "--quick", "--filter", "gated_mlp"]);
        assert_eq!(w.args.m, None);
        let p = plan(&w.args, &shapes(true), false);
        assert_eq!(p.len(), 6);
        assert!(p.iter().all(|p| p.case.op == "gated_mlp"));
    }

    #[test]
    fn m_sets_the_rows_of_the_gemm_cases() {
        let path = std::env::temp_dir().join(format!("ecovla-bench-m-{}.json", std::process::id()));
        let w = Wrap::parse_from([
            "x",
            "--quick",
            "--runs",
            "1",
            "--m",
            "5",
            "--filter",
            "row_major",
            "--json",
            path.to_str().unwrap(),
        ]);
        run(&w.args).unwrap();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        let _ = std::fs::remove_file(&path);
        let cases = v["cases"].as_array().unwrap();
        assert!(!cases.is_empty());
        assert!(cases.iter().all(|c| c["m"] == 5), "{cases:?}");
        assert!(Wrap::try_parse_from(["x", "--m", "0"]).is_err());
    }

    #[test]
    fn isa_forces_the_kernels_and_pins_openblas_alike() {
        for isa in Isa::ALL {
            let path = std::env::temp_dir().join(format!(
                "ecovla-bench-isa-{}-{}.json",
                isa.name().replace('+', "-"),
                std::process::id()
            ));
            let w = Wrap::parse_from([
                "x",
                "--quick",
                "--runs",
                "1",
                "--threads",
                "1",
                "--filter",
                "gemm row_major",
                "--isa",
                isa.name(),
                "--json",
                path.to_str().unwrap(),
            ]);
            assert_eq!(w.args.isa, Some(isa));
            match run(&w.args) {
                Ok(()) => {
                    assert!(isa.is_supported(), "{isa} ran where the CPU lacks it");
                    let v: serde_json::Value =
                        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
                    let _ = std::fs::remove_file(&path);
                    assert_eq!(v["isa"], isa.name());
                }
                Err(e) => {
                    assert!(!isa.is_supported(), "{isa}: {e:#}");
                    let msg = format!("{e:#}");
                    assert!(
                        msg.contains("--isa") && msg.contains(isa.features()[0]),
                        "{msg}"
                    );
                }
            }
        }
        assert_eq!(
            Wrap::parse_from(["x", "--isa", "avx2"]).args.isa,
            Some(Isa::Avx2Fma)
        );
        assert_refused("--isa", &["sse4", "AVX2", ""], "avx2+fma");
        assert_eq!(openblas_coretype(Some(Isa::Avx2Fma)), Some("Haswell"));
        assert_eq!(openblas_coretype(None), None);
    }

    /// Each of `values` after `flag` is refused with an error that states `form`.
    fn assert_refused(flag: &str, values: &[&str], form: &str) {
        for bad in values {
            let err = Wrap::try_parse_from(["x", flag, bad])
                .err()
                .unwrap_or_else(|| panic!("`{flag} {bad}` was accepted"));
            assert!(err.to_string().contains(form), "{err}");
        }
    }

    #[test]
    fn block_replaces_the_gemm_shapes() {
        let w = Wrap::parse_from([
            "x", "--block", "24x40", "--block", "16×8", "--filter", "gemm",
        ]);
        assert_eq!(w.args.blocks, [(24, 40), (16, 8)]);
        let mut kn: Vec<(usize, usize)> = plan(&w.args, &shapes_for(&w.args), false)
            .iter()
            .map(|p| (p.case.k, p.case.n))
            .collect();
        kn.sort_unstable();
        kn.dedup();
        assert_eq!(
            kn,
            [(8, 16), (16, 8), (16, 16), (24, 24), (24, 40), (40, 24)]
        );
        assert_refused(
            "--block",
            &["0x5", "12", "axb", "12x"],
            "HIDDENxINTERMEDIATE",
        );
    }

    #[test]
    fn attention_replaces_the_attention_shapes() {
        let w = Wrap::parse_from([
            "x",
            "--attention",
            "257x257x4x4x32",
            "--attention",
            "17x40x8x1x16",
            "--filter",
            "attention",
        ]);
        let sh = shapes_for(&w.args);
        let got: Vec<_> = sh
            .attention
            .iter()
            .map(|a| (a.name, a.sq, a.sk, a.heads, a.kv_heads, a.head_dim))
            .collect();
        assert_eq!(
            got,
            [("4:4x32", 257, 257, 4, 4, 32), ("8:1x16", 17, 40, 8, 1, 16)]
        );
        let plans = plan(&w.args, &sh, false);
        assert_eq!(plans.len(), 2 * 3, "dense and two head ratios per shape");
        assert!(plans
            .iter()
            .all(|p| ["4:4x32", "8:1x16"].contains(&p.case.layout)));
        assert_refused(
            "--attention",
            &["257x257x4x4", "1x1x3x2x8", "0x1x1x1x1", "axbxcxdxe"],
            "SQxSKxHEADSxKV_HEADSxHEAD_DIM",
        );
    }
}
