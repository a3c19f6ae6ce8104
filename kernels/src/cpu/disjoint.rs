/// An output buffer that the parallel parts of one kernel call write through, each part
/// its own disjoint region (GEMM: rows × columns of `Y`; attention: the rows of a panel;
/// the team's `for_each_chunk_mut`: one chunk each).
/// The code that splits the work states why its regions are disjoint where it spawns the
/// parts; everything else is a plain raw pointer.
pub(crate) struct DisjointOut<T = f32>(pub *mut T);

impl<T> DisjointOut<T> {
    /// The pointer. Closures call this rather than reading `.0`, so that they capture the
    /// whole (`Send + Sync`) wrapper, not the bare pointer field.
    pub(crate) fn get(&self) -> *mut T {
        self.0
    }
}

// Copy for every `T` (a derive would ask `T: Copy`): it is only a pointer.
impl<T> Clone for DisjointOut<T> {
    fn clone(&self) -> Self {
        *self
    }
}
impl<T> Copy for DisjointOut<T> {}

// SAFETY: the parts that share it write disjoint regions (see the type's docs).
unsafe impl<T: Send> Send for DisjointOut<T> {}
// SAFETY: as above.
unsafe impl<T: Send> Sync for DisjointOut<T> {}
