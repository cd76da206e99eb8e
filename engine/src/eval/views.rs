//! Test-time views of each image: the ensembles behind `--ensemble` ([`super::device::Ensemble`]).
//! Each view is the image transformed together with the geometry of every sampled path, so that
//! the perception model judges the same question ("does this path through this world collide?")
//! a second, third or fourth way; a step's collision probability is the largest of the views'.
//!
//! - **Mirror**: the image mirrored left-right and each path mirrored (x and yaw negated). A
//!   static world mirrored is as plausible a world; where the two answers disagree the model
//!   is guessing.
//! - **Zoom** ([`ZOOM`]): the image magnified about its centre. For a pinhole camera with no
//!   pitch that is exactly the image the camera would take of the world squeezed [`ZOOM`] times
//!   along the optical axis (a point at lateral `x`, depth `y`, height `z` is seen where `x,
//!   y / ZOOM, z` would be), so each path is squeezed the same way: forward offsets divided by
//!   [`ZOOM`], headings bent to match. The far steps of a path, where the model is weak (its
//!   AUC falls from 0.97 at steps 1-5 to 0.87 at step 10), become nearer steps of the squeezed
//!   path, where it is reliable. The zoomed views judge only the steps from [`ZOOM_FROM`] on:
//!   on the near ones the image as taken is the better judge (on dev worlds the plain car
//!   collided four times as often when the zoomed views judged every step).
//!
//! Views are laid out in embedding order: the image as taken, then mirrored, then zoomed, then
//! zoomed and mirrored (those that are on). An evaluator is built with a set of views and embeds
//! every image in all of them; each request names the views that judge it
//! ([`super::EvalRequest::views`]), so that one server judges each robot in the views tuned for
//! it ([`crate::models::RobotModel::views`], from its serving profile). The CPU evaluator ([`super::cpu`]) and the shaders
//! (`rollout.wgsl`'s `head`) apply the same path transforms; both encode the transformed images
//! with the functions here. Why these views: docs/decisions/.

/// The zoom view's magnification (chosen on dev worlds: 1.5 against 2, docs/RESULTS.md).
pub const ZOOM: f32 = 1.5;

/// The first step (0-based) the zoomed views judge; the nearer steps keep the other views'
/// probabilities (chosen on dev worlds, docs/RESULTS.md).
pub const ZOOM_FROM: usize = 4;

/// Which views are judged besides the image as taken.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Views {
    /// The mirrored views.
    pub mirror: bool,
    /// The zoomed views.
    pub zoom: bool,
}

/// One view: how its image and its paths are transformed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct View {
    /// Mirrored left-right.
    pub mirror: bool,
    /// Zoomed [`ZOOM`] times.
    pub zoom: bool,
}

impl Views {
    /// The image as taken, alone.
    pub const ONE: Views = Views { mirror: false, zoom: false };

    /// Every view there is: as a request's views ([`super::EvalRequest::views`]), all that
    /// the evaluator judges.
    pub const ALL: Views = Views { mirror: true, zoom: true };

    /// The views both sets hold.
    pub fn and(self, other: Views) -> Views {
        Views { mirror: self.mirror && other.mirror, zoom: self.zoom && other.zoom }
    }

    /// Whether `view` is among these (the image as taken always is).
    pub fn holds(self, view: View) -> bool {
        (!view.mirror || self.mirror) && (!view.zoom || self.zoom)
    }

    /// How many views: 1, 2 or 4.
    pub fn count(self) -> usize {
        (1 + self.mirror as usize) * (1 + self.zoom as usize)
    }

    /// The views in embedding order (module docs).
    pub fn list(self) -> Vec<View> {
        let zooms: &[bool] = if self.zoom { &[false, true] } else { &[false] };
        let mirrors: &[bool] = if self.mirror { &[false, true] } else { &[false] };
        zooms
            .iter()
            .flat_map(|&zoom| mirrors.iter().map(move |&mirror| View { mirror, zoom }))
            .collect()
    }

    /// What an evaluator's backend name gets appended: `""`, `+mirror`, `+zoom` or
    /// `+mirror+zoom`.
    pub fn suffix(self) -> &'static str {
        match (self.mirror, self.zoom) {
            (false, false) => "",
            (true, false) => "+mirror",
            (false, true) => "+zoom",
            (true, true) => "+mirror+zoom",
        }
    }

    /// The backend name of an evaluator built with these views (`cpu+mirror+zoom`,
    /// `gpu+mirror+zoom: <adapter>`) as it reads for a request judged in `judged` (those of them
    /// these hold): `cpu+mirror` for a robot the zoomed views do not judge.
    pub fn backend_judging(self, backend: &str, judged: Views) -> String {
        backend.replacen(self.suffix(), judged.and(self).suffix(), 1)
    }
}

impl View {
    /// Whether this is the image as taken.
    pub fn is_identity(self) -> bool {
        !self.mirror && !self.zoom
    }

