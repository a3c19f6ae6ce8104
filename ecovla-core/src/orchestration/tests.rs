use super::*;
use crate::eap::{
    BlockDescriptor, BlockKind, FinalWeightStats, GroupStructure, PruningAmount, TemporalParams,
};
use ecovla_kernels::Device;

fn blocks() -> Vec<BlockDescriptor> {
    let mut out = Vec::new();
    for layer in 0..3 {
        for (kind, structure) in [
            (
                BlockKind::Attention,
                GroupStructure::Heads {
                    heads: 8,
                    head_dim: 4,
                },
            ),
            (BlockKind::Mlp, GroupStructure::Channels { channels: 48 }),
        ] {
            let c = structure.channels();
            out.push(BlockDescriptor {
                layer,
                kind,
                structure,
                weight_stats: FinalWeightStats {
                    l4_squared: (0..c)
                        .map(|k| 0.5 + ((k * 13 + layer) % 7) as f32)
                        .collect(),
                    mean_abs: vec![1.0; c],
                },
            });
        }
    }
    out
}

fn pruner() -> TemporalConsistencyPruner {
    let amount = PruningAmount {
        ratio: 0.375,
        skip_layers: vec![2],
        channel_multiple: 8,
    };
    let params = TemporalParams {
        inertia: 0.7,
        momentum: 0.9,
    };
    TemporalConsistencyPruner::new(blocks(), &amount, params, None).unwrap()
}

/// Deterministic energies for update `t`.
fn fill_energies(e: &mut EnergySet, t: u64) {
    for b in 0..e.blocks() {
        for (k, x) in e.block_mut(b).iter_mut().enumerate() {
            let h = (t as usize * 2654435761 + b * 40503 + k * 2246822519) % 1000;
            *x = h as f32 / 100.0;
        }
    }
}

/// Runs `updates` sparsity updates through `orch`, returning every pattern and record.
fn run(mode: OrchestrationMode, updates: u64) -> Vec<(PruningPattern, UpdateRecord)> {
    let p = pruner();
    let structures = p.structures();
    let mut orch = Orchestrator::new(mode, p);
    let mut current = PruningPattern::dense(&structures);
    let mut job = Some(PruningJob {
        energies: EnergySet::new(&structures),
        pattern: PruningPattern::dense(&structures),
        device_pattern: DevicePattern::dense(&Device::cpu(Some(1)), &structures),
        record: Some(Box::new(UpdateRecord::new(&structures))),
    });
    let mut out = Vec::new();
    for t in 0..updates {
        let mut j = job.take().unwrap();
        fill_energies(&mut j.energies, t);
        orch.start(j).unwrap();
        let done = orch.finish().unwrap();
        let mut j = done.job;
        std::mem::swap(&mut current, &mut j.pattern);
        assert_device_form(&j.device_pattern, &current);
        out.push((current.clone(), (**j.record.as_ref().unwrap()).clone()));
        job = Some(j);
    }
    out
}

/// The pruning stream built `device` from `pattern`: same generation, and per block the
/// same kept groups (attention heads expanded to their channel rows).
fn assert_device_form(device: &DevicePattern, pattern: &PruningPattern) {
    assert_eq!(device.generation(), pattern.generation());
    for (b, block) in blocks().iter().enumerate() {
        match (device.kept(b), pattern.kept(b)) {
            (None, None) => {}
            (Some(d), Some(p)) => {
                assert_eq!(d.groups().to_vec(), p, "block {b}");
                let rows: Vec<u32> = match block.structure {
                    GroupStructure::Heads { head_dim, .. } => p
                        .iter()
                        .flat_map(|&h| h * head_dim as u32..(h + 1) * head_dim as u32)
                        .collect(),
                    GroupStructure::Channels { .. } => p.to_vec(),
                };
                assert_eq!(d.channels().to_vec(), rows, "block {b}");
            }
            (d, p) => panic!(
                "block {b}: device {:?} vs pattern {p:?}",
                d.map(|d| d.len())
            ),
        }
    }
}

