//! Pictures for people: the camera image scaled up, and a top-down map of a world with a
//! robot, its footprint and its field of view. Maps draw world `x` growing to the *left* so
//! that a robot's right is on the right of the picture (see [`crate::geometry`]).

use std::path::Path;

use crate::camera::{IMAGE_HEIGHT, IMAGE_WIDTH};
use crate::geometry::{Pose, Vec2};
use crate::robot::RobotSpec;
use crate::world::World;

/// An RGB raster.
#[derive(Clone, Debug)]
pub struct Canvas {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Row-major RGB bytes.
    pub pixels: Vec<u8>,
}

impl Canvas {
    /// A canvas filled with one colour.
    pub fn new(width: usize, height: usize, fill: [u8; 3]) -> Self {
        Self { width, height, pixels: fill.repeat(width * height) }
    }

    /// Sets one pixel (ignored outside the canvas).
    pub fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            let i = (y as usize * self.width + x as usize) * 3;
            self.pixels[i..i + 3].copy_from_slice(&c);
        }
    }

    /// Draws a line of the given thickness (in pixels).
    pub fn line(&mut self, a: (f32, f32), b: (f32, f32), c: [u8; 3], thickness: i64) {
        let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
        for i in 0..=n {
            let f = i as f32 / n as f32;
            let (x, y) = (a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1));
            for dx in -thickness / 2..=thickness / 2 {
                for dy in -thickness / 2..=thickness / 2 {
                    self.put(x.round() as i64 + dx, y.round() as i64 + dy, c);
                }
            }
        }
    }

    /// Writes a PNG.
    ///
    /// # Errors
    /// I/O or encoding errors, with the path.
    pub fn save_png(&self, path: &Path) -> anyhow::Result<()> {
        use anyhow::Context;
        let file =
            std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?;
        let mut enc =
            png::Encoder::new(std::io::BufWriter::new(file), self.width as u32, self.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().with_context(|| format!("writing {}", path.display()))?;
        w.write_image_data(&self.pixels).with_context(|| format!("writing {}", path.display()))?;
        w.finish().with_context(|| format!("writing {}", path.display()))?;
        Ok(())
    }
}

/// The camera image scaled up `scale` times (nearest neighbour).
pub fn upscale(image: &[u8], scale: usize) -> Canvas {
    let mut c = Canvas::new(IMAGE_WIDTH * scale, IMAGE_HEIGHT * scale, [0, 0, 0]);
    for y in 0..c.height {
        for x in 0..c.width {
            let s = ((y / scale) * IMAGE_WIDTH + x / scale) * 3;
            let d = (y * c.width + x) * 3;
            c.pixels[d..d + 3].copy_from_slice(&image[s..s + 3]);
        }
    }
    c
}

/// Maps world coordinates to pixels of a top-down map.
#[derive(Clone, Copy, Debug)]
pub struct MapProjection {
    /// World bounds shown (with a margin).
    pub min: Vec2,
    /// World bounds shown (with a margin).
    pub max: Vec2,
    /// Pixels per metre.
    pub scale: f32,
}

impl MapProjection {
    /// A projection of `world` at most `max_pixels` on its long side.
    pub fn fit(world: &World, max_pixels: usize) -> Self {
        let margin = Vec2::new(1.0, 1.0);
        let (min, max) = (world.min - margin, world.max + margin);
        let size = max - min;
        Self { min, max, scale: max_pixels as f32 / size.x.max(size.y) }
    }

    /// Canvas size.
    pub fn size(&self) -> (usize, usize) {
        let s = self.max - self.min;
        ((s.x * self.scale).ceil() as usize, (s.y * self.scale).ceil() as usize)
    }

    /// Pixel of a world point (x grows leftwards, y upwards).
    pub fn to_px(&self, p: Vec2) -> (f32, f32) {
        ((self.max.x - p.x) * self.scale, (self.max.y - p.y) * self.scale)
    }

    /// World point at the centre of a pixel.
    pub fn to_world(&self, px: usize, py: usize) -> Vec2 {
        Vec2::new(
            self.max.x - (px as f32 + 0.5) / self.scale,
            self.max.y - (py as f32 + 0.5) / self.scale,
        )
    }
}

fn to_u8(c: [f32; 3]) -> [u8; 3] {
    c.map(|v| (v.clamp(0.0, 1.0) * 255.0) as u8)
}

/// Draws the world from above: floor, obstacles in their base colours (taller ones darker
/// outlines), the walkable area's edge.
pub fn draw_world(world: &World, max_pixels: usize) -> (Canvas, MapProjection) {
    let proj = MapProjection::fit(world, max_pixels);
    let (w, h) = proj.size();
    let mut canvas = Canvas::new(w, h, [40, 40, 40]);
    for py in 0..h {
        for px in 0..w {
            let p = proj.to_world(px, py);
            let inside = p.x >= world.min.x
                && p.x <= world.max.x
                && p.y >= world.min.y
                && p.y <= world.max.y;
            let mut colour =
                if inside { to_u8(world.floor.sample(p.x, p.y)) } else { [40, 40, 40] };
            // Later obstacles are drawn over earlier ones; walls come first.
            for o in &world.obstacles {
                let d = o.shape.distance(p);
                if d <= 0.0 {
                    colour =
                        if d > -1.5 / proj.scale { [20, 20, 20] } else { to_u8(o.material.base) };
                }
            }
            let i = (py * w + px) * 3;
            canvas.pixels[i..i + 3].copy_from_slice(&colour);
        }
    }
    (canvas, proj)
}

/// Draws a robot: footprint circle, heading and field-of-view rays.
pub fn draw_robot(
    canvas: &mut Canvas,
    proj: &MapProjection,
    spec: &RobotSpec,
    pose: Pose,
    colour: [u8; 3],
) {
    let c = proj.to_px(pose.position());
    let r = spec.footprint_radius * proj.scale;
    let steps = 48;
    for i in 0..steps {
        let (a0, a1) = (
            i as f32 / steps as f32 * std::f32::consts::TAU,
            (i + 1) as f32 / steps as f32 * std::f32::consts::TAU,
        );
        canvas.line(
            (c.0 + r * a0.cos(), c.1 + r * a0.sin()),
            (c.0 + r * a1.cos(), c.1 + r * a1.sin()),
            colour,
            2,
        );
    }
    let half = spec.camera.hfov_deg.to_radians() * 0.5;
    for (angle, len, col) in
        [(0.0, 1.2, colour), (-half, 4.0, [255, 255, 255]), (half, 4.0, [255, 255, 255])]
    {
        let tip = pose.position() + Vec2::heading(pose.yaw + angle) * len;
        canvas.line(c, proj.to_px(tip), col, 2);
    }
}

/// Draws a polyline of poses (a trajectory).
pub fn draw_path(canvas: &mut Canvas, proj: &MapProjection, path: &[Pose], colour: [u8; 3]) {
    for w in path.windows(2) {
        canvas.line(proj.to_px(w[0].position()), proj.to_px(w[1].position()), colour, 2);
    }
}
