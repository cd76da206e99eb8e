//! Geodesic distances in a world, for judging navigation: the length of the shortest
//! collision-free path of a circular footprint from a start to a goal region, on an
//! 8-connected occupancy grid (Dijkstra from the goal region outwards). It gives the
//! "shortest path" of SPL (success weighted by path length) and tells a scenario whose goal no
//! path reaches. It ignores the robot's dynamics (a car that cannot turn left still gets the
//! grid's shortest path), as SPL does by definition.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

use crate::geometry::Vec2;
use crate::world::World;

/// Geodesic distance to a goal region over a grid of the world.
#[derive(Clone, Debug)]
pub struct DistanceField {
    min: Vec2,
    res: f32,
    width: usize,
    height: usize,
    /// Metres to the goal region per cell; infinite where occupied or cut off.
    dist: Vec<f32>,
}

#[derive(Clone, Copy, PartialEq)]
struct Entry(f32, usize);

impl Eq for Entry {}

impl PartialOrd for Entry {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}

impl Ord for Entry {
    fn cmp(&self, other: &Self) -> Ordering {
        // Min-heap on the distance.
        other.0.total_cmp(&self.0).then(other.1.cmp(&self.1))
    }
}

impl DistanceField {
    /// Distances to the disc `(goal, goal_radius)` for a footprint of `radius` that collides
    /// with obstacles taller than `above`, on a grid of `res` metres.
    pub fn to_goal(
        world: &World,
        goal: Vec2,
        goal_radius: f32,
        radius: f32,
        above: f32,
        res: f32,
    ) -> Self {
        let size = world.max - world.min;
        let width = (size.x / res).ceil().max(1.0) as usize;
        let height = (size.y / res).ceil().max(1.0) as usize;
        let centre = |i: usize, j: usize| {
            Vec2::new(world.min.x + (i as f32 + 0.5) * res, world.min.y + (j as f32 + 0.5) * res)
        };
        let free: Vec<bool> = (0..width * height)
            .map(|c| !world.collides(centre(c % width, c / width), radius, above))
            .collect();
        let mut dist = vec![f32::INFINITY; width * height];
        let mut heap = BinaryHeap::new();
        for (c, d) in dist.iter_mut().enumerate() {
            if free[c] && (centre(c % width, c / width) - goal).norm() <= goal_radius {
                *d = 0.0;
                heap.push(Entry(0.0, c));
            }
        }
        let diag = std::f32::consts::SQRT_2 * res;
        while let Some(Entry(d, c)) = heap.pop() {
            if d > dist[c] {
                continue;
            }
            let (i, j) = ((c % width) as i64, (c / width) as i64);
            for (di, dj) in [(-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)] {
                let (ni, nj) = (i + di, j + dj);
                if ni < 0 || nj < 0 || ni >= width as i64 || nj >= height as i64 {
                    continue;
                }
                let n = nj as usize * width + ni as usize;
                if !free[n] {
                    continue;
                }
                // A diagonal step may not cut the corner of an occupied cell.
                if di != 0
                    && dj != 0
                    && (!free[j as usize * width + ni as usize]
                        || !free[nj as usize * width + i as usize])
                {
                    continue;
                }
                let nd = d + if di != 0 && dj != 0 { diag } else { res };
                if nd < dist[n] {
                    dist[n] = nd;
                    heap.push(Entry(nd, n));
                }
            }
        }
        Self { min: world.min, res, width, height, dist }
    }

    /// Geodesic metres from `p` to the goal region; infinite when `p` is outside the grid, in
    /// an occupied cell, or no path reaches the goal.
    pub fn at(&self, p: Vec2) -> f32 {
        let (fi, fj) = ((p.x - self.min.x) / self.res, (p.y - self.min.y) / self.res);
        if fi < 0.0 || fj < 0.0 {
            return f32::INFINITY;
        }
        let (i, j) = (fi as usize, fj as usize);
        if i >= self.width || j >= self.height {
            return f32::INFINITY;
        }
        self.dist[j * self.width + i]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::world::{EnvKind, Obstacle, Shape};

    #[test]
    fn open_floor_gives_the_straight_line_and_a_wall_the_way_around() {
        let mut w = World::empty(EnvKind::Room, 5.0);
        let goal = Vec2::new(0.0, 4.0);
        let f = DistanceField::to_goal(&w, goal, 0.5, 0.2, 0.0, 0.05);
        let d = f.at(Vec2::new(0.0, -4.0));
        // 7.5 m straight to the region's edge, within the grid's error.
        assert!((d - 7.5).abs() < 0.3, "{d}");
        // A wall across the middle with a gap at the right end: the path goes around.
        let wall = w.obstacles[0];
        w.obstacles.push(Obstacle {
            shape: Shape::Rect { c: Vec2::new(-1.0, 0.0), half: Vec2::new(4.0, 0.1), angle: 0.0 },
            ..wall
        });
        let f = DistanceField::to_goal(&w, goal, 0.5, 0.2, 0.0, 0.05);
        let around = f.at(Vec2::new(0.0, -4.0));
        assert!(around > 9.0 && around.is_finite(), "{around}");
        // Closed off entirely: unreachable.
        w.obstacles.push(Obstacle {
            shape: Shape::Rect { c: Vec2::new(4.0, 0.0), half: Vec2::new(1.2, 0.1), angle: 0.0 },
            ..wall
        });
        let f = DistanceField::to_goal(&w, goal, 0.5, 0.2, 0.0, 0.05);
        assert!(f.at(Vec2::new(0.0, -4.0)).is_infinite());
        assert!(f.at(Vec2::new(50.0, 0.0)).is_infinite());
    }
}
