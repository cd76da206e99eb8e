//! Worlds: a bounded floor with obstacles (cylinders and rotated boxes of a given height and
//! material), generated from a seed for one of four environment families that look unlike each
//! other (see [`EnvKind`]). The world answers the two questions the rest of the simulator asks:
//! where does a horizontal ray first meet each obstacle (the camera), and does a footprint
//! overlap anything (collisions).

use std::fmt;
use std::str::FromStr;

use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::geometry::{Pose, Vec2};
use crate::robot::UnknownName;
use crate::texture::{Material, Pattern, Rgb, hsv};

/// The environment families. Each has its own palette, obstacle set and floor, wall and sky
/// look, so that a perception model trained in one does not transfer to another for free.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum EnvKind {
    /// The paper's enclosed cluttered room: randomly coloured and patterned boxes and cylinders
    /// on a jittered grid, plank floor, plaster walls.
    Room,
    /// Open-plan office: rows of desks, grey cabinets, fabric partitions, white pillars,
    /// blue-grey carpet.
    Office,
    /// Street block: brick and concrete facades around an asphalt square with lane marks;
    /// trees, lamp posts, parked cars, benches, bollards and planters; open sky.
    Urban,
    /// Warehouse: corrugated-metal walls, concrete floor with yellow lines, orange racks,
    /// wooden pallets, blue and red barrels, hazard-striped pillars, forklifts.
    Industrial,
}

impl EnvKind {
    /// All families.
    pub const ALL: [EnvKind; 4] = [Self::Room, Self::Office, Self::Urban, Self::Industrial];

    /// Kebab-case name used on the command line and in datasets.
    pub fn name(self) -> &'static str {
        match self {
            Self::Room => "room",
            Self::Office => "office",
            Self::Urban => "urban",
            Self::Industrial => "industrial",
        }
    }
}

impl fmt::Display for EnvKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for EnvKind {
    type Err = UnknownName;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Self::ALL.into_iter().find(|k| k.name() == s).ok_or_else(|| UnknownName {
            what: "environment",
            got: s.to_string(),
            valid: Self::ALL.map(Self::name).join(", "),
        })
    }
}

/// Footprint of an obstacle.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub enum Shape {
    /// Vertical cylinder.
    Circle {
        /// Centre.
        c: Vec2,
        /// Radius.
        r: f32,
    },
    /// Box rotated by `angle` about its centre.
    Rect {
        /// Centre.
        c: Vec2,
        /// Half extents along the box's own axes.
        half: Vec2,
        /// Rotation (same sense as yaw).
        angle: f32,
    },
}

/// Where a ray meets an obstacle.
#[derive(Clone, Copy, Debug)]
pub struct RayHit {
    /// Distance along the (unit) ray.
    pub t: f32,
    /// Horizontal surface coordinate for texturing, metres.
    pub u: f32,
    /// Outward surface normal.
    pub normal: Vec2,
}

impl Shape {
    /// Centre and radius of a circle that contains the shape.
    pub fn bounding_circle(&self) -> (Vec2, f32) {
        match *self {
            Shape::Circle { c, r } => (c, r),
            Shape::Rect { c, half, .. } => (c, half.norm()),
        }
    }

    /// Signed distance from `p` to the shape's boundary (negative inside).
    pub fn distance(&self, p: Vec2) -> f32 {
        match *self {
            Shape::Circle { c, r } => (p - c).norm() - r,
            Shape::Rect { c, half, angle } => {
                let q = (p - c).rotate(-angle);
                let dx = q.x.abs() - half.x;
                let dy = q.y.abs() - half.y;
                Vec2::new(dx.max(0.0), dy.max(0.0)).norm() + dx.max(dy).min(0.0)
            }
        }
    }

