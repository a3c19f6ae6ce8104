//! The pattern history of a run — which groups every pruned block kept at each update — read
//! back from the `--dump-pruning` file (layout: `ecovla_core::engine::dump`): for trigger
//! step `t` and block `layer{l}.{mlp|attn}`, `step{t}.{block}.kept` (kept group indices
//! ascending, I64) and `step{t}.{block}.score` (one score per group).

use std::collections::BTreeMap;
use std::path::Path;

use ecovla_checkpoint::Checkpoint;

use crate::error::ReportError;

const EXPECTED: &str = "an ecovla pruning dump (`ecovla run --dump-pruning`)";

/// One prunable block over the run's updates.
#[derive(Debug, Clone, PartialEq)]
pub struct BlockPatterns {
    /// `layer{l}.mlp` or `layer{l}.attn`.
    pub key: String,
    /// Groups in the block (MLP channel groups or attention heads).
    pub groups: usize,
    /// Per update, in [`PatternHistory::trigger_steps`] order: the kept groups ascending, or
    /// `None` where the update left the block dense.
    pub kept: Vec<Option<Vec<u32>>>,
}

/// Every update of a run.
#[derive(Debug, Clone, PartialEq)]
pub struct PatternHistory {
    /// The steps whose dense pass produced a pattern, ascending.
    pub trigger_steps: Vec<u64>,
    /// Layer by layer, attention before MLP (the order of a decoder layer).
    pub blocks: Vec<BlockPatterns>,
}

/// A block's place in a decoder: (layer, attention before MLP).
type BlockOrder = (usize, bool);
/// One update of a block: its kept groups and its group count.
type Update = (Vec<u32>, usize);

/// `step{t}.layer{l}.{kind}.{field}` → (t, l, kind, field).
fn parse_name(name: &str) -> Option<(u64, usize, &str, &str)> {
    let mut parts = name.split('.');
    let step = parts.next()?.strip_prefix("step")?.parse().ok()?;
    let layer = parts.next()?.strip_prefix("layer")?.parse().ok()?;
    let kind = parts.next()?;
    let field = parts.next()?;
    (parts.next().is_none() && matches!(kind, "mlp" | "attn")).then_some((step, layer, kind, field))
}

impl PatternHistory {
    pub fn read(path: &Path) -> Result<Self, ReportError> {
        let format = |detail: String| ReportError::Format {
            path: path.to_path_buf(),
            expected: EXPECTED,
            detail,
        };
        let ckpt = Checkpoint::open(path).map_err(|e| format(e.to_string()))?;
        let mut blocks: BTreeMap<BlockOrder, BTreeMap<u64, Update>> = BTreeMap::new();
        let mut steps = std::collections::BTreeSet::new();
        for (name, tensor) in ckpt.iter() {
            let Some((step, layer, kind, "kept")) = parse_name(name) else {
                continue;
            };
            let score_name = format!("step{step}.layer{layer}.{kind}.score");
            let score = ckpt
                .get(&score_name)
                .map_err(|_| format(format!("`{name}` has no `{score_name}` beside it")))?;
            let groups = score.numel();
            let kept = tensor
                .to_i64_vec()
                .map_err(|e| format(format!("`{name}`: {e}")))?;
            let kept =
                validate_kept(&kept, groups).map_err(|d| format(format!("`{name}`: {d}")))?;
            blocks
                .entry((layer, kind == "mlp"))
                .or_default()
                .insert(step, (kept, groups));
            steps.insert(step);
        }
        if blocks.is_empty() {
            return Err(format(
                "it holds no `step{t}.layer{l}.{mlp|attn}.kept` tensor".into(),
            ));
        }
        let trigger_steps: Vec<u64> = steps.into_iter().collect();
        let mut out = Vec::with_capacity(blocks.len());
        for ((layer, is_mlp), by_step) in blocks {
            let key = format!("layer{layer}.{}", if is_mlp { "mlp" } else { "attn" });
            let groups = by_step.values().next().expect("inserted with a step").1;
            if let Some((t, (_, g))) = by_step.iter().find(|(_, (_, g))| *g != groups) {
                return Err(format(format!(
                    "`{key}` has {groups} groups at one update and {g} at step {t}"
                )));
            }
            let kept = trigger_steps
                .iter()
                .map(|t| by_step.get(t).map(|(k, _)| k.clone()))
                .collect();
            out.push(BlockPatterns { key, groups, kept });
        }
        Ok(Self {
            trigger_steps,
            blocks: out,
        })
    }

    /// Checks that this history was recorded by the run whose trigger steps are `triggers`
    /// (every update is a trigger step of the run).
    pub fn check_belongs_to(
        &self,
        triggers: &[u64],
        dump: &Path,
        run: &Path,
    ) -> Result<(), ReportError> {
        if let Some(t) = self.trigger_steps.iter().find(|t| !triggers.contains(t)) {
            return Err(ReportError::Mismatch {
                dump: dump.to_path_buf(),
                run: run.to_path_buf(),
                detail: format!(
                    "the dump has an update at step {t}, which did not trigger in the run \
                     (its triggers: {triggers:?})"
                ),
            });
        }
        Ok(())
    }
}

