//! The chi-square distribution, for the flagging rule: no statistics crate is a dependency, and
//! these few functions are standard (Numerical Recipes §6.2, Lanczos' log-gamma).

/// `ln Γ(x)` for `x > 0` (Lanczos approximation, g = 7, 9 terms; relative error ~1e-15).
pub fn ln_gamma(x: f64) -> f64 {
    const G: f64 = 7.0;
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
        // Reflection: Γ(x) Γ(1 − x) = π / sin(πx).
        return (std::f64::consts::PI / (std::f64::consts::PI * x).sin()).ln() - ln_gamma(1.0 - x);
    }
    let x = x - 1.0;
    let mut a = C[0];
    let t = x + G + 0.5;
    for (i, c) in C.iter().enumerate().skip(1) {
        a += c / (x + i as f64);
    }
    0.5 * (2.0 * std::f64::consts::PI).ln() + (x + 0.5) * t.ln() - t + a.ln()
}

/// The regularised lower incomplete gamma function `P(a, x) = γ(a, x) / Γ(a)`: by its series for
/// `x < a + 1`, else as `1 − Q(a, x)` by the continued fraction (modified Lentz).
pub fn gamma_p(a: f64, x: f64) -> f64 {
    if x <= 0.0 {
        return 0.0;
    }
    let lead = (-x + a * x.ln() - ln_gamma(a)).exp();
    if x < a + 1.0 {
        let (mut term, mut sum, mut ap) = (1.0 / a, 1.0 / a, a);
        for _ in 0..1000 {
            ap += 1.0;
            term *= x / ap;
            sum += term;
            if term.abs() < sum.abs() * 1e-16 {
                break;
            }
        }
        (sum * lead).min(1.0)
    } else {
        let tiny = 1e-300;
        let mut b = x + 1.0 - a;
        let mut c = 1.0 / tiny;
        let mut d = 1.0 / b;
        let mut h = d;
        for i in 1..1000 {
            let an = -(i as f64) * (i as f64 - a);
            b += 2.0;
            d = an * d + b;
            if d.abs() < tiny {
                d = tiny;
            }
            c = b + an / c;
            if c.abs() < tiny {
                c = tiny;
            }
            d = 1.0 / d;
            let del = d * c;
            h *= del;
            if (del - 1.0).abs() < 1e-16 {
                break;
            }
        }
        (1.0 - lead * h).max(0.0)
    }
}

/// Cumulative distribution of χ² with `k` degrees of freedom: `P(k/2, x/2)`.
pub fn chi2_cdf(k: f64, x: f64) -> f64 {
    gamma_p(0.5 * k, 0.5 * x)
}

/// Upper tail `1 − F(x)` of χ²_k (the p-value of a χ² statistic; absolute accuracy ~1e-16).
pub fn chi2_sf(k: f64, x: f64) -> f64 {
    1.0 - chi2_cdf(k, x)
}

/// The quantile `F⁻¹(p)` of χ²_k (bisection on the cdf to 1e-13 relative; `p` in (0, 1)).
pub fn chi2_quantile(k: f64, p: f64) -> f64 {
    let (mut lo, mut hi) = (0.0f64, k.max(1.0));
    while chi2_cdf(k, hi) < p {
        hi *= 2.0;
    }
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if chi2_cdf(k, mid) < p {
            lo = mid;
        } else {
            hi = mid;
        }
        if hi - lo <= 1e-13 * hi {
            break;
        }
    }
    0.5 * (lo + hi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ln_gamma_exact_values() {
        // Γ(n) = (n − 1)!, Γ(1/2) = √π.
        assert!((ln_gamma(5.0) - 24f64.ln()).abs() < 1e-13);
        assert!((ln_gamma(0.5) - std::f64::consts::PI.sqrt().ln()).abs() < 1e-13);
        assert!((ln_gamma(10.5) - 1_133_278.388_948_785_6f64.ln()).abs() < 1e-9);
    }

    #[test]
    fn chi2_cdf_closed_forms() {
        // k = 2: F = 1 − e^{−x/2}; k = 4: F = 1 − e^{−x/2}(1 + x/2).
        for x in [0.1, 1.0, 3.0, 10.0, 40.0] {
            assert!((chi2_cdf(2.0, x) - (1.0 - (-x / 2.0f64).exp())).abs() < 1e-14, "{x}");
            assert!((chi2_cdf(4.0, x) - (1.0 - (-x / 2.0f64).exp() * (1.0 + x / 2.0))).abs() < 1e-14, "{x}");
        }
    }

    #[test]
    fn chi2_quantiles_match_tables() {
        // Reference values (scipy.stats.chi2.ppf).
        for (k, p, q) in [
            (1.0, 0.95, 3.841_458_820_694_124),
            (3.0, 0.999, 16.266_236_196_238_13),
            (6.0, 0.999, 22.457_744_484_825_323),
            (6.0, 0.5, 5.348_120_627_447_122),
            (3.0, 0.5, 2.365_973_884_375_338),
        ] {
            let got = chi2_quantile(k, p);
            assert!((got - q).abs() < 1e-9 * q, "k {k} p {p}: {got} vs {q}");
        }
    }
}