    /// First intersection of the ray `o + t d` (`d` a unit vector, `t > 0`) with the outside
    /// of the shape; `None` when it misses or starts inside.
    #[inline]
    pub fn intersect(&self, o: Vec2, d: Vec2) -> Option<RayHit> {
        match *self {
            Shape::Circle { c, r } => {
                let oc = o - c;
                let b = oc.dot(d);
                let disc = b * b - (oc.dot(oc) - r * r);
                if disc < 0.0 {
                    return None;
                }
                let t = -b - disc.sqrt();
                if t <= 0.0 {
                    return None;
                }
                let n = (oc + d * t) * (1.0 / r);
                Some(RayHit { t, u: n.y.atan2(n.x) * r, normal: n })
            }
            Shape::Rect { c, half, angle } => {
                let lo = (o - c).rotate(-angle);
                let ld = d.rotate(-angle);
                let inv = Vec2::new(1.0 / ld.x, 1.0 / ld.y);
                let (tx1, tx2) = ((-half.x - lo.x) * inv.x, (half.x - lo.x) * inv.x);
                let (ty1, ty2) = ((-half.y - lo.y) * inv.y, (half.y - lo.y) * inv.y);
                let (txn, txf) = (tx1.min(tx2), tx1.max(tx2));
                let (tyn, tyf) = (ty1.min(ty2), ty1.max(ty2));
                let tn = txn.max(tyn);
                let tf = txf.min(tyf);
                if !(tn > 0.0 && tn <= tf) {
                    return None;
                }
                let p = lo + ld * tn;
                let (local_n, u) = if txn > tyn {
                    (Vec2::new(-ld.x.signum(), 0.0), p.y + 3.0 * half.x * ld.x.signum())
                } else {
                    (Vec2::new(0.0, -ld.y.signum()), p.x + 3.0 * half.y * ld.y.signum())
                };
                Some(RayHit { t: tn, u, normal: local_n.rotate(angle) })
            }
        }
    }
}

/// An obstacle: a prism of a footprint, a height and a material.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Obstacle {
    /// Footprint.
    pub shape: Shape,
    /// Height above the floor, metres.
    pub height: f32,
    /// Look of its sides.
    pub material: Material,
}

/// A generated world.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct World {
    /// Family it was generated for.
    pub env: EnvKind,
    /// Seed it was generated from.
    pub seed: u64,
    /// Lower corner of the walkable area.
    pub min: Vec2,
    /// Upper corner of the walkable area.
    pub max: Vec2,
    /// Obstacles, boundary walls included.
    pub obstacles: Vec<Obstacle>,
    /// Floor look, sampled at world (x, y).
    pub floor: Material,
    /// Ceiling height and colour for indoor worlds; `None` for open sky.
    pub ceiling: Option<(f32, Rgb)>,
    /// Sky colour at the zenith and at the horizon.
    pub sky: (Rgb, Rgb),
    /// Colour that far surfaces fade to.
    pub fog: Rgb,
    /// Distance over which surfaces fade by 1/e, metres.
    pub fog_distance: f32,
    /// Horizontal direction of the key light, for shading walls by orientation.
    pub light: Vec2,
}

/// Clearance kept around a pose sampled as free, beyond the footprint radius, metres.
pub const FREE_MARGIN: f32 = 0.35;

impl World {
    /// Generates a world of family `env` from `seed`; the same pair always gives the same world.
    pub fn generate(env: EnvKind, seed: u64) -> Self {
        let mixed = seed ^ (0x9e37_79b9_7f4a_7c15u64.wrapping_mul(env as u64 + 1));
        let mut rng = rand_pcg::Pcg64::seed_from_u64(mixed);
        match env {
            EnvKind::Room => room(seed, &mut rng),
            EnvKind::Office => office(seed, &mut rng),
            EnvKind::Urban => urban(seed, &mut rng),
            EnvKind::Industrial => industrial(seed, &mut rng),
        }
    }

    /// An empty world of the given family's look with only its boundary walls; tests and
    /// demos add obstacles by hand.
    pub fn empty(env: EnvKind, half_size: f32) -> Self {
        let mut w = Self::generate(env, 0);
        w.min = Vec2::new(-half_size, -half_size);
        w.max = Vec2::new(half_size, half_size);
        let wall = w.obstacles.first().map(|o| (o.height, o.material));
        w.obstacles.clear();
        if let Some((h, m)) = wall {
            add_walls(&mut w.obstacles, w.min, w.max, h, m);
        }
        w
    }

    /// Whether a footprint of `radius` at `p` overlaps an obstacle taller than `above`, or
    /// leaves the walkable area.
    pub fn collides(&self, p: Vec2, radius: f32, above: f32) -> bool {
        self.clearance(p, above) < radius
    }