fn validate_kept(kept: &[i64], groups: usize) -> Result<Vec<u32>, String> {
    let mut out = Vec::with_capacity(kept.len());
    for &k in kept {
        if k < 0 || k as u64 >= groups as u64 {
            return Err(format!("kept group {k} is outside 0..{groups}"));
        }
        if out.last().is_some_and(|&prev| prev as i64 >= k) {
            return Err("kept groups are not strictly ascending".into());
        }
        out.push(k as u32);
    }
    Ok(out)
}

/// |a ∩ b| / |a ∪ b| of two ascending index lists; `None` stands for every one of `groups`.
/// Two empty sets overlap fully (1).
pub fn jaccard(a: Option<&[u32]>, b: Option<&[u32]>, groups: usize) -> f64 {
    let all: Vec<u32>;
    let (a, b) = match (a, b) {
        (Some(a), Some(b)) => (a, b),
        _ => {
            all = (0..groups as u32).collect();
            (a.unwrap_or(&all), b.unwrap_or(&all))
        }
    };
    let (mut i, mut j, mut both) = (0, 0, 0usize);
    while i < a.len() && j < b.len() {
        match a[i].cmp(&b[j]) {
            std::cmp::Ordering::Less => i += 1,
            std::cmp::Ordering::Greater => j += 1,
            std::cmp::Ordering::Equal => {
                both += 1;
                i += 1;
                j += 1;
            }
        }
    }
    let union = a.len() + b.len() - both;
    if union == 0 {
        1.0
    } else {
        both as f64 / union as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ecovla_checkpoint::write_safetensors;
    use ecovla_kernels::Tensor;
    use std::path::PathBuf;

    fn kept(name: &str, v: &[i64]) -> (String, Tensor) {
        (name.into(), Tensor::from_i64(vec![v.len()], v).unwrap())
    }

    fn score(name: &str, groups: usize) -> (String, Tensor) {
        (
            name.into(),
            Tensor::from_f32(vec![groups], &vec![0.5; groups]).unwrap(),
        )
    }

    fn write(dir: &Path, tensors: Vec<(String, Tensor)>) -> PathBuf {
        let path = dir.join("dump.safetensors");
        write_safetensors(&path, &tensors, Default::default()).unwrap();
        path
    }

    #[test]
    fn reads_updates_in_step_order_attention_before_mlp() {
        let dir = tempfile::tempdir().unwrap();
        let path = write(
            dir.path(),
            vec![
                kept("step7.layer0.mlp.kept", &[0, 2]),
                score("step7.layer0.mlp.score", 4),
                kept("step3.layer0.mlp.kept", &[1, 2, 3]),
                score("step3.layer0.mlp.score", 4),
                kept("step3.layer0.attn.kept", &[1]),
                score("step3.layer0.attn.score", 2),
                score("layer0.mlp.weight_norm", 8),
            ],
        );
        let h = PatternHistory::read(&path).unwrap();
        assert_eq!(h.trigger_steps, [3, 7]);
        let keys: Vec<_> = h.blocks.iter().map(|b| b.key.as_str()).collect();
        assert_eq!(keys, ["layer0.attn", "layer0.mlp"]);
        assert_eq!(h.blocks[0].groups, 2);
        assert_eq!(h.blocks[0].kept, [Some(vec![1]), None]);
        assert_eq!(h.blocks[1].kept, [Some(vec![1, 2, 3]), Some(vec![0, 2])]);
        h.check_belongs_to(&[0, 3, 7], &path, Path::new("run.json"))
            .unwrap();
        let err = h
            .check_belongs_to(&[0, 3], &path, Path::new("run.json"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("step 7") && err.contains("run.json"), "{err}");
    }

    #[test]
    fn bad_dumps_are_errors_that_name_the_file_and_the_tensor() {
        let dir = tempfile::tempdir().unwrap();
        let cases = [
            (
                vec![
                    kept("step1.layer0.mlp.kept", &[0, 4]),
                    score("step1.layer0.mlp.score", 4),
                ],
                "outside 0..4",
            ),
            (
                vec![
                    kept("step1.layer0.mlp.kept", &[2, 1]),
                    score("step1.layer0.mlp.score", 4),
                ],
                "ascending",
            ),
            (
                vec![kept("step1.layer0.mlp.kept", &[0])],
                "step1.layer0.mlp.score",
            ),
            (vec![score("layer0.mlp.weight_norm", 4)], "holds no"),
        ];
        for (tensors, want) in cases {
            let path = write(dir.path(), tensors);
            let err = PatternHistory::read(&path).unwrap_err().to_string();
            assert!(
                err.contains("dump.safetensors") && err.contains(want),
                "{err}"
            );
        }
        let err = PatternHistory::read(&dir.path().join("missing.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("missing.safetensors"), "{err}");
    }

    #[test]
    fn jaccard_of_kept_sets() {
        assert_eq!(jaccard(Some(&[0, 1, 2]), Some(&[1, 2, 3]), 4), 0.5);
        assert_eq!(jaccard(Some(&[0, 1]), Some(&[0, 1]), 4), 1.0);
        assert_eq!(jaccard(Some(&[0]), Some(&[1]), 4), 0.0);
        assert_eq!(jaccard(None, Some(&[0, 1]), 4), 0.5);
        assert_eq!(jaccard(Some(&[]), Some(&[]), 4), 1.0);
    }
}
