// Counter-based random numbers. Twin of `engine/src/rng.rs`: the same hash over the same
// counters, so the CPU and the GPU draw the same samples from one seed (up to the last bits of
// `log` and `cos`).

fn pcg_hash(x: u32) -> u32 {
    let state = x * 747796405u + 2891336453u;
    let word = ((state >> ((state >> 28u) + 4u)) ^ state) * 277803737u;
    return (word >> 22u) ^ word;
}

fn random_u32(seed_lo: u32, seed_hi: u32, counter: u32) -> u32 {
    return pcg_hash((pcg_hash(pcg_hash(counter) ^ seed_lo) + seed_hi) ^ 0x9e3779b9u);
}

fn uniform01(seed_lo: u32, seed_hi: u32, counter: u32) -> f32 {
    return (f32(random_u32(seed_lo, seed_hi, counter) >> 8u) + 0.5) * (1.0 / 16777216.0);
}

fn normal(seed_lo: u32, seed_hi: u32, counter: u32) -> f32 {
    let u1 = uniform01(seed_lo, seed_hi, counter * 2u);
    let u2 = uniform01(seed_lo, seed_hi, counter * 2u + 1u);
    return sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2);
}
