//! Robot models: modified Denavit-Hartenberg (Craig) chains with any number of revolute joints,
//! the Universal Robots presets, explicit tables parsed from TOML text, forward kinematics
//! (base_from_flange = 0_from_6) and the geometric Jacobian. Pure: reads no file (robot files
//! and `--robot` specs are `store::robot_file`'s), knows nothing of where the robot stands.
//!
//! One modified-DH row is `[alpha_prev_rad, a_prev_mm, d_mm, theta_offset_rad]` and gives the
//! link transform `A_{i-1,i} = Rx(alpha_{i-1}) * Tx(a_{i-1}) * Rz(theta_i) * Tz(d_i)` with
//! `theta_i = q_i + theta_offset_i`. The last row's frame is the flange (frame 6 for a UR).

use nalgebra::{DMatrix, Isometry3, Matrix4, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;
use toml::Spanned;

use crate::geometry::Pose;
use crate::limits;

#[derive(Debug, thiserror::Error)]
pub enum RobotError {
    /// `origin` names the file (and table) the name was found in; `None` for a name given alone.
    #[error("{}", unknown_preset_message(name, origin.as_deref()))]
    UnknownPreset {
        name: String,
        origin: Option<String>,
    },
    /// A robot file that cannot be read (produced by `store::robot_file`, which reads files).
    #[error("{path}: cannot read robot model: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: invalid robot model TOML: {message}")]
    Toml { path: String, message: String },
    #[error("{origin}: {message}")]
    Invalid { origin: String, message: String },
}

fn unknown_preset_message(name: &str, origin: Option<&str>) -> String {
    let presets = PRESET_NAMES.join(", ");
    match origin {
        Some(origin) => format!(
            "{origin}: unknown robot model '{name}' in `model`: use one of {presets}, or give the table itself as `mdh = [[alpha_prev_rad, a_prev_mm, d_mm, theta_offset_rad], ...]`"
        ),
        None => format!(
            "unknown robot model '{name}': use one of {presets}, or the path of a TOML file with an `mdh` table"
        ),
    }
}

/// One modified-DH row (Craig's convention).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MdhJoint {
    pub alpha_prev_rad: f64,
    pub a_prev_mm: f64,
    pub d_mm: f64,
    pub theta_offset_rad: f64,
}

/// One standard-DH row as robot makers publish them: `T_i = Rz(theta_i) * Tz(d_i) * Tx(a_i) * Rx(alpha_i)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StandardDhJoint {
    pub theta_offset_rad: f64,
    pub a_mm: f64,
    pub d_mm: f64,
    pub alpha_rad: f64,
}

/// A serial chain of revolute joints in modified DH.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotModel {
    pub name: String,
    pub joints: Vec<MdhJoint>,
}

pub const PRESET_NAMES: [&str; 7] = ["ur3", "ur3e", "ur5", "ur5e", "ur10", "ur10e", "ur16e"];

const HALF_PI: f64 = std::f64::consts::FRAC_PI_2;
const PI: f64 = std::f64::consts::PI;

/// UR's published standard-DH lengths in mm: (d1, a2, a3, d4, d5, d6). Every UR arm shares the
/// alphas (pi/2, 0, 0, pi/2, -pi/2, 0) and zero joint offsets.
fn ur_standard_dh_lengths_mm(name: &str) -> Option<[f64; 6]> {
    Some(match name {
        "ur3e" => [151.85, -243.55, -213.2, 131.05, 85.35, 92.1],
        "ur5" => [89.159, -425.0, -392.25, 109.15, 94.65, 82.3],
        "ur5e" => [162.5, -425.0, -392.2, 133.3, 99.7, 99.6],
        "ur10" => [127.3, -612.0, -572.3, 163.941, 115.7, 92.2],
        "ur10e" => [180.7, -612.7, -571.55, 174.15, 119.85, 116.55],
        "ur16e" => [180.7, -478.4, -360.0, 174.15, 119.85, 116.55],
        _ => return None,
    })
}

