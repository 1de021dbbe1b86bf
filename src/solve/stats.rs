//! Statistics of a solved identification: the covariance scaled by the residual variance,
//! correlations, the conditioning of J^T J, which parameters the data cannot determine, whether
//! the data has the degrees of freedom to estimate a residual variance at all ([`Redundancy`]),
//! and observability findings in words with the motion that would help. Pure.

use nalgebra::{DMatrix, DVector};

use super::Parameter;

/// Above this condition number of the column-normalised J^T J a direction counts as
/// undetermined: its information is at the level of floating-point noise.
pub const SINGULAR_CONDITION: f64 = 1e12;
/// Parameter pairs correlated at least this much get a finding.
pub const CORRELATION_WARNING: f64 = 0.9;
/// A translation with a larger std (mm) is reported as poorly determined.
pub const POOR_TRANSLATION_STD_MM: f64 = 2.0;
/// A rotation with a larger std (deg) is reported as poorly determined.
pub const POOR_ROTATION_STD_DEG: f64 = 0.5;
/// The fewest residual degrees of freedom that give a residual variance worth reporting (with
/// 20, the estimated standard deviations are within about 16 % of the truth, 1 sigma).
pub const MIN_RESIDUAL_DOF: usize = 20;

/// How far the data over-determines a fit, counted in robot stops: the measurements of one stop
/// share its joint errors, so repeating a stop adds no degrees of freedom for the base and tool.
///
/// A fit has `dof = stops * equations_per_stop - unknowns` degrees of freedom. With zero the
/// residual vanishes whatever the truth, and with few its variance is noise; so the variance,
/// and every standard deviation, counts as determined only when
/// `dof >= max(unknowns, MIN_RESIDUAL_DOF)` (at least twice as many equations as unknowns,
/// and never fewer than 20 degrees of freedom). The paper model (15 unknowns, 3 equations per
/// stop) needs 12 stops, rigid positions-only (9, 3) 10, rigid with orientations (12, 6) and the
/// joint adjustment (12, 6: one tool-rig pose per stop) 6.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Redundancy {
    pub stops: usize,
    pub equations_per_stop: usize,
    pub unknowns: usize,
}

impl Redundancy {
    /// Residual degrees of freedom (negative when under-determined).
    pub fn dof(&self) -> i64 {
        (self.stops * self.equations_per_stop) as i64 - self.unknowns as i64
    }

    /// The degrees of freedom a determined variance needs.
    pub fn required_dof(&self) -> usize {
        self.unknowns.max(MIN_RESIDUAL_DOF)
    }

    pub fn is_enough(&self) -> bool {
        self.dof() >= self.required_dof() as i64
    }

    /// The fewest stops that are enough.
    pub fn stops_needed(&self) -> usize {
        (self.required_dof() + self.unknowns).div_ceil(self.equations_per_stop.max(1))
    }

    /// The finding that says so, when there are too few stops.
    pub fn finding(&self) -> Option<String> {
        (!self.is_enough()).then(|| {
            let more = self.stops_needed() - self.stops;
            format!(
                "too few poses to tell how well the data fits: {} poses give {} equations for {} unknowns, {} degrees of freedom where at least {} are needed; the residual variance and every standard deviation are not determined (the estimate fits these measurements whatever the truth); record at least {more} more poses with different joint angles",
                self.stops,
                self.stops * self.equations_per_stop,
                self.unknowns,
                self.dof().max(0),
                self.required_dof(),
            )
        })
    }
}

#[derive(Debug, Clone)]
pub struct Covariance {
    pub names: Vec<&'static str>,
    /// The covariance in the solver's parameter units: sigma^2 (J^T J)^+, or the
    /// cluster-robust estimate (see `cluster_by_pose`).
    pub matrix: DMatrix<f64>,
    pub correlation: DMatrix<f64>,
    /// Condition number of J^T J as the solver forms it (largest / smallest eigenvalue).
    pub condition_number: f64,
    /// Residual variance per scalar residual: sum r^2 / (m - n).
    pub residual_variance: f64,
    /// Parameters the data cannot determine (components of null directions of J^T J).
    pub undetermined: Vec<bool>,
    /// (J^T J)^+ in the solver's parameter units.
    pub information_inverse: DMatrix<f64>,
    /// When the covariance is clustered by robot stop: the number of stops.
    pub clustered_stops: Option<usize>,
    /// The redundancy of the data, once checked ([`Covariance::require_redundancy`]); when it
    /// is not enough, no standard deviation is determined.
    pub redundancy: Option<Redundancy>,
}