    /// Distance from `p` to the nearest obstacle taller than `above` or the area's edge.
    pub fn clearance(&self, p: Vec2, above: f32) -> f32 {
        let edge =
            (p.x - self.min.x).min(self.max.x - p.x).min(p.y - self.min.y).min(self.max.y - p.y);
        self.obstacles
            .iter()
            .filter(|o| o.height > above)
            .map(|o| o.shape.distance(p))
            .fold(edge, f32::min)
    }

    /// A uniformly random pose whose footprint has at least [`FREE_MARGIN`] of clearance.
    ///
    /// # Panics
    /// When no such pose is found in 100,000 tries, which only a world with no free space has.
    pub fn random_free_pose(&self, radius: f32, above: f32, rng: &mut impl rand::Rng) -> Pose {
        for _ in 0..100_000 {
            let p = Vec2::new(
                rng.random_range(self.min.x..self.max.x),
                rng.random_range(self.min.y..self.max.y),
            );
            if self.clearance(p, above) >= radius + FREE_MARGIN {
                let yaw = rng.random_range(-std::f32::consts::PI..std::f32::consts::PI);
                return Pose::new(p.x, p.y, yaw);
            }
        }
        panic!("world {} seed {} has no free space for radius {radius}", self.env, self.seed)
    }
}

/// Four walls just outside the walkable area.
fn add_walls(out: &mut Vec<Obstacle>, min: Vec2, max: Vec2, height: f32, material: Material) {
    let t = 0.2;
    let c = (min + max) * 0.5;
    let h = (max - min) * 0.5;
    let mut wall = |cx: f32, cy: f32, hx: f32, hy: f32| {
        out.push(Obstacle {
            shape: Shape::Rect { c: Vec2::new(cx, cy), half: Vec2::new(hx, hy), angle: 0.0 },
            height,
            material,
        });
    };
    wall(c.x, max.y + t, h.x + 2.0 * t, t);
    wall(c.x, min.y - t, h.x + 2.0 * t, t);
    wall(max.x + t, c.y, t, h.y + 2.0 * t);
    wall(min.x - t, c.y, t, h.y + 2.0 * t);
}

fn rect(c: Vec2, hx: f32, hy: f32, angle: f32) -> Shape {
    Shape::Rect { c, half: Vec2::new(hx, hy), angle }
}

fn u01(rng: &mut impl rand::Rng) -> f32 {
    rng.random()
}

fn range(rng: &mut impl rand::Rng, lo: f32, hi: f32) -> f32 {
    lo + (hi - lo) * u01(rng)
}

fn seed32(rng: &mut impl rand::Rng) -> u32 {
    rng.random()
}

/// Keeps the start of every world's obstacle list for the walls, so `World::empty` can find
/// their look.
fn base_world(
    env: EnvKind,
    seed: u64,
    half: Vec2,
    wall_height: f32,
    wall: Material,
    floor: Material,
) -> World {
    let (min, max) = (Vec2::new(-half.x, -half.y), half);
    let mut obstacles = Vec::new();
    add_walls(&mut obstacles, min, max, wall_height, wall);
    World {
        env,
        seed,
        min,
        max,
        obstacles,
        floor,
        ceiling: None,
        sky: ([0.35, 0.55, 0.9], [0.75, 0.85, 0.95]),
        fog: [0.7, 0.7, 0.7],
        fog_distance: 30.0,
        light: Vec2::new(0.6, 0.8),
    }
}