/// The standard-DH table a preset comes from. For `ur3` this is the published cell's own
/// modified-DH table (the dataset README's, d5 = 85.35 mm) written in standard DH, because that
/// table, not UR's, reproduces the published identification.
pub fn preset_standard_dh(name: &str) -> Option<Vec<StandardDhJoint>> {
    let row = |theta_offset_rad, a_mm, d_mm, alpha_rad| StandardDhJoint {
        theta_offset_rad,
        a_mm,
        d_mm,
        alpha_rad,
    };
    if name == "ur3" {
        return Some(vec![
            row(0.0, 0.0, 151.90, HALF_PI),
            row(PI, 243.65, 119.85, 0.0),
            row(0.0, 213.25, 0.0, 0.0),
            row(0.0, 0.0, -9.45, -HALF_PI),
            row(0.0, 0.0, 85.35, HALF_PI),
            row(PI, 0.0, 81.90, 0.0),
        ]);
    }
    let [d1, a2, a3, d4, d5, d6] = ur_standard_dh_lengths_mm(name)?;
    Some(vec![
        row(0.0, 0.0, d1, HALF_PI),
        row(0.0, a2, 0.0, 0.0),
        row(0.0, a3, 0.0, 0.0),
        row(0.0, 0.0, d4, HALF_PI),
        row(0.0, 0.0, d5, -HALF_PI),
        row(0.0, 0.0, d6, 0.0),
    ])
}

/// A `[robot]` table as written, the one raw form of a robot (config files, session.toml,
/// scenario files and robot files all use it): `model = "<preset>"`, or `mdh =
/// [[alpha_prev_rad, a_prev_mm, d_mm, theta_offset_rad], ...]` with an optional `name`. Spanned,
/// so an error can name the line; [`RobotModel::from_table`] validates it.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotTable {
    pub name: Option<String>,
    pub model: Option<Spanned<String>>,
    pub mdh: Option<Spanned<Vec<Vec<f64>>>>,
}

/// What is wrong with a `[robot]` table: the key, the byte offset of its value when known, and
/// the message. Config files and session.toml turn it into their own error.
#[derive(Debug, Clone, PartialEq)]
pub struct RobotProblem {
    pub key: &'static str,
    pub at: Option<usize>,
    pub message: String,
}

impl RobotModel {
    /// The robot model a `[robot]` table describes. Every mdh length is a cell position (mm, within
    /// 100 m) and every angle within two turns (`crate::limits`).
    pub fn from_table(raw: &RobotTable) -> Result<RobotModel, RobotProblem> {
        match (&raw.model, &raw.mdh) {
            (Some(m), Some(_)) => Err(RobotProblem {
                key: "[robot]",
                at: Some(m.span().start),
                message: "give either model = \"<preset>\" or mdh = [...], not both".into(),
            }),
            (Some(m), None) => RobotModel::preset(m.get_ref()).map_err(|e| RobotProblem {
                key: "[robot] model",
                at: Some(m.span().start),
                message: e.to_string(),
            }),
            (None, Some(rows)) => {
                let at = Some(rows.span().start);
                for (i, row) in rows.get_ref().iter().enumerate() {
                    for (j, v) in row.iter().enumerate() {
                        let checked = if j == 1 || j == 2 {
                            limits::position_mm(*v)
                        } else {
                            limits::joint_rad(*v)
                        };
                        if let Err(e) = checked {
                            return Err(RobotProblem {
                                key: "[robot] mdh",
                                at,
                                message: format!("row {} value {}: {e}", i + 1, j + 1),
                            });
                        }
                    }
                }
                let name = raw.name.as_deref().unwrap_or("custom");
                RobotModel::from_mdh_rows(name, rows.get_ref(), "[robot] mdh").map_err(|e| {
                    RobotProblem {
                        key: "[robot] mdh",
                        at,
                        message: match e {
                            RobotError::Invalid { message, .. } => message,
                            other => other.to_string(),
                        },
                    }
                })
            }
            (None, None) => Err(RobotProblem {
                key: "[robot]",
                at: None,
                message:
                    "no robot model: add model = \"ur3\" or mdh = [[alpha_prev_rad, a_prev_mm, \
                      d_mm, theta_offset_rad], ...]"
                        .into(),
            }),
        }
    }
}

impl RobotModel {
    /// A named preset (`ur3`, `ur3e`, `ur5`, `ur5e`, `ur10`, `ur10e`, `ur16e`).
    pub fn preset(name: &str) -> Result<Self, RobotError> {
        let lower = name.to_ascii_lowercase();
        let table = preset_standard_dh(&lower).ok_or_else(|| RobotError::UnknownPreset {
            name: name.to_string(),
            origin: None,
        })?;
        Self::from_standard_dh(&lower, &table)
    }

    /// Whether `name` is a preset (any case).
    pub fn is_preset(name: &str) -> bool {
        preset_standard_dh(&name.to_ascii_lowercase()).is_some()
    }