fn correlation_of(matrix: &DMatrix<f64>) -> DMatrix<f64> {
    let n = matrix.nrows();
    DMatrix::from_fn(n, n, |i, j| {
        let d = (matrix[(i, i)] * matrix[(j, j)]).sqrt();
        if d > 0.0 {
            matrix[(i, j)] / d
        } else if i == j {
            1.0
        } else {
            0.0
        }
    })
}

impl Covariance {
    /// From J^T J (n x n), the residual sum of squares and the number of scalar residuals.
    pub fn from_normal_matrix(
        names: Vec<&'static str>,
        jtj: &DMatrix<f64>,
        residual_ss: f64,
        residual_count: usize,
    ) -> Self {
        let n = jtj.nrows();
        let dof = residual_count.saturating_sub(n).max(1);
        let residual_variance = residual_ss / dof as f64;

        let raw_eigen = jtj.clone().symmetric_eigen();
        let (raw_max, raw_min) = (raw_eigen.eigenvalues.max(), raw_eigen.eigenvalues.min());
        let condition_number = if raw_min > 0.0 {
            raw_max / raw_min
        } else {
            f64::INFINITY
        };

        // Normalise columns so the null-space test does not depend on units (mm vs rad).
        let scale: Vec<f64> = (0..n)
            .map(|i| {
                if jtj[(i, i)] > 0.0 {
                    1.0 / jtj[(i, i)].sqrt()
                } else {
                    0.0
                }
            })
            .collect();
        let normalised = DMatrix::from_fn(n, n, |i, j| jtj[(i, j)] * scale[i] * scale[j]);
        let eigen = normalised.symmetric_eigen();
        let largest = eigen.eigenvalues.max().max(f64::MIN_POSITIVE);
        let mut undetermined: Vec<bool> = scale.iter().map(|&s| s == 0.0).collect();
        let mut pseudo_inverse = DMatrix::zeros(n, n);
        for k in 0..n {
            let value = eigen.eigenvalues[k];
            let vector = eigen.eigenvectors.column(k);
            if value <= largest / SINGULAR_CONDITION {
                for i in 0..n {
                    if vector[i].abs() > 0.1 {
                        undetermined[i] = true;
                    }
                }
            } else {
                pseudo_inverse += (vector * vector.transpose()) / value;
            }
        }
        let information_inverse =
            DMatrix::from_fn(n, n, |i, j| pseudo_inverse[(i, j)] * scale[i] * scale[j]);
        let matrix = &information_inverse * residual_variance;
        Covariance {
            names,
            correlation: correlation_of(&matrix),
            matrix,
            information_inverse,
            condition_number,
            residual_variance,
            undetermined,
            clustered_stops: None,
            redundancy: None,
        }
    }

    /// Records how far the data over-determines the fit; with too few degrees of freedom every
    /// standard deviation becomes "not determined" ([`Redundancy`]). Returns whether it is enough.
    pub fn require_redundancy(&mut self, redundancy: Redundancy) -> bool {
        self.redundancy = Some(redundancy);
        redundancy.is_enough()
    }

    /// Whether the residual variance (and so any standard deviation) is determined.
    pub fn variance_determined(&self) -> bool {
        self.redundancy.is_none_or(|r| r.is_enough())
    }