fn room(seed: u64, rng: &mut impl rand::Rng) -> World {
    let wall = Material::solid([0.78, 0.72, 0.6], 0.25, seed32(rng));
    let floor = Material {
        base: [0.55, 0.38, 0.22],
        alt: [0.3, 0.2, 0.12],
        pattern: Pattern::Planks { width: 0.25 },
        seed: seed32(rng),
    };
    let mut w = base_world(EnvKind::Room, seed, Vec2::new(8.0, 8.0), 2.5, wall, floor);
    w.ceiling = Some((2.5, [0.9, 0.9, 0.86]));
    w.fog = [0.85, 0.83, 0.78];
    w.fog_distance = 18.0;
    let spacing = 2.4;
    let n = (16.0 / spacing) as i32;
    for i in 0..n {
        for j in 0..n {
            if u01(rng) > 0.8 {
                continue;
            }
            let c = Vec2::new(
                -8.0 + spacing * (i as f32 + 0.5) + range(rng, -0.6, 0.6),
                -8.0 + spacing * (j as f32 + 0.5) + range(rng, -0.6, 0.6),
            );
            // Randomly textured objects: any hue, any of five patterns.
            let base = hsv(u01(rng), range(rng, 0.5, 1.0), range(rng, 0.5, 1.0));
            let alt = hsv(u01(rng), range(rng, 0.3, 1.0), range(rng, 0.2, 0.9));
            let pattern = match rng.random_range(0..5) {
                0 => Pattern::Solid { noise: 0.4 },
                1 => Pattern::StripesV { period: range(rng, 0.1, 0.4) },
                2 => Pattern::StripesH { period: range(rng, 0.1, 0.4) },
                3 => Pattern::Checker { size: range(rng, 0.1, 0.3) },
                _ => Pattern::Hazard { period: range(rng, 0.15, 0.4) },
            };
            let shape = if u01(rng) < 0.55 {
                rect(c, range(rng, 0.2, 0.55), range(rng, 0.2, 0.55), range(rng, 0.0, 3.2))
            } else {
                Shape::Circle { c, r: range(rng, 0.2, 0.5) }
            };
            let material = Material { base, alt, pattern, seed: seed32(rng) };
            w.obstacles.push(Obstacle { shape, height: range(rng, 0.5, 1.8), material });
        }
    }
    w
}

fn office(seed: u64, rng: &mut impl rand::Rng) -> World {
    let wall = Material {
        base: [0.92, 0.92, 0.9],
        alt: [0.45, 0.45, 0.48],
        pattern: Pattern::StripesH { period: 2.8 },
        seed: seed32(rng),
    };
    let floor = Material::solid([0.32, 0.38, 0.5], 0.35, seed32(rng));
    let mut w = base_world(EnvKind::Office, seed, Vec2::new(10.0, 7.0), 2.8, wall, floor);
    w.ceiling = Some((2.8, [0.95, 0.95, 0.97]));
    w.fog = [0.9, 0.9, 0.92];
    w.fog_distance = 22.0;
    let wood =
        |rng: &mut _| Material::solid(hsv(0.08, 0.5, range(rng, 0.45, 0.7)), 0.15, seed32(rng));
    let metal = |rng: &mut _| Material {
        base: [0.55, 0.57, 0.6],
        alt: [0.35, 0.36, 0.4],
        pattern: Pattern::StripesH { period: 0.45 },
        seed: seed32(rng),
    };
    // Desk clusters on a loose grid, each desk 1.4 x 0.7 m.
    for i in 0..4 {
        for j in 0..3 {
            if u01(rng) < 0.2 {
                continue;
            }
            let c = Vec2::new(-7.5 + 5.0 * i as f32, -4.5 + 4.5 * j as f32)
                + Vec2::new(range(rng, -0.8, 0.8), range(rng, -0.8, 0.8));
            let angle = if u01(rng) < 0.5 { 0.0 } else { std::f32::consts::FRAC_PI_2 };
            let m = wood(rng);
            w.obstacles.push(Obstacle {
                shape: rect(c, 0.7, 0.35, angle),
                height: 0.75,
                material: m,
            });
            if u01(rng) < 0.6 {
                let off = Vec2::new(0.0, 0.9).rotate(angle);
                w.obstacles.push(Obstacle {
                    shape: rect(c + off, 0.7, 0.35, angle),
                    height: 0.75,
                    material: m,
                });
            }
        }
    }
    // Cabinets and pillars.
    for _ in 0..rng.random_range(5..9) {
        let c = Vec2::new(range(rng, -9.5, 9.5), range(rng, -6.5, 6.5));
        let m = metal(rng);
        w.obstacles.push(Obstacle {
            shape: rect(c, 0.25, 0.45, range(rng, 0.0, 3.2)),
            height: 1.8,
            material: m,
        });
    }
    for _ in 0..rng.random_range(2..5) {
        let c = Vec2::new(range(rng, -8.0, 8.0), range(rng, -5.5, 5.5));
        let m = Material::solid([0.97, 0.97, 0.95], 0.05, seed32(rng));
        w.obstacles.push(Obstacle { shape: rect(c, 0.25, 0.25, 0.0), height: 2.8, material: m });
    }
    // Fabric partitions.
    for _ in 0..rng.random_range(2..4) {
        let c = Vec2::new(range(rng, -7.0, 7.0), range(rng, -4.5, 4.5));
        let m = Material::solid([0.35, 0.5, 0.62], 0.2, seed32(rng));
        let angle = if u01(rng) < 0.5 { 0.0 } else { std::f32::consts::FRAC_PI_2 };
        w.obstacles.push(Obstacle {
            shape: rect(c, range(rng, 1.0, 2.0), 0.04, angle),
            height: 1.5,
            material: m,
        });
    }
    w
}