    /// Whether this view's probability counts at step `t` (0-based): every step, or for the
    /// zoomed views the steps from [`ZOOM_FROM`] on.
    pub fn judges(self, t: usize) -> bool {
        !self.zoom || t >= ZOOM_FROM
    }

    /// `frame` (`[rows][cols][3]` bytes) as this view sees it, into `out` (resized).
    pub fn frame(self, frame: &[u8], rows: usize, cols: usize, out: &mut Vec<u8>) {
        out.resize(frame.len(), 0);
        match (self.zoom, self.mirror) {
            (false, false) => out.copy_from_slice(frame),
            (false, true) => mirror_frame(frame, rows, cols, out),
            (true, false) => zoom_frame(frame, rows, cols, ZOOM, out),
            (true, true) => {
                zoom_frame(frame, rows, cols, ZOOM, out);
                mirror_in_place(out, cols);
            }
        }
    }

    /// Pose changes `[K][H][3]` (x left, y forward, unwrapped yaw) as this view sees them,
    /// into `out` (resized): mirrored (x and yaw negated) and/or squeezed (y divided by
    /// [`ZOOM`], headings by [`squeeze_yaw`]).
    pub fn poses(self, dp: &[f32], h: usize, out: &mut Vec<f32>) {
        out.clear();
        let flip = if self.mirror { -1.0 } else { 1.0 };
        for seq in dp.chunks(h * 3) {
            let mut prev = 0.0f32;
            for p in seq.chunks_exact(3) {
                let (y, yaw) = if self.zoom {
                    let yaw = squeeze_yaw(p[2], prev);
                    prev = yaw;
                    (p[1] / ZOOM, yaw)
                } else {
                    (p[1], p[2])
                };
                out.extend([flip * p[0], y, flip * yaw]);
            }
        }
    }
}

/// A heading `yaw` (unwrapped; direction `(-sin, cos)` in x-left, y-forward coordinates) in
/// the world squeezed [`ZOOM`] times along y, on the branch nearest `prev` (the previous step's
/// squeezed heading), so that a sequence stays continuous. Headings straight ahead, sideways
/// or behind keep their value; the others bend away from straight ahead.
pub fn squeeze_yaw(yaw: f32, prev: f32) -> f32 {
    let q = yaw.sin().atan2(yaw.cos() / ZOOM);
    let tau = std::f32::consts::TAU;
    q + ((prev - q) / tau + 0.5).floor() * tau
}

/// `out` = `frame` (`[rows][cols][3]` bytes) mirrored left-right.
pub fn mirror_frame(frame: &[u8], rows: usize, cols: usize, out: &mut [u8]) {
    for r in 0..rows {
        let (src, dst) = (&frame[r * cols * 3..(r + 1) * cols * 3], &mut out[r * cols * 3..]);
        for c in 0..cols {
            dst[c * 3..c * 3 + 3].copy_from_slice(&src[(cols - 1 - c) * 3..(cols - c) * 3]);
        }
    }
}

/// `frame` (`[rows][cols][3]` bytes) mirrored left-right where it lies: each row's bytes
/// reversed, then each pixel's three channels put back in order.
fn mirror_in_place(frame: &mut [u8], cols: usize) {
    for row in frame.chunks_exact_mut(cols * 3) {
        row.reverse();
        row.chunks_exact_mut(3).for_each(<[u8]>::reverse);
    }
}