    /// Replaces the covariance by the cluster-robust (sandwich) estimate when several
    /// measurements share a robot stop: the measurements of one stop share its joint reading
    /// errors, so they are not independent, and treating them so would claim too small a std.
    /// `jac` and `res` are the solver's stacked Jacobian and residual, `rows` rows per
    /// measurement, `stops[i]` the stop of measurement i. Returns whether it applied.
    pub fn cluster_by_stop(
        &mut self,
        jac: &DMatrix<f64>,
        res: &DVector<f64>,
        rows: usize,
        stops: &[i64],
    ) -> bool {
        let scores: Vec<(i64, DVector<f64>)> = (0..stops.len())
            .map(|i| {
                (
                    stops[i],
                    jac.rows(rows * i, rows).tr_mul(&res.rows(rows * i, rows)),
                )
            })
            .collect();
        self.cluster_scores_by_stop(&scores, stops.len())
    }

    /// [`Self::cluster_by_stop`] from scores already summed in part: `scores` holds (stop,
    /// J^T r of some of its rows) pairs, several per stop allowed, in any order, over
    /// `measurements` measurements (a model that sums its normal equations itself gives one
    /// per run of a stop's measurements).
    pub fn cluster_scores_by_stop(
        &mut self,
        scores: &[(i64, DVector<f64>)],
        measurements: usize,
    ) -> bool {
        let n = self.names.len();
        let mut order: Vec<usize> = (0..scores.len()).collect();
        order.sort_by_key(|&i| scores[i].0);
        let mut meat = DMatrix::zeros(n, n);
        let mut clusters = 0usize;
        let mut k = 0;
        while k < order.len() {
            let stop = scores[order[k]].0;
            let mut score = DVector::zeros(n);
            while k < order.len() && scores[order[k]].0 == stop {
                score += &scores[order[k]].1;
                k += 1;
            }
            meat += &score * score.transpose();
            clusters += 1;
        }
        // Only needed with repeated measurements, and only trustworthy with many more clusters
        // than parameters.
        if clusters == measurements || clusters < 2 * n {
            return false;
        }
        let correction = clusters as f64 / (clusters - 1) as f64;
        self.matrix = &self.information_inverse * meat * &self.information_inverse * correction;
        self.correlation = correlation_of(&self.matrix);
        self.clustered_stops = Some(clusters);
        true
    }

    /// Replaces the covariance matrix (e.g. by a sandwich estimate computed elsewhere).
    pub fn replace_matrix(&mut self, matrix: DMatrix<f64>) {
        self.correlation = correlation_of(&matrix);
        self.matrix = matrix;
    }

    /// Standard deviation of parameter i, `None` when the data cannot determine the parameter
    /// or has too few degrees of freedom to tell how well it does.
    pub fn std(&self, i: usize) -> Option<f64> {
        (!self.undetermined[i] && self.variance_determined())
            .then(|| self.matrix[(i, i)].max(0.0).sqrt())
    }

    /// Pairs (i, j, correlation) with |correlation| >= CORRELATION_WARNING, strongest first.
    pub fn strong_correlations(&self) -> Vec<(usize, usize, f64)> {
        let n = self.names.len();
        let mut pairs = Vec::new();
        for i in 0..n {
            for j in i + 1..n {
                let c = self.correlation[(i, j)];
                if c.abs() >= CORRELATION_WARNING && !self.undetermined[i] && !self.undetermined[j]
                {
                    pairs.push((i, j, c));
                }
            }
        }
        pairs.sort_by(|a, b| b.2.abs().total_cmp(&a.2.abs()));
        pairs
    }
}

/// What a parameter stands for, to phrase advice.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Kind {
    BaseTranslation,
    BaseRotation,
    ToolTranslation,
    ToolRotation,
    Scale,
}

fn kind_of(name: &str) -> Kind {
    match name {
        "x0" | "y0" | "z0" => Kind::BaseTranslation,
        "xe" | "ye" | "ze" => Kind::ToolTranslation,
        "rxe" | "rye" | "rze" => Kind::ToolRotation,
        "scale_pct" => Kind::Scale,
        _ => Kind::BaseRotation, // rx0.., and the paper's affine entries r11..r33
    }
}