    /// Converts a standard-DH table. Exact: the two conventions differ only in where alpha and
    /// a are applied, so row i of the modified table takes alpha and a of standard row i-1. The
    /// standard table's last `a` and `alpha` would be a fixed transform after the flange; a
    /// table that has them is refused rather than silently moving the flange.
    pub fn from_standard_dh(name: &str, table: &[StandardDhJoint]) -> Result<Self, RobotError> {
        let last = table.last().ok_or_else(|| RobotError::Invalid {
            origin: name.into(),
            message: "empty DH table".into(),
        })?;
        if last.a_mm != 0.0 || last.alpha_rad != 0.0 {
            return Err(RobotError::Invalid {
                origin: name.into(),
                message: "the last standard-DH row has a non-zero a or alpha; write the table in modified DH".into(),
            });
        }
        let mut joints = Vec::with_capacity(table.len());
        let (mut alpha_prev_rad, mut a_prev_mm) = (0.0, 0.0);
        for row in table {
            joints.push(MdhJoint {
                alpha_prev_rad,
                a_prev_mm,
                d_mm: row.d_mm,
                theta_offset_rad: row.theta_offset_rad,
            });
            alpha_prev_rad = row.alpha_rad;
            a_prev_mm = row.a_mm;
        }
        Ok(RobotModel {
            name: name.to_string(),
            joints,
        })
    }

    /// An explicit modified-DH table; `origin` names where it came from for error messages.
    pub fn from_mdh_rows(name: &str, rows: &[Vec<f64>], origin: &str) -> Result<Self, RobotError> {
        if rows.is_empty() {
            return Err(RobotError::Invalid {
                origin: origin.into(),
                message: "`mdh` has no rows".into(),
            });
        }
        let mut joints = Vec::with_capacity(rows.len());
        for (i, row) in rows.iter().enumerate() {
            if row.len() != 4 {
                return Err(RobotError::Invalid {
                    origin: origin.into(),
                    message: format!(
                        "mdh row {} has {} numbers; each row is [alpha_prev_rad, a_prev_mm, d_mm, theta_offset_rad]",
                        i + 1,
                        row.len()
                    ),
                });
            }
            if let Some(bad) = row.iter().find(|v| !v.is_finite()) {
                return Err(RobotError::Invalid {
                    origin: origin.into(),
                    message: format!("mdh row {} holds {bad}", i + 1),
                });
            }
            joints.push(MdhJoint {
                alpha_prev_rad: row[0],
                a_prev_mm: row[1],
                d_mm: row[2],
                theta_offset_rad: row[3],
            });
        }
        Ok(RobotModel {
            name: name.to_string(),
            joints,
        })
    }

    /// Parses the text of a robot file: either a top-level `mdh = [[...], ...]` (optionally
    /// `name`) or `model = "<preset>"`, or a `[robot]` table as in session.toml (other tables
    /// are then ignored). `origin` (the file's path) is only used in messages.
    pub fn from_toml_document(text: &str, origin: &str) -> Result<Self, RobotError> {
        #[derive(Deserialize)]
        struct WithRobotTable {
            robot: RobotTable,
        }
        let toml_error = |e: toml::de::Error| RobotError::Toml {
            path: origin.into(),
            message: e.to_string(),
        };
        let document: toml::Table = toml::from_str(text).map_err(toml_error)?;
        let table = if document.contains_key("robot") {
            toml::from_str::<WithRobotTable>(text)
                .map_err(toml_error)?
                .robot
        } else {
            toml::from_str::<RobotTable>(text).map_err(toml_error)?
        };
        Self::from_toml_table(&table, origin)
    }

    /// Parses a robot model from TOML text (the `[robot]` table's contents or a whole file).
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Self, RobotError> {
        let table: RobotTable = toml::from_str(text).map_err(|e| RobotError::Toml {
            path: origin.into(),
            message: e.to_string(),
        })?;
        Self::from_toml_table(&table, origin)
    }

    /// [`RobotModel::from_table`] with its problem as an error naming `origin`.
    fn from_toml_table(table: &RobotTable, origin: &str) -> Result<Self, RobotError> {
        Self::from_table(table).map_err(|problem| match (&table.model, problem.key) {
            (Some(model), "[robot] model") => RobotError::UnknownPreset {
                name: model.get_ref().clone(),
                origin: Some(origin.into()),
            },
            _ => RobotError::Invalid {
                origin: origin.into(),
                message: problem.message,
            },
        })
    }

    /// Number of joints.
    pub fn dof(&self) -> usize {
        self.joints.len()
    }

    /// Forward kinematics: `0_from_6`, the flange in the robot base frame, for joint angles `q` (rad).
    /// Panics if `q.len() != dof()`; callers validate joint counts at their input boundary.
    pub fn base_from_flange(&self, q_rad: &[f64]) -> Pose {
        assert_eq!(
            q_rad.len(),
            self.dof(),
            "joint count checked at the input boundary"
        );
        let mut pose = Pose::identity();
        for (joint, q) in self.joints.iter().zip(q_rad) {
            pose *= link_transform(joint, q + joint.theta_offset_rad);
        }
        pose
    }

