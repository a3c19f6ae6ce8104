/// An output buffer that the parallel parts of one kernel call write through, each part
/// its own disjoint region (GEMM: rows × columns of `Y`; attention: the rows of a panel).
/// The kernel that splits the work states why its regions are disjoint where it spawns
/// the parts; everything else is a plain raw pointer.
#[derive(Clone, Copy)]
pub(crate) struct DisjointOut(pub *mut f32);
// SAFETY: the parts that share it write disjoint regions (see the type's docs).
unsafe impl Send for DisjointOut {}
// SAFETY: as above.
unsafe impl Sync for DisjointOut {}
