//! Seeds of the trainer's independent random streams. Sample k of the training stream is
//! drawn from a generator seeded by (seed, SAMPLE, k); every draw of optimiser step s /
//! micro-batch j from (seed, STEP, s, j); so the loader state is one counter and a resumed run
//! reproduces the uninterrupted one bit for bit.

/// Salts of the streams (the train/held-out split, training samples, step noise, validation,
/// VAE posterior draws).
pub const SPLIT: u64 = 0x5711_7000_0000_0000;
pub const SAMPLE: u64 = 0xDA7A_0000_0000_0001;
pub const STEP: u64 = 0x57E9_0000_0000_0002;
pub const VAL: u64 = 0x7A11_0000_0000_0003;
pub const POSTERIOR: u64 = 0x9057_0000_0000_0004;

/// Mixes seed fields into one generator seed (splitmix-style).
pub fn mix(fields: &[u64]) -> u64 {
    let mut h: u64 = 0x243F_6A88_85A3_08D3;
    for &f in fields {
        h ^= f
            .wrapping_add(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(h << 6)
            .wrapping_add(h >> 2);
        h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        h ^= h >> 31;
    }
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_depend_on_every_field_and_its_position() {
        assert_eq!(mix(&[1, SAMPLE, 7]), mix(&[1, SAMPLE, 7]));
        let all = [
            mix(&[1, SAMPLE, 7]),
            mix(&[2, SAMPLE, 7]),
            mix(&[1, STEP, 7]),
            mix(&[1, SAMPLE, 8]),
            mix(&[7, SAMPLE, 1]),
            mix(&[1, SAMPLE]),
        ];
        let distinct: std::collections::BTreeSet<u64> = all.iter().copied().collect();
        assert_eq!(distinct.len(), all.len(), "{all:x?}");
    }
}
