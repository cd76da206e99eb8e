//! Procedural materials: the colours and patterns that make each environment family look like
//! itself. A material maps surface coordinates (metres along the surface, metres of height; or
//! floor x, y) to a linear RGB colour in `[0, 1]`. Everything is cheap arithmetic on purpose:
//! the camera samples a material for every pixel of every frame.

use serde::{Deserialize, Serialize};

/// Linear RGB in `[0, 1]`.
pub type Rgb = [f32; 3];

/// How a material arranges its two colours.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Pattern {
    /// One colour with blotchy value noise of the given amplitude.
    Solid {
        /// Brightness variation, 0..1.
        noise: f32,
    },
    /// Vertical stripes (along `u`) of the given period, metres.
    StripesV {
        /// Stripe period.
        period: f32,
    },
    /// Horizontal bands (along `v`) of the given period, metres.
    StripesH {
        /// Band period.
        period: f32,
    },
    /// Checkerboard of squares of the given size, metres.
    Checker {
        /// Square size.
        size: f32,
    },
    /// Bricks `w` x `h` metres with mortar lines in the second colour.
    Bricks {
        /// Brick width.
        w: f32,
        /// Brick height.
        h: f32,
    },
    /// A facade: windows of the second colour on a grid of `w` x `h` metre bays.
    Windows {
        /// Bay width.
        w: f32,
        /// Storey height.
        h: f32,
    },
    /// Diagonal hazard stripes of the given period, metres.
    Hazard {
        /// Stripe period.
        period: f32,
    },
    /// A trunk of the first colour up to `split` metres, canopy of the second above it.
    Tree {
        /// Height of the canopy's underside.
        split: f32,
    },
    /// Planks (along `u`) of the given width, each with its own brightness.
    Planks {
        /// Plank width.
        width: f32,
    },
    /// Lines of the second colour, `width` metres wide, every `period` metres in both axes.
    Grid {
        /// Line spacing.
        period: f32,
        /// Line width.
        width: f32,
    },
}

/// A surface's look: two colours, a pattern and a seed for its noise.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Material {
    /// Main colour.
    pub base: Rgb,
    /// Second colour (stripes, mortar, windows, canopy, lines).
    pub alt: Rgb,
    /// Arrangement.
    pub pattern: Pattern,
    /// Seed of the material's noise, so that equal patterns on two objects differ.
    pub seed: u32,
}

impl Material {
    /// A material of one colour with a little noise.
    pub const fn solid(base: Rgb, noise: f32, seed: u32) -> Self {
        Self { base, alt: base, pattern: Pattern::Solid { noise }, seed }
    }

    /// Colour at surface coordinates `(u, v)` in metres.
    #[inline]
    pub fn sample(&self, u: f32, v: f32) -> Rgb {
        let (b, a) = (self.base, self.alt);
        match self.pattern {
            Pattern::Solid { noise } => {
                let n = value_noise(u * 2.0, v * 2.0, self.seed);
                scale(b, 1.0 + noise * (n - 0.5))
            }
            Pattern::StripesV { period } => pick(fract(u / period) < 0.5, b, a),
            Pattern::StripesH { period } => pick(fract(v / period) < 0.5, b, a),
            Pattern::Checker { size } => {
                let k = (u / size).floor() as i32 + (v / size).floor() as i32;
                pick(k & 1 == 0, b, a)
            }
            Pattern::Bricks { w, h } => {
                let row = (v / h).floor();
                let shift = if (row as i32) & 1 == 0 { 0.0 } else { 0.5 };
                let fu = fract(u / w + shift);
                let fv = fract(v / h);
                let mortar = fu < 0.06 || fv < 0.1;
                let n = hash2(((u / w + shift).floor()) as i32, row as i32, self.seed);
                pick(!mortar, scale(b, 0.85 + 0.3 * n), a)
            }
            Pattern::Windows { w, h } => {
                let fu = fract(u / w);
                let fv = fract(v / h);
                let window = (0.25..0.75).contains(&fu) && (0.3..0.8).contains(&fv) && v > 0.8;
                pick(!window, b, a)
            }
            Pattern::Hazard { period } => pick(fract((u + v) / period) < 0.5, b, a),
            Pattern::Tree { split } => {
                if v < split {
                    b
                } else {
                    scale(a, 0.75 + 0.5 * value_noise(u * 3.0, v * 3.0, self.seed))
                }
            }
            Pattern::Planks { width } => {
                let k = (u / width).floor() as i32;
                let edge = fract(u / width) < 0.05;
                let n = hash2(k, (v / 1.7).floor() as i32, self.seed);
                pick(!edge, scale(b, 0.8 + 0.4 * n), a)
            }
            Pattern::Grid { period, width } => {
                let on = fract(u / period) * period < width || fract(v / period) * period < width;
                pick(!on, scale(b, 0.92 + 0.16 * value_noise(u, v, self.seed)), a)
            }
        }
    }
}

#[inline]
fn pick(first: bool, a: Rgb, b: Rgb) -> Rgb {
    if first { a } else { b }
}

#[inline]
fn scale(c: Rgb, k: f32) -> Rgb {
    [c[0] * k, c[1] * k, c[2] * k]
}

#[inline]
fn fract(x: f32) -> f32 {
    x - x.floor()
}

/// Integer hash of a lattice point to `[0, 1)`.
#[inline]
pub fn hash2(x: i32, y: i32, seed: u32) -> f32 {
    let mut h = (x as u32).wrapping_mul(0x8da6_b343)
        ^ (y as u32).wrapping_mul(0xd816_3841)
        ^ seed.wrapping_mul(0xcb1a_b31f);
    h ^= h >> 13;
    h = h.wrapping_mul(0x5bd1_e995);
    h ^= h >> 15;
    (h >> 8) as f32 * (1.0 / 16_777_216.0)
}

/// Bilinear value noise in `[0, 1)`.
#[inline]
pub fn value_noise(x: f32, y: f32, seed: u32) -> f32 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i32, fy as i32);
    let (tx, ty) = (x - fx, y - fy);
    let a = hash2(ix, iy, seed);
    let b = hash2(ix + 1, iy, seed);
    let c = hash2(ix, iy + 1, seed);
    let d = hash2(ix + 1, iy + 1, seed);
    let top = a + (b - a) * tx;
    let bottom = c + (d - c) * tx;
    top + (bottom - top) * ty
}

/// An HSV colour (hue in turns) as linear RGB.
pub fn hsv(h: f32, s: f32, v: f32) -> Rgb {
    let h6 = fract(h) * 6.0;
    let i = h6.floor() as i32;
    let f = h6 - i as f32;
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match i {
        0 => [v, t, p],
        1 => [q, v, p],
        2 => [p, v, t],
        3 => [p, q, v],
        4 => [t, p, v],
        _ => [v, p, q],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hash_and_noise_stay_in_unit_range() {
        for i in -50..50 {
            let h = hash2(i, i * 7, 3);
            let n = value_noise(i as f32 * 0.37, i as f32 * -0.91, 9);
            assert!((0.0..1.0).contains(&h) && (0.0..1.0).contains(&n));
        }
    }

    #[test]
    fn stripes_alternate() {
        let m = Material {
            base: [1.0; 3],
            alt: [0.0; 3],
            pattern: Pattern::StripesV { period: 1.0 },
            seed: 0,
        };
        assert_eq!(m.sample(0.25, 0.0), [1.0; 3]);
        assert_eq!(m.sample(0.75, 0.0), [0.0; 3]);
    }
}