    /// Every frame of the chain in the base frame: element i is `0_from_(i+1)`.
    pub fn base_from_links(&self, q_rad: &[f64]) -> Vec<Pose> {
        assert_eq!(
            q_rad.len(),
            self.dof(),
            "joint count checked at the input boundary"
        );
        let mut pose = Pose::identity();
        self.joints
            .iter()
            .zip(q_rad)
            .map(|(joint, q)| {
                pose *= link_transform(joint, q + joint.theta_offset_rad);
                pose
            })
            .collect()
    }

    /// Geometric Jacobian of the flange (6 x dof, base frame): rows 0..3 the linear velocity of
    /// the flange origin in mm/rad, rows 3..6 the angular velocity in rad/rad. In modified DH,
    /// joint i turns about the z axis of frame i itself.
    pub fn flange_jacobian(&self, q_rad: &[f64]) -> DMatrix<f64> {
        let frames = self.base_from_links(q_rad);
        let flange = frames
            .last()
            .expect("a model has at least one joint")
            .translation
            .vector;
        let mut jac = DMatrix::zeros(6, self.dof());
        for (i, frame) in frames.iter().enumerate() {
            let axis = frame.rotation * Vector3::z();
            let lever = flange - frame.translation.vector;
            jac.fixed_view_mut::<3, 1>(0, i)
                .copy_from(&axis.cross(&lever));
            jac.fixed_view_mut::<3, 1>(3, i).copy_from(&axis);
        }
        jac
    }
}

/// `A_{i-1,i} = Rx(alpha_prev) * Tx(a_prev) * Rz(theta) * Tz(d)`.
fn link_transform(joint: &MdhJoint, theta_rad: f64) -> Pose {
    let rx = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), joint.alpha_prev_rad);
    let rz = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), theta_rad);
    // Rx * Tx = Tx * Rx (same axis), so the link is a translation a along x, rotation alpha
    // about x, rotation theta about z, then d along the new z.
    let rotation = rx * rz;
    let translation =
        Vector3::new(joint.a_prev_mm, 0.0, 0.0) + rotation * Vector3::new(0.0, 0.0, joint.d_mm);
    Isometry3::from_parts(Translation3::from(translation), rotation)
}

