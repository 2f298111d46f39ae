//! Test metrics of spec `predictor.md` §6: ADE/FDE on the mean (per-window averages, windows
//! weighted equally), point NLL of the true absolute position under N(P̂, Σ(step)), and ΔESV₁,₂,₃.

pub use crowdnav_env::MeanStd;
use serde::Serialize;

/// The q values of ΔESV₁,₂,₃.
pub const ESV_Q: [f64; 3] = [0.39, 0.86, 0.99];
/// Largest point NLL (`−ln 1e-20`).
pub const NLL_CAP: f64 = 1e-20;

/// A predicted point: mean and covariance `[sxx, sxy, syy]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    pub mu: [f64; 2],
    pub cov: [f64; 3],
}

impl Point {
    /// From the network's (σx, σy, ρ).
    pub fn from_sigma(mu: [f32; 2], sigma: [f32; 2], rho: f32) -> Point {
        let (sx, sy, r) = (sigma[0] as f64, sigma[1] as f64, rho as f64);
        Point { mu: [mu[0] as f64, mu[1] as f64], cov: [sx * sx, r * sx * sy, sy * sy] }
    }
}

/// `−log(max(pdf, 1e-20))` of `x` under the bivariate normal `p`.
pub fn point_nll(p: &Point, x: [f64; 2]) -> f64 {
    let (sxx, sxy, syy) = (p.cov[0], p.cov[1], p.cov[2]);
    let det = sxx * syy - sxy * sxy;
    if det.is_nan() || det <= 0.0 {
        return -NLL_CAP.ln();
    }
    let dx = x[0] - p.mu[0];
    let dy = x[1] - p.mu[1];
    let m2 = (syy * dx * dx - 2.0 * sxy * dx * dy + sxx * dy * dy) / det;
    let pdf = (-0.5 * m2).exp() / (2.0 * std::f64::consts::PI * det.sqrt());
    -pdf.max(NLL_CAP).ln()
}

/// Mahalanobis distance (not squared) of `x` from `p`.
pub fn mahalanobis(p: &Point, x: [f64; 2]) -> f64 {
    let (sxx, sxy, syy) = (p.cov[0], p.cov[1], p.cov[2]);
    let det = sxx * syy - sxy * sxy;
    if det.is_nan() || det <= 0.0 {
        return f64::INFINITY;
    }
    let dx = x[0] - p.mu[0];
    let dy = x[1] - p.mu[1];
    ((syy * dx * dx - 2.0 * sxy * dx * dy + sxx * dy * dy) / det).max(0.0).sqrt()
}

/// The ESV radius `sqrt(χ²₂.ppf(q)) = sqrt(−2 ln(1 − q))`.
pub fn esv_radius(q: f64) -> f64 {
    (-2.0 * (1.0 - q).ln()).sqrt()
}

/// Table II metrics.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Metrics {
    pub ade: f64,
    pub ade_std: f64,
    pub fde: f64,
    pub fde_std: f64,
    pub nll: MeanStd,
    pub desv: [f64; 3],
    pub windows: usize,
    pub points: usize,
}

/// Accumulates windows.
#[derive(Debug, Clone, Default)]
pub struct Accum {
    ade_w: Vec<f64>,
    fde_w: Vec<f64>,
    nll: Vec<f64>,
    inside: [usize; 3],
}

impl Accum {
    /// One window: `truth[i][k]` and `pred[i][k]` for its pedestrians and k = 0..6.
    pub fn add_window(&mut self, truth: &[[[f32; 2]; 6]], pred: &[[Point; 6]]) {
        assert_eq!(truth.len(), pred.len());
        if truth.is_empty() {
            return;
        }
        let n = truth.len() as f64;
        let radii = ESV_Q.map(esv_radius);
        let mut ade = 0.0;
        let mut fde = 0.0;
        for (t, p) in truth.iter().zip(pred) {
            let mut ped_sum = 0.0;
            for k in 0..6 {
                let x = [t[k][0] as f64, t[k][1] as f64];
                let e = ((x[0] - p[k].mu[0]).powi(2) + (x[1] - p[k].mu[1]).powi(2)).sqrt();
                ped_sum += e;
                if k == 5 {
                    fde += e;
                }
                self.nll.push(point_nll(&p[k], x));
                let m = mahalanobis(&p[k], x);
                for (c, r) in self.inside.iter_mut().zip(radii) {
                    if m <= r {
                        *c += 1;
                    }
                }
            }
            ade += ped_sum / 6.0;
        }
        self.ade_w.push(ade / n);
        self.fde_w.push(fde / n);
    }

