//! Geometry of a picture: 1σ ellipses of covariances and the world-to-pixel mapping.

/// The 1σ ellipse of a 2×2 covariance: semi-axes (square roots of the eigenvalues) and the angle
/// of the major axis from +x, counter-clockwise, in (−π/2, π/2].
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Ellipse {
    pub(crate) major: f32,
    pub(crate) minor: f32,
    pub(crate) angle: f32,
}

impl Ellipse {
    /// Eigen-decomposition of the symmetric part of `c` (negative eigenvalues, from numerical noise
    /// or a broken predictor, are clamped to 0).
    pub(crate) fn of_cov(c: [[f32; 2]; 2]) -> Ellipse {
        let (a, b, d) = (c[0][0] as f64, 0.5 * (c[0][1] as f64 + c[1][0] as f64), c[1][1] as f64);
        let mid = 0.5 * (a + d);
        let rad = (0.25 * (a - d) * (a - d) + b * b).sqrt();
        let (l1, l2) = (mid + rad, mid - rad);
        let angle = if rad == 0.0 { 0.0 } else { 0.5 * (2.0 * b).atan2(a - d) };
        Ellipse { major: l1.max(0.0).sqrt() as f32, minor: l2.max(0.0).sqrt() as f32, angle: angle as f32 }
    }

    /// `n` points around the ellipse centred at `centre` (world coordinates), closed.
    pub(crate) fn outline(&self, centre: [f32; 2], n: usize) -> Vec<(f64, f64)> {
        let (s, c) = (self.angle as f64).sin_cos();
        (0..=n)
            .map(|k| {
                let t = std::f64::consts::TAU * k as f64 / n as f64;
                let (u, v) = (self.major as f64 * t.cos(), self.minor as f64 * t.sin());
                (centre[0] as f64 + c * u - s * v, centre[1] as f64 + s * u + c * v)
            })
            .collect()
    }
}

/// The fixed world-to-pixel mapping of an episode: equal x/y scale, y up, the map starting at
/// pixel row `top`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct View {
    /// World x at the left edge and y at the top edge, metres.
    pub(super) x0: f64,
    pub(super) y1: f64,
    /// Pixels per metre.
    pub(super) scale: f64,
    pub(super) width: u32,
    pub(super) height: u32,
    pub(super) top: u32,
}

impl View {
    /// Frames `points` with `margin` metres around, the longer side `size` pixels; the shorter
    /// side is widened to at least 3/5 of the longer so that text and legend fit.
    pub(super) fn fit(points: &[[f32; 2]], margin: f64, size: u32, top: u32) -> View {
        let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
        for p in points {
            for a in 0..2 {
                lo[a] = lo[a].min(p[a] as f64);
                hi[a] = hi[a].max(p[a] as f64);
            }
        }
        if !lo[0].is_finite() {
            (lo, hi) = ([0.0; 2], [0.0; 2]);
        }
        let mut ext = [hi[0] - lo[0] + 2.0 * margin, hi[1] - lo[1] + 2.0 * margin];
        let centre = [0.5 * (lo[0] + hi[0]), 0.5 * (lo[1] + hi[1])];
        let longest = ext[0].max(ext[1]).max(1.0);
        for e in &mut ext {
            *e = e.max(0.6 * longest);
        }
        let scale = size as f64 / longest;
        let width = (ext[0] * scale).round().max(1.0) as u32;
        let height = (ext[1] * scale).round().max(1.0) as u32;
        View { x0: centre[0] - 0.5 * width as f64 / scale, y1: centre[1] + 0.5 * height as f64 / scale, scale, width, height, top }
    }

    pub(super) fn px(&self, p: [f32; 2]) -> (f32, f32) {
        (((p[0] as f64 - self.x0) * self.scale) as f32, (self.top as f64 + (self.y1 - p[1] as f64) * self.scale) as f32)
    }

    pub(super) fn world(&self, x: f32, y: f32) -> [f64; 2] {
        [self.x0 + x as f64 / self.scale, self.y1 - (y as f64 - self.top as f64) / self.scale]
    }

    pub(super) fn len(&self, metres: f32) -> f32 {
        (metres as f64 * self.scale) as f32
    }
}