/// Forward kinematics of a standard-DH table, as a 4x4 matrix; kept for checking conversions.
pub fn standard_dh_forward(table: &[StandardDhJoint], q_rad: &[f64]) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    for (row, q) in table.iter().zip(q_rad) {
        let theta = q + row.theta_offset_rad;
        let (st, ct) = theta.sin_cos();
        let (sa, ca) = row.alpha_rad.sin_cos();
        #[rustfmt::skip]
        let t = Matrix4::new(
            ct, -st * ca,  st * sa, row.a_mm * ct,
            st,  ct * ca, -ct * sa, row.a_mm * st,
            0.0,      sa,       ca, row.d_mm,
            0.0,     0.0,      0.0, 1.0,
        );
        m *= t;
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample_joint_sets(dof: usize) -> Vec<Vec<f64>> {
        (0..20)
            .map(|k| {
                (0..dof)
                    .map(|j| ((k * 7 + j * 3) as f64 * 0.731).sin() * 3.0)
                    .collect()
            })
            .collect()
    }

    #[test]
    fn every_preset_matches_the_standard_dh_chain_it_came_from() {
        for name in PRESET_NAMES {
            let model = RobotModel::preset(name).unwrap();
            let table = preset_standard_dh(name).unwrap();
            for q in sample_joint_sets(6) {
                let mdh = model.base_from_flange(&q).to_homogeneous();
                let std = standard_dh_forward(&table, &q);
                assert!((mdh - std).abs().max() < 1e-9, "{name} differs at q={q:?}");
            }
        }
    }

    #[test]
    fn ur3_preset_is_the_published_modified_dh_table() {
        let m = RobotModel::preset("ur3").unwrap();
        let expected = [
            [0.0, 0.0, 151.90, 0.0],
            [HALF_PI, 0.0, 119.85, PI],
            [0.0, 243.65, 0.0, 0.0],
            [0.0, 213.25, -9.45, 0.0],
            [-HALF_PI, 0.0, 85.35, 0.0],
            [HALF_PI, 0.0, 81.90, PI],
        ];
        for (j, e) in m.joints.iter().zip(expected) {
            assert_eq!(
                [j.alpha_prev_rad, j.a_prev_mm, j.d_mm, j.theta_offset_rad],
                e
            );
        }
    }

    #[test]
    fn ur5e_reach_at_zero_is_the_published_arm_length() {
        // At q = 0 a UR arm lies stretched along -x: x = a2 + a3, y = -(d4 + d6), z = d1 - d5.
        let p = RobotModel::preset("ur5e")
            .unwrap()
            .base_from_flange(&[0.0; 6])
            .translation
            .vector;
        assert!(
            (p - Vector3::new(-817.2, -232.9, 62.8)).norm() < 1e-9,
            "{p}"
        );
    }

    #[test]
    fn flange_jacobian_matches_central_differences() {
        for name in ["ur3", "ur10e"] {
            let model = RobotModel::preset(name).unwrap();
            for q in sample_joint_sets(6).into_iter().take(5) {
                let jac = model.flange_jacobian(&q);
                let h = 1e-6;
                for i in 0..6 {
                    let (mut qp, mut qm) = (q.clone(), q.clone());
                    qp[i] += h;
                    qm[i] -= h;
                    let (tp, tm) = (model.base_from_flange(&qp), model.base_from_flange(&qm));
                    let lin = (tp.translation.vector - tm.translation.vector) / (2.0 * h);
                    let ang = (tp.rotation * tm.rotation.inverse()).scaled_axis() / (2.0 * h);
                    let (al, aa) = (
                        jac.fixed_view::<3, 1>(0, i).into_owned(),
                        jac.fixed_view::<3, 1>(3, i).into_owned(),
                    );
                    assert!(
                        (lin - al).norm() <= 1e-6 * al.norm().max(1.0),
                        "{name} lin col {i}"
                    );
                    assert!((ang - aa).norm() <= 1e-6, "{name} ang col {i}");
                }
            }
        }
    }

    #[test]
    fn explicit_tables_are_validated() {
        let ok =
            RobotModel::from_toml_str("mdh = [[0, 0, 100, 0], [1.5707963, 0, 0, 0]]", "t.toml")
                .unwrap();
        assert_eq!(ok.dof(), 2);
        let err = RobotModel::from_toml_str("mdh = [[0, 0, 100]]", "t.toml")
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("t.toml") && err.contains("row 1 has 3 numbers"),
            "{err}"
        );
        let err = RobotModel::from_toml_str("model = \"ur4\"", "t.toml")
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("t.toml: unknown robot model 'ur4'") && err.contains("ur3e"),
            "{err}"
        );
        let err = RobotModel::from_toml_document("[robot]\nmodel = \"ur4\"\n", "r.toml")
            .unwrap_err()
            .to_string();
        assert!(
            err.starts_with("r.toml: unknown robot model 'ur4'"),
            "{err}"
        );
        let top = RobotModel::from_toml_document(
            "name = \"arm\"\nmdh = [[0, 0, 100, 0], [1.5707963, 0, 0, 0]]\n",
            "a.toml",
        )
        .unwrap();
        assert_eq!((top.name.as_str(), top.dof()), ("arm", 2));
        assert!(RobotModel::preset("kuka").is_err());
        assert!(RobotModel::is_preset("UR5e") && !RobotModel::is_preset("kuka"));
    }

    #[test]
    fn a_robot_table_names_the_line_of_its_bad_value() {
        let text = "# cellwatch\n[robot]\nmodel = \"ur99\"\n";
        let raw: std::collections::BTreeMap<String, RobotTable> = toml::from_str(text).unwrap();
        let p = RobotModel::from_table(&raw["robot"]).unwrap_err();
        assert_eq!(p.key, "[robot] model");
        assert_eq!(text[..p.at.unwrap()].matches('\n').count() + 1, 3);
        assert!(p.message.contains("ur99"), "{p:?}");

        let text = "[robot]\nmdh = [[0, 0, 1e9, 0]]\n";
        let raw: std::collections::BTreeMap<String, RobotTable> = toml::from_str(text).unwrap();
        let p = RobotModel::from_table(&raw["robot"]).unwrap_err();
        assert!(
            p.message.contains("row 1 value 3") && p.message.contains("100 m"),
            "{p:?}"
        );

        let text = "[robot]\nmdh = [[0, 0, 100, 0], [1.5707963, 0, 0, 0]]\nname = \"two\"\n";
        let raw: std::collections::BTreeMap<String, RobotTable> = toml::from_str(text).unwrap();
        let m = RobotModel::from_table(&raw["robot"]).unwrap();
        assert_eq!((m.name.as_str(), m.dof()), ("two", 2));
    }
}