    pub fn finish(&self) -> Metrics {
        let ade = MeanStd::of(self.ade_w.iter().copied());
        let fde = MeanStd::of(self.fde_w.iter().copied());
        let points = self.nll.len();
        let desv = [0, 1, 2].map(|k| self.inside[k] as f64 / points.max(1) as f64 - ESV_Q[k]);
        Metrics {
            ade: ade.mean,
            ade_std: ade.std,
            fde: fde.mean,
            fde_std: fde.std,
            nll: MeanStd::of(self.nll.iter().copied()),
            desv,
            windows: self.ade_w.len(),
            points,
        }
    }
}

/// The MC-dropout ensemble of several passes' points: mean of the means and the mixture covariance.
pub fn mixture(points: &[Point]) -> Point {
    let n = points.len() as f64;
    let mut mu = [0.0; 2];
    let mut second = [0.0; 3];
    for p in points {
        mu[0] += p.mu[0] / n;
        mu[1] += p.mu[1] / n;
        second[0] += (p.cov[0] + p.mu[0] * p.mu[0]) / n;
        second[1] += (p.cov[1] + p.mu[0] * p.mu[1]) / n;
        second[2] += (p.cov[2] + p.mu[1] * p.mu[1]) / n;
    }
    Point { mu, cov: [second[0] - mu[0] * mu[0], second[1] - mu[0] * mu[1], second[2] - mu[1] * mu[1]] }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nll_and_mahalanobis_by_hand() {
        // Unit isotropic Gaussian, 1 m off in x: m² = 1, pdf = e^{-1/2} / 2π.
        let p = Point { mu: [0.0, 0.0], cov: [1.0, 0.0, 1.0] };
        let want = 0.5 + (2.0 * std::f64::consts::PI).ln();
        assert!((point_nll(&p, [1.0, 0.0]) - want).abs() < 1e-12);
        assert!((mahalanobis(&p, [1.0, 0.0]) - 1.0).abs() < 1e-12);
        // σx = 2, σy = 0.5, ρ = 0.5 → Σ = [[4, 0.5], [0.5, 0.25]], det = 0.75.
        let q = Point::from_sigma([1.0, 1.0], [2.0, 0.5], 0.5);
        let (dx, dy) = (1.0, -0.5);
        let m2 = (0.25 * dx * dx - 2.0 * 0.5 * dx * dy + 4.0 * dy * dy) / 0.75;
        assert!((mahalanobis(&q, [2.0, 0.5]) - f64::sqrt(m2)).abs() < 1e-6);
        // Far away: the pdf is capped at 1e-20.
        assert!((point_nll(&p, [100.0, 0.0]) - 46.0517).abs() < 1e-3);
        assert!((esv_radius(0.39) - 0.99428).abs() < 1e-5);
        assert!((esv_radius(0.86) - 1.98298).abs() < 1e-5);
        assert!((esv_radius(0.99) - 3.03485).abs() < 1e-5);
    }

    #[test]
    fn ade_fde_weight_windows_equally() {
        let mut a = Accum::default();
        let p0 = Point { mu: [0.0, 0.0], cov: [1.0, 0.0, 1.0] };
        // Window 1: one pedestrian, errors 1 m at every k.
        a.add_window(&[[[1.0, 0.0]; 6]], &[[p0; 6]]);
        // Window 2: two pedestrians, errors 0 and 3 m.
        a.add_window(&[[[0.0, 0.0]; 6], [[3.0, 0.0]; 6]], &[[p0; 6], [p0; 6]]);
        let m = a.finish();
        assert!((m.ade - (1.0 + 1.5) / 2.0).abs() < 1e-12);
        assert!((m.fde - 1.25).abs() < 1e-12);
        assert!((m.ade_std - 0.25).abs() < 1e-12);
        assert_eq!(m.points, 18);
        // 6 of 18 points at distance 0 (inside every radius), 6 at 1 (inside radii 2 and 3), 6 at 3 (inside radius 3.03 only).
        assert!((m.desv[0] - (6.0 / 18.0 - 0.39)).abs() < 1e-12);
        assert!((m.desv[1] - (12.0 / 18.0 - 0.86)).abs() < 1e-12);
        assert!((m.desv[2] - (18.0 / 18.0 - 0.99)).abs() < 1e-12);
    }

    #[test]
    fn mixture_of_two_points() {
        let a = Point { mu: [1.0, 0.0], cov: [1.0, 0.0, 1.0] };
        let b = Point { mu: [-1.0, 0.0], cov: [1.0, 0.0, 1.0] };
        let m = mixture(&[a, b]);
        assert_eq!(m.mu, [0.0, 0.0]);
        assert!((m.cov[0] - 2.0).abs() < 1e-12 && m.cov[1].abs() < 1e-12 && (m.cov[2] - 1.0).abs() < 1e-12);
    }
}