#[test]
fn sync_and_interleaved_produce_identical_patterns_and_records() {
    let a = run(OrchestrationMode::Sync, 20);
    let b = run(OrchestrationMode::Interleaved, 20);
    assert_eq!(a.len(), 20);
    assert_eq!(a, b);
    // The patterns really change over time and skip layer 2 stays dense.
    assert_ne!(a[0].0, a[19].0);
    for (pattern, record) in &a {
        assert!(pattern.kept(4).is_none() && pattern.kept(5).is_none());
        assert!(!record.blocks[4].pruned);
        assert_eq!(pattern.kept(0).unwrap().len(), 5); // 8 − ⌊3⌋ heads
        assert_eq!(pattern.kept(1).unwrap().len(), 32); // 48 − ⌊18⌋ = 30 → 32
        assert_eq!(record.blocks[1].kept, pattern.kept(1).unwrap());
    }
}

#[test]
fn records_hold_the_fusion_inputs_and_outputs() {
    let a = run(OrchestrationMode::Interleaved, 2);
    let (r0, r1) = (&a[0].1.blocks[1], &a[1].1.blocks[1]);
    // Update 1 without calibration: history_prev is the ε itself; update 2 fuses with the
    // history E = λ·ε₁ + (1−λ)·ε₁ = ε₁ (up to f32 rounding).
    assert_eq!(r0.history_prev, r0.energy);
    for k in 0..r1.fused.len() {
        let want = 0.7 * r0.energy[k] + 0.3 * r1.energy[k];
        assert!((r1.fused[k] - want).abs() < 1e-5);
        assert!((r1.history_prev[k] - r0.energy[k]).abs() <= 1e-6 * r0.energy[k].abs());
    }
}

#[test]
fn a_step_never_sees_a_half_written_pattern() {
    // Stress: many updates back to back, the inference stream reading its current pattern
    // in a busy loop while the worker computes the next one. Every pattern read must be
    // exactly the one published at that generation (recomputed serially for comparison).
    let updates = 300;
    let reference = run(OrchestrationMode::Sync, updates);
    let p = pruner();
    let structures = p.structures();
    let mut orch = Orchestrator::new(OrchestrationMode::Interleaved, p);
    let mut current = PruningPattern::dense(&structures);
    let mut job = Some(PruningJob {
        energies: EnergySet::new(&structures),
        pattern: PruningPattern::dense(&structures),
        device_pattern: DevicePattern::dense(&Device::cpu(Some(1)), &structures),
        record: None,
    });
    for t in 0..updates {
        let mut j = job.take().unwrap();
        fill_energies(&mut j.energies, t);
        orch.start(j).unwrap();
        // The "action expert": read the current pattern repeatedly while the worker runs.
        for _ in 0..50 {
            let g = current.generation();
            if g > 0 {
                assert_eq!(&current, &reference[g as usize - 1].0);
            }
        }
        let mut j = orch.finish().unwrap().job;
        std::mem::swap(&mut current, &mut j.pattern);
        assert_device_form(&j.device_pattern, &current);
        assert_eq!(current.generation(), t + 1);
        assert_eq!(&current, &reference[t as usize].0);
        job = Some(j);
    }
}

#[test]
fn finish_without_start_and_double_start_are_errors() {
    for mode in [OrchestrationMode::Sync, OrchestrationMode::Interleaved] {
        let p = pruner();
        let structures = p.structures();
        let mut orch = Orchestrator::new(mode, p);
        assert_eq!(orch.mode(), mode);
        assert_eq!(
            orch.finish().unwrap_err(),
            OrchestrationError::NothingPending
        );
        let job = || PruningJob {
            energies: EnergySet::new(&structures),
            pattern: PruningPattern::dense(&structures),
            device_pattern: DevicePattern::dense(&Device::cpu(Some(1)), &structures),
            record: None,
        };
        orch.start(job()).unwrap();
        assert_eq!(
            orch.start(job()).unwrap_err(),
            OrchestrationError::AlreadyPending
        );
        orch.finish().unwrap();
    }
}
