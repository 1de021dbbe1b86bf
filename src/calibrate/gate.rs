//! The quality gate of a calibration: whether a result is good enough to replace the
//! calibration in force (field recalibration uses it; `calibrate` can report it). Limits with
//! documented defaults in [`Gate`]; [`Gate::check`] gives a [`Verdict`] whose failures each
//! name the parameter or figure, its value and the limit it broke.
//!
//! Checked: the adjustment converged; the reprojection rms; the standard deviation of each base
//! and tool parameter (a parameter the data cannot determine fails as "not determined");
//! the fraction of images rejected; the observability of base and tool (parameters in the null
//! space of J^T J, pairs correlated beyond the limit); the held-out error (k-fold over the
//! poses) when it is required.
//!
//! Owns the limits and the verdict only; it must not change the calibration or decide what is
//! done with a failure (the caller keeps the calibration in force). Pure: no IO, no clock.

use super::Calibration;

/// Limits a calibration must meet, with documented defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct Gate {
    /// Reprojection rms of the joint adjustment over every corner, px (default 1.0, the limit
    /// one rig's pose in one image may have; a clean 1280x720 session gives about 0.03 px).
    pub max_reprojection_rms_px: f64,
    /// Std of each base translation x0, y0, z0, mm (default 0.5; a rendered 40-pose session
    /// gives 0.05 to 0.08 mm, the published method's 3-D fit on real cameras several mm).
    pub max_base_std_mm: f64,
    /// Std of each base rotation rx0, ry0, rz0, deg (default 0.1).
    pub max_base_std_deg: f64,
    /// Std of each tool translation xe, ye, ze, mm (default 0.5).
    pub max_tool_std_mm: f64,
    /// Std of each tool rotation rxe, rye, rze, deg (default 0.5; only when estimated).
    pub max_tool_std_deg: f64,
    /// Largest fraction of the session's images rejected (default 0.25): beyond it, what was
    /// used may not be what was meant.
    pub max_rejected_fraction: f64,
    /// Largest |correlation| of any base/tool pair (default 0.999: a good 40-pose path reaches
    /// 0.96 for x0 and ry0 with both well determined; beyond 0.999 the pair is one direction).
    pub max_correlation: f64,
    /// Largest held-out rms, mm (default 2.0: the per-image measurement of a 1280x720 camera
    /// at 1.2 m is 0.6 to 1.8 mm off; a rendered session gives about 0.1 mm).
    pub max_held_out_rms_mm: f64,
    /// Whether a calibration without a held-out error fails (default true).
    pub require_held_out: bool,
}

impl Default for Gate {
    fn default() -> Self {
        Gate {
            max_reprojection_rms_px: 1.0,
            max_base_std_mm: 0.5,
            max_base_std_deg: 0.1,
            max_tool_std_mm: 0.5,
            max_tool_std_deg: 0.5,
            max_rejected_fraction: 0.25,
            max_correlation: 0.999,
            max_held_out_rms_mm: 2.0,
            require_held_out: true,
        }
    }
}

/// The gate's answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    pub pass: bool,
    /// One line per broken limit, naming the parameter or figure, its value and the limit.
    pub failures: Vec<String>,
}

/// Numbers that are not finite never pass a limit.
fn within(value: f64, limit: f64) -> bool {
    value.is_finite() && value <= limit
}

impl Gate {
    pub fn check(&self, c: &Calibration) -> Verdict {
        let mut failures = Vec::new();
        let s = &c.solution;
        if !s.converged() {
            failures.push(format!(
                "the joint adjustment did not converge: {}",
                s.termination.describe()
            ));
        }
        let rms = c.bundle.rms_px;
        if !within(rms, self.max_reprojection_rms_px) {
            failures.push(format!(
                "reprojection rms {rms:.3} px is above the limit of {} px",
                self.max_reprojection_rms_px
            ));
        }
        let undetermined: Vec<&str> = s
            .covariance
            .names
            .iter()
            .zip(&s.covariance.undetermined)
            .filter(|(_, u)| **u)
            .map(|(n, _)| *n)
            .collect();
        // The parameters that fail their own limit: a pair with one of them says nothing more
        // (and an undetermined parameter's numbers are not correlations).
        let mut failed_parameters: Vec<&str> = Vec::new();
        for p in &s.parameters {
            let (limit, what) = match (p.name, p.unit) {
                ("x0" | "y0" | "z0", _) => (self.max_base_std_mm, "base"),
                ("rx0" | "ry0" | "rz0", _) => (self.max_base_std_deg, "base"),
                ("xe" | "ye" | "ze", _) => (self.max_tool_std_mm, "tool"),
                ("rxe" | "rye" | "rze", _) => (self.max_tool_std_deg, "tool"),
                _ => continue,
            };
            match p.std {
                None => failures.push(format!(
                    "{what} parameter {} is not determined by the data (limit: std at most {limit} {}){}",
                    p.name,
                    p.unit,
                    if undetermined.contains(&p.name) {
                        ": the measurements do not change when it changes; record poses that move the robot differently"
                    } else {
                        ": too few poses to estimate its uncertainty"
                    }
                )),
                Some(std) if !within(std, limit) => failures.push(format!(
                    "{what} parameter {} has std {std:.3} {}, above the limit of {limit} {}",
                    p.name, p.unit, p.unit
                )),
                Some(_) => continue,
            }
            failed_parameters.push(p.name);
        }
        for (i, j, r) in s.covariance.strong_correlations() {
            let n = &s.covariance.names;
            if failed_parameters.contains(&n[i]) || failed_parameters.contains(&n[j]) {
                continue;
            }
            if !within(r.abs(), self.max_correlation) {
                failures.push(format!(
                    "{} and {} are {:.4} correlated, above the limit of {}: the data cannot tell them apart",
                    n[i],
                    n[j],
                    r.abs(),
                    self.max_correlation
                ));
            }
        }
        let total = c.used.len() + c.rejected.len();
        let fraction = if total == 0 {
            1.0
        } else {
            c.rejected.len() as f64 / total as f64
        };
        if !within(fraction, self.max_rejected_fraction) {
            failures.push(format!(
                "{} of {total} images rejected ({:.0} %), above the limit of {:.0} %",
                c.rejected.len(),
                100.0 * fraction,
                100.0 * self.max_rejected_fraction
            ));
        }
        match &c.held_out {
            Ok(h) if !within(h.rms_mm, self.max_held_out_rms_mm) => failures.push(format!(
                "held-out rms {:.3} mm is above the limit of {} mm: the fit does not predict poses it did not see",
                h.rms_mm, self.max_held_out_rms_mm
            )),
            Ok(_) => {}
            Err(e) if self.require_held_out => {
                failures.push(format!("no held-out error, and the gate requires one: {e}"))
            }
            Err(_) => {}
        }
        Verdict {
            pass: failures.is_empty(),
            failures,
        }
    }
}
