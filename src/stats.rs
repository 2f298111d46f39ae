//! The few statistics the reports need: Student's t (p-values, the 95 % quantile) and Welch's
//! unequal-variance t-test, as the paper uses for its path-length comparison.

/// ln Γ(x) for x > 0 (Lanczos, g = 7, 9 terms: about 15 digits).
fn ln_gamma(x: f64) -> f64 {
    const C: [f64; 9] = [
        0.999_999_999_999_809_9,
        676.520_368_121_885_1,
        -1_259.139_216_722_402_8,
        771.323_428_777_653_1,
        -176.615_029_162_140_6,
        12.507_343_278_686_905,
        -0.138_571_095_265_720_12,
        9.984_369_578_019_572e-6,
        1.505_632_735_149_311_6e-7,
    ];
    if x < 0.5 {
        // Reflection keeps the series in its accurate range.
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let t = x + 7.5;
    let series = C[1..].iter().enumerate().fold(C[0], |acc, (i, c)| acc + c / (x + i as f64 + 1.0));
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + series.ln()
}

/// The regularised incomplete beta function I_x(a, b) (Lentz's continued fraction).
fn inc_beta(x: f64, a: f64, b: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    if x >= 1.0 {
        return 1.0;
    }
    let front = (ln_gamma(a + b) - ln_gamma(a) - ln_gamma(b) + a * x.ln() + b * (1.0 - x).ln()).exp();
    // The fraction converges fast only below the mean; use the symmetry above it.
    if x > (a + 1.0) / (a + b + 2.0) {
        return 1.0 - inc_beta(1.0 - x, b, a);
    }
    let tiny = 1e-300;
    let (mut c, mut d) = (1.0, 1.0 - (a + b) * x / (a + 1.0));
    d = 1.0 / if d.abs() < tiny { tiny } else { d };
    let mut f = d;
    for m in 1..300 {
        let m = m as f64;
        for num in [m * (b - m) * x / ((a + 2.0 * m - 1.0) * (a + 2.0 * m)), -(a + m) * (a + b + m) * x / ((a + 2.0 * m) * (a + 2.0 * m + 1.0))] {
            d = 1.0 + num * d;
            d = 1.0 / if d.abs() < tiny { tiny } else { d };
            c = 1.0 + num / c;
            c = if c.abs() < tiny { tiny } else { c };
            f *= c * d;
        }
        if (c * d - 1.0).abs() < 1e-15 {
            break;
        }
    }
    front * f / a
}

/// Two-sided p-value of Student's t with `dof` degrees of freedom.
pub fn t_two_sided_p(t: f64, dof: f64) -> f64 {
    inc_beta(dof / (dof + t * t), dof / 2.0, 0.5)
}

/// The 97.5 % quantile of Student's t: the half-width factor of a 95 % confidence interval.
pub fn t_975(dof: f64) -> f64 {
    let (mut lo, mut hi) = (0.0, 1e3);
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if t_two_sided_p(mid, dof) > 0.05 { lo = mid } else { hi = mid }
    }
    0.5 * (lo + hi)
}

/// Mean, sample standard deviation and count.
pub fn describe(v: &[f64]) -> (f64, f64, usize) {
    let n = v.len();
    let mean = v.iter().sum::<f64>() / n as f64;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n as f64 - 1.0);
    (mean, var.sqrt(), n)
}

/// Welch's t-test of mean(a) − mean(b).
#[derive(Debug, Clone, Copy, serde::Serialize)]
pub struct Welch {
    pub t: f64,
    pub dof: f64,
    pub se: f64,
    pub p: f64,
}

pub fn welch(a: &[f64], b: &[f64]) -> Welch {
    let ((ma, sa, na), (mb, sb, nb)) = (describe(a), describe(b));
    let (va, vb) = (sa * sa / na as f64, sb * sb / nb as f64);
    let se = (va + vb).sqrt();
    let dof = (va + vb).powi(2) / (va * va / (na as f64 - 1.0) + vb * vb / (nb as f64 - 1.0));
    let t = (ma - mb) / se;
    Welch { t, dof, se, p: t_two_sided_p(t, dof) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn student_t_matches_the_tables() {
        // Two-sided 5 % points: ν = 1, 10, 30, and the normal limit.
        for (dof, q) in [(1.0, 12.706), (10.0, 2.228), (30.0, 2.042), (1e6, 1.960)] {
            assert!((t_975(dof) - q).abs() < 1e-3, "ν = {dof}: {}", t_975(dof));
        }
        assert!((t_two_sided_p(0.0, 5.0) - 1.0).abs() < 1e-12);
        // ν = 2: p = 1 − t/√(t² + 2), in closed form.
        for t in [0.5f64, 1.0, 3.0, 10.0] {
            assert!((t_two_sided_p(t, 2.0) - (1.0 - t / (t * t + 2.0).sqrt())).abs() < 1e-10, "t = {t}");
        }
    }

    #[test]
    fn welch_by_hand() {
        let (a, b) = ([1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 8.0, 10.0]);
        let w = welch(&a, &b);
        // var a = 5/3, var b = 10; se² = 5/12 + 2 = 2.41667; t = (2.5 − 6)/√se².
        assert!((w.se - (29.0f64 / 12.0).sqrt()).abs() < 1e-12);
        assert!((w.t - (-3.5 / (29.0f64 / 12.0).sqrt())).abs() < 1e-12);
        let dof = (29.0f64 / 12.0).powi(2) / ((5.0f64 / 12.0).powi(2) / 3.0 + 4.0 / 4.0);
        assert!((w.dof - dof).abs() < 1e-12);
        // Numerical integration of the t density (ν = 5.52) gives 0.06913.
        assert!((w.p - 0.06913).abs() < 1e-4, "{w:?}");
    }
}