fn urban(seed: u64, rng: &mut impl rand::Rng) -> World {
    let facade = Material {
        base: [0.6, 0.28, 0.2],
        alt: [0.15, 0.2, 0.28],
        pattern: Pattern::Windows { w: 2.5, h: 3.0 },
        seed: seed32(rng),
    };
    let floor = Material {
        base: [0.27, 0.27, 0.29],
        alt: [0.85, 0.85, 0.8],
        pattern: Pattern::Grid { period: 6.0, width: 0.15 },
        seed: seed32(rng),
    };
    let mut w = base_world(EnvKind::Urban, seed, Vec2::new(16.0, 16.0), 12.0, facade, floor);
    w.fog = [0.75, 0.82, 0.9];
    w.fog_distance = 35.0;
    // Facades of varying colour just inside the walls, so the skyline is not uniform.
    for k in 0..8 {
        let side = k % 4;
        let along = range(rng, -12.0, 12.0);
        let len = range(rng, 2.0, 5.0);
        let c = match side {
            0 => Vec2::new(along, 16.6),
            1 => Vec2::new(along, -16.6),
            2 => Vec2::new(16.6, along),
            _ => Vec2::new(-16.6, along),
        };
        let (hx, hy) = if side < 2 { (len, 0.5) } else { (0.5, len) };
        let m = Material {
            base: hsv(range(rng, 0.0, 0.12), range(rng, 0.1, 0.5), range(rng, 0.5, 0.85)),
            alt: [0.12, 0.16, 0.22],
            pattern: if u01(rng) < 0.5 {
                Pattern::Windows { w: 2.0, h: 3.0 }
            } else {
                Pattern::Bricks { w: 0.4, h: 0.15 }
            },
            seed: seed32(rng),
        };
        w.obstacles.push(Obstacle {
            shape: rect(c, hx, hy, 0.0),
            height: range(rng, 8.0, 18.0),
            material: m,
        });
    }
    let place = |rng: &mut rand_pcg::Pcg64,
                 w: &mut World,
                 make: &dyn Fn(&mut rand_pcg::Pcg64, Vec2) -> Obstacle| {
        let c = Vec2::new(range(rng, -15.0, 15.0), range(rng, -15.0, 15.0));
        let o = make(rng, c);
        w.obstacles.push(o);
    };
    let mut local = rand_pcg::Pcg64::seed_from_u64(rng.random());
    for _ in 0..14 {
        place(&mut local, &mut w, &|rng, c| Obstacle {
            shape: Shape::Circle { c, r: range(rng, 0.15, 0.3) },
            height: range(rng, 3.5, 5.0),
            material: Material {
                base: [0.35, 0.24, 0.15],
                alt: hsv(range(rng, 0.22, 0.36), 0.6, 0.45),
                pattern: Pattern::Tree { split: range(rng, 1.6, 2.2) },
                seed: seed32(rng),
            },
        });
    }
    for _ in 0..8 {
        place(&mut local, &mut w, &|rng, c| Obstacle {
            shape: Shape::Circle { c, r: 0.1 },
            height: 4.0,
            material: Material::solid([0.15, 0.16, 0.17], 0.1, seed32(rng)),
        });
    }
    for _ in 0..7 {
        place(&mut local, &mut w, &|rng, c| {
            let angle = if u01(rng) < 0.5 { 0.0 } else { std::f32::consts::FRAC_PI_2 };
            Obstacle {
                shape: rect(c, 0.9, 2.1, angle),
                height: 1.45,
                material: Material {
                    base: hsv(u01(rng), range(rng, 0.6, 0.9), range(rng, 0.5, 0.9)),
                    alt: [0.1, 0.12, 0.15],
                    pattern: Pattern::StripesH { period: 1.0 },
                    seed: seed32(rng),
                },
            }
        });
    }
    for _ in 0..6 {
        place(&mut local, &mut w, &|rng, c| Obstacle {
            shape: rect(c, 0.8, 0.25, range(rng, 0.0, 3.2)),
            height: 0.5,
            material: Material {
                base: [0.5, 0.33, 0.18],
                alt: [0.2, 0.2, 0.2],
                pattern: Pattern::StripesH { period: 0.12 },
                seed: seed32(rng),
            },
        });
    }
    for _ in 0..10 {
        place(&mut local, &mut w, &|rng, c| Obstacle {
            shape: Shape::Circle { c, r: 0.12 },
            height: 0.9,
            material: Material {
                base: [0.75, 0.75, 0.72],
                alt: [0.85, 0.6, 0.1],
                pattern: Pattern::StripesH { period: 0.3 },
                seed: seed32(rng),
            },
        });
    }
    for _ in 0..5 {
        place(&mut local, &mut w, &|rng, c| Obstacle {
            shape: rect(c, range(rng, 0.5, 1.2), range(rng, 0.5, 1.2), 0.0),
            height: 0.6,
            material: Material::solid([0.62, 0.6, 0.56], 0.3, seed32(rng)),
        });
    }
    w
}

