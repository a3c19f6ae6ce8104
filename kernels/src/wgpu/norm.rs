//! Norms, RoPE and the patch embedding on the GPU.
