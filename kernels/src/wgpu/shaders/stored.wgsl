// Parameters read in their stored dtype (prepended to every kernel). A weight buffer is
// `array<u32>`: f32 elements one per word; bf16 and f16 two per word, element i in the
// low half when i is even. dtype: 0 f32, 1 bf16, 2 f16.

// The word holding element i.
fn stored_word(i: u32, dtype: u32) -> u32 {
    return select(i >> 1u, i, dtype == 0u);
}

// Element i as f32, from its word.
fn decode(word: u32, i: u32, dtype: u32) -> f32 {
    if (dtype == 0u) {
        return bitcast<f32>(word);
    }
    let bits = select(word & 0xffffu, word >> 16u, (i & 1u) == 1u);
    if (dtype == 1u) {
        return bitcast<f32>(bits << 16u);
    }
    return unpack2x16float(bits).x;
}