fn advice(a: &str, b: &str) -> &'static str {
    use Kind::*;
    let (ka, kb) = (kind_of(a), kind_of(b));
    let pair = |x: Kind, y: Kind| (ka == x && kb == y) || (ka == y && kb == x);
    if (a, b) == ("z0", "ze") || (a, b) == ("ze", "z0") {
        "the path barely changes tool height and the tool points the same way throughout, so raising the base and lengthening the tool look alike; add poses with the tool tilted"
    } else if pair(BaseTranslation, ToolTranslation) {
        "the tool's orientation varies too little along the path, so moving the base and offsetting the tool look alike; add poses with the tool tilted and turned"
    } else if pair(BaseTranslation, BaseRotation) || (ka == BaseRotation && kb == BaseRotation) {
        "the path covers too small a region to tell a turn of the base from a shift; spread the poses wider, over all three axes"
    } else if ka == ToolRotation || kb == ToolRotation {
        "the wrist turns too little along the path; add poses with varied wrist angles"
    } else if pair(Scale, BaseTranslation)
        || pair(Scale, ToolTranslation)
        || ka == Scale
        || kb == Scale
    {
        "the path spans too small a range of distances to tell a scale error from an offset; spread the poses wider"
    } else {
        "add poses that move the robot differently"
    }
}

/// Observability findings in words for a solved parameter set (`parameters[i]` is the covariance's
/// parameter i).
pub fn findings(cov: &Covariance, parameters: &[Parameter]) -> Vec<String> {
    let mut out = Vec::new();
    out.extend(cov.redundancy.and_then(|r| r.finding()));
    let undetermined: Vec<&str> = parameters
        .iter()
        .enumerate()
        .filter(|(i, _)| cov.undetermined[*i])
        .map(|(_, p)| p.name)
        .collect();
    if !undetermined.is_empty() {
        out.push(format!(
            "{} cannot be determined from this data: the measurements do not change when {} changes; no value is claimed for {}",
            undetermined.join(", "),
            if undetermined.len() == 1 { "it" } else { "they" },
            if undetermined.len() == 1 { "it" } else { "them" },
        ));
    }
    if let (Some(stops), true) = (cov.clustered_stops, cov.variance_determined()) {
        out.push(format!(
            "several measurements were recorded per pose: the standard deviations treat the {stops} poses, not the measurements, as independent (cluster-robust), since the measurements of one robot stop share its errors"
        ));
    }
    for (i, j, c) in cov.strong_correlations().into_iter().take(5) {
        let (a, b) = (parameters[i].name, parameters[j].name);
        out.push(format!(
            "{a} and {b} are {:.2} correlated: {}",
            c.abs(),
            advice(a, b)
        ));
    }
    for p in parameters {
        let Some(std) = p.std else { continue };
        let poor = match p.unit {
            "mm" => std > POOR_TRANSLATION_STD_MM,
            "deg" => std > POOR_ROTATION_STD_DEG,
            _ => false,
        };
        if poor {
            out.push(format!(
                "{} is poorly determined: std {std:.3} {}",
                p.name, p.unit
            ));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_duplicated_column_is_undetermined_and_not_claimed() {
        // Columns 1 and 2 identical: their sum is determined, each alone is not.
        let j = DMatrix::from_row_slice(
            4,
            3,
            &[1.0, 2.0, 2.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 2.0, 3.0, 3.0],
        );
        let cov =
            Covariance::from_normal_matrix(vec!["a", "b", "c"], &(j.transpose() * &j), 1.0, 4);
        assert!(!cov.undetermined[0] && cov.undetermined[1] && cov.undetermined[2]);
        assert!(cov.std(1).is_none());
        assert!(cov.condition_number > 1e12);
    }

    #[test]
    fn findings_name_the_pair_and_the_remedy() {
        let names = vec!["z0", "ze"];
        let jtj = DMatrix::from_row_slice(2, 2, &[1.0, 0.97, 0.97, 1.0]);
        let cov = Covariance::from_normal_matrix(names, &jtj, 10.0, 12);
        let params: Vec<Parameter> = ["z0", "ze"]
            .iter()
            .enumerate()
            .map(|(i, n)| Parameter {
                name: n,
                value: 0.0,
                std: cov.std(i),
                unit: "mm",
            })
            .collect();
        let f = findings(&cov, &params);
        assert!(
            f[0].starts_with("z0 and ze are 0.97 correlated")
                && f[0].contains("add poses with the tool tilted"),
            "{f:?}"
        );
    }
}
