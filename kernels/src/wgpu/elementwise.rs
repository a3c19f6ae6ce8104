//! Elementwise ops, row moves, the sampler updates and the token cosine on the GPU.