/// `out` = `frame` (`[rows][cols][3]` bytes) magnified `factor` times about its centre
/// (bilinear; the output's pixel centre at normalised position `t` samples the input at
/// `t / factor`).
pub fn zoom_frame(frame: &[u8], rows: usize, cols: usize, factor: f32, out: &mut [u8]) {
    let source = |i: usize, n: usize| {
        let t = ((i as f32 + 0.5) / n as f32 * 2.0 - 1.0) / factor;
        let p = ((t + 1.0) * 0.5 * n as f32 - 0.5).clamp(0.0, (n - 1) as f32);
        let i0 = p.floor() as usize;
        (i0, (i0 + 1).min(n - 1), p - i0 as f32)
    };
    let columns: Vec<(usize, usize, f32)> = (0..cols).map(|c| source(c, cols)).collect();
    for r in 0..rows {
        let (r0, r1, fr) = source(r, rows);
        for (c, &(c0, c1, fc)) in columns.iter().enumerate() {
            for ch in 0..3 {
                let px = |rr: usize, cc: usize| frame[(rr * cols + cc) * 3 + ch] as f32;
                let top = px(r0, c0) + (px(r0, c1) - px(r0, c0)) * fc;
                let bottom = px(r1, c0) + (px(r1, c1) - px(r1, c0)) * fc;
                out[(r * cols + c) * 3 + ch] = (top + (bottom - top) * fr).round() as u8;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f32::consts::{FRAC_PI_2, FRAC_PI_4, TAU};

    #[test]
    fn views_come_in_embedding_order() {
        let all = Views { mirror: true, zoom: true };
        let v = |mirror, zoom| View { mirror, zoom };
        assert_eq!(
            all.list(),
            vec![v(false, false), v(true, false), v(false, true), v(true, true)]
        );
        assert_eq!(
            Views { mirror: false, zoom: true }.list(),
            vec![v(false, false), v(false, true)]
        );
        assert_eq!(Views::ONE.list(), vec![View::default()]);
        assert_eq!([Views::ONE.count(), all.count()], [1, 4]);
        assert_eq!(all.suffix(), "+mirror+zoom");
        // A request's views within an evaluator's: the image as taken is always judged.
        let mirror = Views { mirror: true, zoom: false };
        assert_eq!(Views::ALL.and(mirror), mirror);
        let judged: Vec<View> = all.list().into_iter().filter(|&w| mirror.holds(w)).collect();
        assert_eq!(judged, vec![v(false, false), v(true, false)]);
        assert!(Views::ONE.holds(View::default()) && !Views::ONE.holds(v(false, true)));
    }

    #[test]
    fn a_backend_name_says_the_views_that_judged() {
        let gpu = "gpu+mirror+zoom: NVIDIA H100";
        let mirror = Views { mirror: true, zoom: false };
        assert_eq!(Views::ALL.backend_judging(gpu, mirror), "gpu+mirror: NVIDIA H100");
        assert_eq!(Views::ALL.backend_judging(gpu, Views::ALL), gpu);
        assert_eq!(mirror.backend_judging("cpu+mirror", Views::ALL), "cpu+mirror");
        assert_eq!(Views::ONE.backend_judging("cpu", Views::ALL), "cpu");
    }

    #[test]
    fn a_zoom_keeps_the_centre_and_widens_what_is_near_it() {
        let (rows, cols) = (6, 8);
        let im: Vec<u8> = (0..rows * cols * 3).map(|i| (i * 7 % 251) as u8).collect();
        let mut out = vec![0; im.len()];
        zoom_frame(&im, rows, cols, 1.0, &mut out);
        assert_eq!(out, im, "a zoom of 1 is the image");
        // A left-to-right ramp: still monotone, and flatter (the ends come in from the edges).
        let ramp: Vec<u8> = (0..rows * cols * 3).map(|i| ((i / 3) % cols * 30) as u8).collect();
        zoom_frame(&ramp, rows, cols, 2.0, &mut out);
        let row: Vec<u8> = (0..cols).map(|c| out[c * 3]).collect();
        assert!(row.windows(2).all(|w| w[0] <= w[1]), "{row:?}");
        assert!(row[0] > ramp[0] && row[cols - 1] < ramp[(cols - 1) * 3], "{row:?}");
        // Symmetric about the centre: mirroring commutes with zooming.
        let (mut a, mut b, mut t) = (vec![0; im.len()], vec![0; im.len()], vec![0; im.len()]);
        zoom_frame(&im, rows, cols, ZOOM, &mut t);
        mirror_frame(&t, rows, cols, &mut a);
        mirror_frame(&im, rows, cols, &mut t);
        zoom_frame(&t, rows, cols, ZOOM, &mut b);
        assert_eq!(a, b);
        // The zoomed-and-mirrored view (mirrored in place) is the same image.
        let mut v = Vec::new();
        View { mirror: true, zoom: true }.frame(&im, rows, cols, &mut v);
        assert_eq!(v, a);
    }

    #[test]
    fn squeezed_paths_divide_forward_offsets_and_bend_headings_to_match() {
        let zoom = View { mirror: false, zoom: true };
        let mut out = Vec::new();
        // Straight ahead: only y changes.
        zoom.poses(&[0.0, 3.0, 0.0, 0.5, 6.0, 0.0], 2, &mut out);
        assert_eq!(out, vec![0.0, 2.0, 0.0, 0.5, 4.0, 0.0]);
        // 45 degrees: the forward part of the heading shrinks, so it turns further: atan(1.5).
        zoom.poses(&[0.0, 0.0, FRAC_PI_4], 1, &mut out);
        assert!((out[2] - ZOOM.atan()).abs() < 1e-5, "{out:?}");
        // A full loop stays continuous and ends a full turn round; sideways stays sideways.
        let turn: Vec<f32> = (1..=8).flat_map(|i| [0.0, 0.0, i as f32 * TAU / 8.0]).collect();
        zoom.poses(&turn, 8, &mut out);
        let yaws: Vec<f32> = out.chunks(3).map(|p| p[2]).collect();
        assert!(yaws.windows(2).all(|w| w[1] > w[0]), "{yaws:?}");
        assert!((yaws[1] - FRAC_PI_2).abs() < 1e-5 && (yaws[7] - TAU).abs() < 1e-4, "{yaws:?}");
        // Both: the squeezed path mirrored.
        let both = View { mirror: true, zoom: true };
        let mut m = Vec::new();
        both.poses(&turn, 8, &mut m);
        let expect: Vec<f32> = out.chunks(3).flat_map(|p| [-p[0], p[1], -p[2]]).collect();
        assert_eq!(m, expect);
    }
}
