//! The microkernel contract every ISA's kernel implements: one `mr × nr` tile of
//! `C (+)= A_panel · B_panel`, with the packed panel layouts of [`super::pack`].

/// `C (+)= A_panel · B_panel` on one full `mr × nr` tile (see [`pack`] for the layouts).
pub(crate) type KernelFn = unsafe fn(usize, *const f32, *const f32, *mut f32, usize, bool);