fn industrial(seed: u64, rng: &mut impl rand::Rng) -> World {
    let wall = Material {
        base: [0.45, 0.52, 0.58],
        alt: [0.32, 0.38, 0.44],
        pattern: Pattern::StripesV { period: 0.3 },
        seed: seed32(rng),
    };
    let floor = Material {
        base: [0.58, 0.57, 0.55],
        alt: [0.9, 0.75, 0.1],
        pattern: Pattern::Grid { period: 5.0, width: 0.12 },
        seed: seed32(rng),
    };
    let mut w = base_world(EnvKind::Industrial, seed, Vec2::new(15.0, 12.0), 6.0, wall, floor);
    w.ceiling = Some((6.0, [0.22, 0.22, 0.25]));
    w.fog = [0.4, 0.4, 0.42];
    w.fog_distance = 25.0;
    let mut local = rand_pcg::Pcg64::seed_from_u64(rng.random());
    let r = &mut local;
    let spot = |r: &mut rand_pcg::Pcg64| Vec2::new(range(r, -14.0, 14.0), range(r, -11.0, 11.0));
    for _ in 0..4 {
        let c = spot(r);
        let angle = if u01(r) < 0.5 { 0.0 } else { std::f32::consts::FRAC_PI_2 };
        let material = Material {
            base: [0.9, 0.45, 0.08],
            alt: [0.15, 0.25, 0.55],
            pattern: Pattern::StripesH { period: 0.6 },
            seed: seed32(r),
        };
        w.obstacles.push(Obstacle {
            shape: rect(c, range(r, 1.5, 3.0), 0.5, angle),
            height: 3.0,
            material,
        });
    }
    for _ in 0..12 {
        let c = spot(r);
        let material = Material {
            base: [0.72, 0.55, 0.32],
            alt: [0.4, 0.28, 0.15],
            pattern: Pattern::Planks { width: 0.14 },
            seed: seed32(r),
        };
        w.obstacles.push(Obstacle {
            shape: rect(c, range(r, 0.4, 0.7), range(r, 0.4, 0.6), range(r, -0.3, 0.3)),
            height: range(r, 0.3, 1.6),
            material,
        });
    }
    for _ in 0..12 {
        let c = spot(r);
        let base = if u01(r) < 0.5 { [0.1, 0.25, 0.7] } else { [0.75, 0.12, 0.1] };
        let material = Material {
            base,
            alt: [0.2, 0.2, 0.2],
            pattern: Pattern::StripesH { period: 0.3 },
            seed: seed32(r),
        };
        w.obstacles.push(Obstacle { shape: Shape::Circle { c, r: 0.3 }, height: 0.9, material });
    }
    for _ in 0..6 {
        let c = spot(r);
        let material = Material {
            base: [0.95, 0.8, 0.05],
            alt: [0.08, 0.08, 0.08],
            pattern: Pattern::Hazard { period: 0.3 },
            seed: seed32(r),
        };
        w.obstacles.push(Obstacle { shape: rect(c, 0.25, 0.25, 0.0), height: 6.0, material });
    }
    for _ in 0..3 {
        let c = spot(r);
        let material = Material::solid([0.95, 0.72, 0.05], 0.15, seed32(r));
        w.obstacles.push(Obstacle {
            shape: rect(c, 0.6, 1.1, range(r, 0.0, 3.2)),
            height: 2.1,
            material,
        });
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_world_other_seed_other_world() {
        for env in EnvKind::ALL {
            assert_eq!(World::generate(env, 7), World::generate(env, 7));
            assert_ne!(World::generate(env, 7).obstacles, World::generate(env, 8).obstacles);
        }
    }

    #[test]
    fn rect_distance_and_intersection() {
        let s = rect(Vec2::new(0.0, 5.0), 1.0, 0.5, 0.0);
        assert!((s.distance(Vec2::new(0.0, 3.0)) - 1.5).abs() < 1e-5);
        assert!(s.distance(Vec2::new(0.0, 5.0)) < 0.0);
        let hit = s.intersect(Vec2::default(), Vec2::new(0.0, 1.0)).unwrap();
        assert!((hit.t - 4.5).abs() < 1e-5 && (hit.normal.y + 1.0).abs() < 1e-5);
        assert!(s.intersect(Vec2::default(), Vec2::new(0.0, -1.0)).is_none());
        let rotated = rect(Vec2::new(0.0, 5.0), 1.0, 0.5, std::f32::consts::FRAC_PI_2);
        assert!(
            (rotated.intersect(Vec2::default(), Vec2::new(0.0, 1.0)).unwrap().t - 4.0).abs() < 1e-5
        );
    }

    #[test]
    fn circle_intersection() {
        let s = Shape::Circle { c: Vec2::new(0.0, 3.0), r: 1.0 };
        assert!((s.intersect(Vec2::default(), Vec2::new(0.0, 1.0)).unwrap().t - 2.0).abs() < 1e-5);
        assert!(s.intersect(Vec2::default(), Vec2::new(1.0, 0.0)).is_none());
    }

    #[test]
    fn collisions_happen_at_the_footprint_edge() {
        let mut w = World::empty(EnvKind::Room, 10.0);
        let m = Material::solid([1.0; 3], 0.0, 0);
        w.obstacles.push(Obstacle {
            shape: Shape::Circle { c: Vec2::new(0.0, 3.0), r: 0.5 },
            height: 1.0,
            material: m,
        });
        w.obstacles.push(Obstacle {
            shape: rect(Vec2::new(4.0, 0.0), 1.0, 0.5, 0.0),
            height: 0.4,
            material: m,
        });
        let r = 0.25;
        // Approaching the cylinder along y: free until the footprint, not the centre, touches.
        assert!(!w.collides(Vec2::new(0.0, 3.0 - 0.5 - r - 0.01), r, 0.0));
        assert!(w.collides(Vec2::new(0.0, 3.0 - 0.5 - r + 0.01), r, 0.0));
        // The box's long side is 1 m from its centre along x.
        assert!(!w.collides(Vec2::new(4.0 - 1.0 - r - 0.01, 0.0), r, 0.0));
        assert!(w.collides(Vec2::new(4.0 - 1.0 - r + 0.01, 0.0), r, 0.0));
        // A drone (collides only above 0.8 m) flies over the 0.4 m box but not the cylinder.
        assert!(!w.collides(Vec2::new(4.0, 0.0), r, 0.8));
        assert!(w.collides(Vec2::new(0.0, 3.0), r, 0.8));
        // Leaving the walkable area is a collision too.
        assert!(w.collides(Vec2::new(9.9, 0.0), r, 0.0));
    }

    #[test]
    fn free_poses_are_free() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        for env in EnvKind::ALL {
            let w = World::generate(env, 11);
            for _ in 0..50 {
                let p = w.random_free_pose(0.3, 0.0, &mut rng);
                assert!(!w.collides(p.position(), 0.3 + FREE_MARGIN - 1e-3, 0.0));
            }
        }
    }

    #[test]
    fn unknown_env_lists_valid_names() {
        let e = "moon".parse::<EnvKind>().unwrap_err().to_string();
        assert!(e.contains("moon") && e.contains("industrial"), "{e}");
    }
}
