//! A [`PruningPattern`] as the device runs it: per pruned block, the kept groups and the
//! channel rows they expand to, as [`Indices`] on the model's device — built when the
//! pattern changes (once per trigger), read by every sparse pass until the next change.

use ecovla_kernels::{Device, Indices};

use super::pattern::PruningPattern;
use super::temporal::GroupStructure;

/// The kept groups of one block, on the device.
#[derive(Debug, Clone)]
pub struct KeptGroups {
    /// Kept groups: channel indices (MLP) or query-head indices (attention), ascending.
    groups: Indices,
    /// The input channels of the final projection they keep (heads × head_dim rows for
    /// attention; the groups themselves for an MLP).
    channels: Indices,
}

impl KeptGroups {
    pub fn groups(&self) -> &Indices {
        &self.groups
    }

    pub fn channels(&self) -> &Indices {
        &self.channels
    }

    /// Kept groups.
    pub fn len(&self) -> usize {
        self.groups.len()
    }

    pub fn is_empty(&self) -> bool {
        self.groups.is_empty()
    }
}

/// The kept groups of every block on a device; dense blocks have none.
#[derive(Debug, Clone)]
pub struct DevicePattern {
    device: Device,
    structures: Vec<GroupStructure>,
    kept: Vec<KeptGroups>,
    pruned: Vec<bool>,
    generation: u64,
}

impl DevicePattern {
    /// Every block dense; each list can hold all of its block's groups and channels, so
    /// [`DevicePattern::update`] never reallocates.
    pub fn dense(device: &Device, structures: &[GroupStructure]) -> Self {
        DevicePattern {
            device: device.clone(),
            structures: structures.to_vec(),
            kept: structures
                .iter()
                .map(|s| KeptGroups {
                    groups: Indices::with_capacity(device, s.groups()),
                    channels: Indices::with_capacity(device, s.channels()),
                })
                .collect(),
            pruned: vec![false; structures.len()],
            generation: 0,
        }
    }

    /// Makes this the device form of `pattern` (same blocks).
    pub fn update(&mut self, pattern: &PruningPattern) {
        debug_assert_eq!(pattern.blocks(), self.kept.len());
        for (b, (s, k)) in self.structures.iter().zip(&mut self.kept).enumerate() {
            match pattern.kept(b) {
                Some(groups) => {
                    k.groups.set(&self.device, groups);
                    match *s {
                        GroupStructure::Channels { .. } => k.channels.set(&self.device, groups),
                        GroupStructure::Heads { head_dim, .. } => {
                            k.channels.set_expanded(&self.device, groups, head_dim)
                        }
                    }
                    self.pruned[b] = true;
                }
                None => self.pruned[b] = false,
            }
        }
        self.generation = pattern.generation();
    }

    /// The kept groups of block `b`, or `None` when it runs dense.
    pub fn kept(&self, b: usize) -> Option<&KeptGroups> {
        self.pruned[b].then(|| &self.kept[b])
    }

    /// Whether any block runs pruned.
    pub fn is_sparse(&self) -> bool {
        self.pruned.iter().any(|&p| p)
    }

    /// The generation of the pattern it was last updated from.
    pub fn generation(&self) -> u64 {
        self.generation
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn heads_expand_to_their_channel_rows_and_channels_stay_themselves() {
        let dev = Device::cpu(Some(1));
        let s = [
            GroupStructure::Heads {
                heads: 4,
                head_dim: 3,
            },
            GroupStructure::Channels { channels: 6 },
        ];
        let mut p = PruningPattern::dense(&s);
        let mut d = DevicePattern::dense(&dev, &s);
        assert!(!d.is_sparse() && d.kept(0).is_none());
        p.set_kept(0, &[1, 3]);
        p.set_kept(1, &[0, 4, 5]);
        p.set_generation(2);
        d.update(&p);
        let a = d.kept(0).unwrap();
        assert_eq!(a.groups().to_vec(), [1, 3]);
        assert_eq!(a.channels().to_vec(), [3, 4, 5, 9, 10, 11]);
        assert_eq!(d.kept(1).unwrap().channels().to_vec(), [0, 4, 5]);
        assert_eq!(d.generation(), 2);
        p.set_dense(0);
        d.update(&p);
        assert!(d.kept(0).is_none() && d.is_sparse());
    }
}
