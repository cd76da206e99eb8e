//! The zoomed view's geometry against the simulator's camera: magnifying an image `ZOOM` times
//! about its centre must show what the camera would see of the world squeezed `ZOOM` times
//! along its optical axis (hint_engine::eval::views), which is what lets the ensemble judge each
//! path squeezed the same way. A red box whose front face is 5.5 m ahead, zoomed, has to cover
//! the pixels of a box whose front face is 5.5 / ZOOM m ahead, seen plainly.

use hint_engine::eval::views::{View, ZOOM};
use hint_sim::texture::Material;
use hint_sim::world::{Obstacle, Shape};
use hint_sim::{Camera, EnvKind, IMAGE_HEIGHT, IMAGE_WIDTH, Pose, RobotKind, Vec2, World};

/// An empty room with one red box, its front face `front` m ahead of the origin, 2 m wide,
/// `depth` m deep and 1.2 m tall, seen from the origin facing it (y forward).
fn red_box(front: f32, depth: f32) -> Vec<u8> {
    let mut w = World::empty(EnvKind::Room, 20.0);
    w.obstacles.push(Obstacle {
        shape: Shape::Rect {
            c: Vec2::new(0.0, front + depth * 0.5),
            half: Vec2::new(1.0, depth * 0.5),
            angle: 0.0,
        },
        height: 1.2,
        material: Material::solid([1.0, 0.0, 0.0], 0.0, 0),
    });
    w.fog_distance = 1e6;
    let spec = RobotKind::Car.spec();
    let mut img = vec![0u8; hint_sim::IMAGE_BYTES];
    Camera::new(spec.camera).render(&w, Pose::new(0.0, 0.0, 0.0), spec.camera.height, &mut img);
    img
}

/// Rows and columns (first, last) of the red pixels.
fn red_extent(img: &[u8]) -> ([usize; 2], [usize; 2]) {
    let red = |p: &[u8]| p[0] > 30 && p[1] < 12 && p[2] < 12;
    let (mut rows, mut cols) = ([usize::MAX, 0], [usize::MAX, 0]);
    for r in 0..IMAGE_HEIGHT {
        for c in 0..IMAGE_WIDTH {
            if red(&img[(r * IMAGE_WIDTH + c) * 3..][..3]) {
                rows = [rows[0].min(r), rows[1].max(r)];
                cols = [cols[0].min(c), cols[1].max(c)];
            }
        }
    }
    (rows, cols)
}

#[test]
fn the_zoomed_image_is_the_world_squeezed_along_the_optical_axis() {
    let far = red_box(5.5, 1.0);
    let mut zoomed = Vec::new();
    View { mirror: false, zoom: true }.frame(&far, IMAGE_HEIGHT, IMAGE_WIDTH, &mut zoomed);
    let near = red_box(5.5 / ZOOM, 1.0 / ZOOM);
    let (zr, zc) = red_extent(&zoomed);
    let (nr, nc) = red_extent(&near);
    let (fr, fc) = red_extent(&far);
    // Bilinear edges blend with the background: allow a pixel.
    for (z, n) in [(zr, nr), (zc, nc)] {
        assert!(z[0].abs_diff(n[0]) <= 1 && z[1].abs_diff(n[1]) <= 1, "zoomed {z:?} vs near {n:?}");
    }
    // And it is not the far box as it was: the zoom made it wider.
    assert!(zc[1] - zc[0] > fc[1] - fc[0] + 3, "zoomed {zc:?} vs far {fc:?}");
    assert!(zr[1] - zr[0] > fr[1] - fr[0], "zoomed {zr:?} vs far {fr:?}");
}
