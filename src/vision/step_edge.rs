//! The Gaussian-blurred step edge, the one profile shape the edge fit (`corners`) and its bound
//! (`corner_bound`) share: the standard normal distribution function Phi(z) and its density
//! phi(z), evaluated together because the fit needs both at every pixel.
//!
//! [`normal_cdf_pdf`] takes Phi from erfc by the rational approximation of Abramowitz and
//! Stegun (Handbook of Mathematical Functions, 7.1.26; absolute error of erf below 1.5e-7,
//! i.e. below 8e-8 in Phi: under 2e-5 grey levels for a contrast of 255); its exponential
//! exp(-z^2/2) is the density's too, so a pair costs one `exp`. The fit's hot loop uses
//! [`normal_cdf_pdf_fast`] instead: cubic Hermite interpolation of a table of Phi, phi and
//! phi' every 1/32 (built once, on first use, without allocating). Pure and allocation-free.

/// 1 / sqrt(2 pi).
const INV_SQRT_2PI: f64 = 0.398_942_280_401_432_7;

/// (Phi(z), phi(z)): the standard normal distribution function and density. Saturates to
/// (0, 0) or (1, 0) beyond |z| = 40 and for NaN gives NaN.
#[inline]
pub fn normal_cdf_pdf(z: f64) -> (f64, f64) {
    const P: f64 = 0.327_591_1;
    const A: [f64; 5] = [
        0.254_829_592,
        -0.284_496_736,
        1.421_413_741,
        -1.453_152_027,
        1.061_405_429,
    ];
    let e = (-0.5 * z * z).exp();
    let x = z.abs() * std::f64::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + P * x);
    let erfc = t * (A[0] + t * (A[1] + t * (A[2] + t * (A[3] + t * A[4])))) * e;
    let cdf = if z >= 0.0 {
        1.0 - 0.5 * erfc
    } else {
        0.5 * erfc
    };
    (cdf, INV_SQRT_2PI * e)
}

/// Nodes of the interpolation table: every 1/32 from -8 to 8.
const NODES_PER_UNIT: f64 = 32.0;
const NODE_COUNT: usize = 513;

/// (Phi, phi, phi') at the nodes z_i = -8 + i / 32: phi exact, Phi by Simpson's rule on phi
/// outwards from Phi(0) = 1/2 (two sub-intervals per node; error below 1e-9).
fn table() -> &'static [[f64; 3]; NODE_COUNT] {
    static TABLE: std::sync::OnceLock<[[f64; 3]; NODE_COUNT]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| {
        let pdf = |z: f64| INV_SQRT_2PI * (-0.5 * z * z).exp();
        let mut t = [[0.0f64; 3]; NODE_COUNT];
        let mid = NODE_COUNT / 2;
        let h = 1.0 / NODES_PER_UNIT;
        let mut cdf = 0.5;
        for k in 0..=mid {
            let z = k as f64 * h;
            if k > 0 {
                let z0 = z - h;
                // Simpson on [z0, z0 + h/2] and [z0 + h/2, z].
                cdf += h / 12.0
                    * (pdf(z0)
                        + 4.0 * pdf(z0 + 0.25 * h)
                        + 2.0 * pdf(z0 + 0.5 * h)
                        + 4.0 * pdf(z0 + 0.75 * h)
                        + pdf(z));
            }
            let p = pdf(z);
            t[mid + k] = [cdf, p, -z * p];
            t[mid - k] = [1.0 - cdf, p, z * p];
        }
        t
    })
}

/// (Phi(z), phi(z)) by cubic Hermite interpolation of a table (errors below 1e-8): what the
/// edge fit evaluates at every pixel, about twice as fast as [`normal_cdf_pdf`] (no
/// exponential, no division). Saturates to (0, 0) or (1, 0) beyond |z| = 8 (Phi(-8) = 6e-16);
/// NaN gives NaN.
#[inline]
pub fn normal_cdf_pdf_fast(z: f64) -> (f64, f64) {
    if z.is_nan() {
        return (f64::NAN, f64::NAN);
    }
    if z.abs() >= 8.0 {
        return if z > 0.0 { (1.0, 0.0) } else { (0.0, 0.0) };
    }
    let x = (z + 8.0) * NODES_PER_UNIT;
    let i = (x as usize).min(NODE_COUNT - 2);
    let t = x - i as f64;
    let nodes = table();
    let (a, b) = (nodes[i], nodes[i + 1]);
    let (u, u2) = (1.0 - t, t * t);
    let h00 = (1.0 + 2.0 * t) * u * u;
    let h01 = u2 * (3.0 - 2.0 * t);
    let h10 = t * u * u / NODES_PER_UNIT;
    let h11 = -u2 * u / NODES_PER_UNIT;
    (
        h00 * a[0] + h01 * b[0] + h10 * a[1] + h11 * b[1],
        h00 * a[1] + h01 * b[1] + h10 * a[2] + h11 * b[2],
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn known_values_and_symmetry() {
        // Phi(1) = 0.841344746..., Phi(2) = 0.977249868..., Phi(-1.5) = 0.066807201...
        for (z, want) in [
            (0.0, 0.5),
            (1.0, 0.841_344_746),
            (2.0, 0.977_249_868),
            (-1.5, 0.066_807_201),
        ] {
            let (cdf, _) = normal_cdf_pdf(z);
            assert!((cdf - want).abs() < 1e-7, "Phi({z}) = {cdf}, want {want}");
        }
        for z in [-3.0, -0.7, 0.2, 2.5] {
            let (a, pa) = normal_cdf_pdf(z);
            let (b, pb) = normal_cdf_pdf(-z);
            assert!((a + b - 1.0).abs() < 1e-12 && (pa - pb).abs() < 1e-15);
        }
        assert_eq!(normal_cdf_pdf(60.0), (1.0, 0.0));
        assert!(normal_cdf_pdf(f64::NAN).0.is_nan());
    }

    #[test]
    fn the_table_agrees_with_the_formula() {
        let mut z = -9.0;
        while z < 9.0 {
            let (a, pa) = normal_cdf_pdf(z);
            let (b, pb) = normal_cdf_pdf_fast(z);
            // The formula's own error is 8e-8 in Phi.
            assert!(
                (a - b).abs() < 1e-7 && (pa - pb).abs() < 1e-8,
                "z {z}: {a} {b} {pa} {pb}"
            );
            z += 0.0137;
        }
        assert_eq!(normal_cdf_pdf_fast(0.0).0, 0.5);
        assert!(normal_cdf_pdf_fast(f64::NAN).0.is_nan());
        // Phi(1) = 0.841344746068543 to 15 digits: the table is better than the formula.
        assert!((normal_cdf_pdf_fast(1.0).0 - 0.841_344_746_068_543).abs() < 1e-9);
    }

    #[test]
    fn the_density_is_the_slope_of_the_distribution() {
        for z in [-2.2, -0.4, 0.0, 0.9, 3.1] {
            let h = 1e-4;
            let slope = (normal_cdf_pdf(z + h).0 - normal_cdf_pdf(z - h).0) / (2.0 * h);
            assert!((slope - normal_cdf_pdf(z).1).abs() < 1e-5, "z {z}");
        }
    }
}
