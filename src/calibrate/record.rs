//! A calibration as the appliance keeps it ([`CalibrationRecord`]): the JSON object `cellwatch
//! identify` and `cellwatch calibrate` print (the world_from_base `base`, the flange_from_tool
//! `tool`, the residuals, ...), kept as it came, with an id (the first 12 hex digits of the
//! SHA-256 of that object's text, so the same result is always the same id), the time it came
//! into force and where it came from; and the check that such an object holds a usable base and
//! tool. Pure: storing it is `store::calibration`'s.
//!
//! Must not touch: files, how calibrations are computed.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use sha2::{Digest, Sha256};

use crate::geometry::{pose_from_parts, Pose};

/// One calibration as the box keeps it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationRecord {
    pub id: String,
    /// When it came into force, RFC 3339 UTC.
    pub ts: String,
    /// Where it came from: `file:PATH` or `field recalibration`.
    pub source: String,
    /// SHA-256 (hex) of the file it was taken from, for a calibration from a file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub file_sha256: Option<String>,
    /// The identify / calibrate JSON object.
    pub result: Value,
}

impl CalibrationRecord {
    /// A record of `result` (checked: it must hold a usable base and tool).
    pub fn new(
        result: Value,
        ts: String,
        source: String,
        file_sha256: Option<String>,
    ) -> Result<CalibrationRecord, String> {
        transforms_of(&result).map_err(|(field, message)| format!("{field}: {message}"))?;
        Ok(CalibrationRecord {
            id: calibration_id(&result),
            ts,
            source,
            file_sha256,
            result,
        })
    }

    /// world_from_base and flange_from_tool.
    pub fn transforms(&self) -> Result<(Pose, Pose), String> {
        transforms_of(&self.result).map_err(|(field, message)| format!("{field}: {message}"))
    }

    /// What `…/calibration` carries: the result object with `id` and `ts` added.
    pub fn payload(&self) -> Value {
        let mut v = self.result.clone();
        if let Value::Object(m) = &mut v {
            m.insert("id".into(), Value::from(self.id.clone()));
            m.insert("ts".into(), Value::from(self.ts.clone()));
        }
        v
    }
}

/// The first 12 hex digits of the SHA-256 of the object's JSON text.
pub fn calibration_id(result: &Value) -> String {
    let digest = Sha256::digest(result.to_string().as_bytes());
    digest.iter().take(6).map(|b| format!("{b:02x}")).collect()
}

/// A pose `{"translation_mm": [x, y, z], "rotation": [[...], [...], [...]]}` at `field`.
fn pose_at(result: &Value, field: &str, rotation_required: bool) -> Result<Pose, (String, String)> {
    let obj = result
        .get(field)
        .ok_or_else(|| (field.to_string(), "missing".to_string()))?;
    let t = obj
        .get("translation_mm")
        .and_then(Value::as_array)
        .filter(|a| a.len() == 3)
        .ok_or_else(|| {
            (
                format!("{field}.translation_mm"),
                "must be [x, y, z] in mm".to_string(),
            )
        })?;
    let mut xyz = [0.0; 3];
    for (k, v) in t.iter().enumerate() {
        xyz[k] = v
            .as_f64()
            .filter(|x| x.is_finite() && x.abs() < 1e5)
            .ok_or_else(|| {
                (
                    format!("{field}.translation_mm[{k}]"),
                    format!("{v} is not a length in mm"),
                )
            })?;
    }
    let rotation = match obj.get("rotation") {
        None if !rotation_required => Matrix3::identity(),
        None => return Err((format!("{field}.rotation"), "missing".into())),
        Some(r) => {
            let rows = r.as_array().filter(|a| a.len() == 3).ok_or_else(|| {
                (
                    format!("{field}.rotation"),
                    "must be a 3x3 matrix (three rows of three)".to_string(),
                )
            })?;
            let mut m = Matrix3::zeros();
            for (i, row) in rows.iter().enumerate() {
                let row = row.as_array().filter(|a| a.len() == 3).ok_or_else(|| {
                    (
                        format!("{field}.rotation[{i}]"),
                        "must be a row of three numbers".to_string(),
                    )
                })?;
                for (j, v) in row.iter().enumerate() {
                    m[(i, j)] = v.as_f64().filter(|x| x.is_finite()).ok_or_else(|| {
                        (
                            format!("{field}.rotation[{i}][{j}]"),
                            format!("{v} is not a number"),
                        )
                    })?;
                }
            }
            let orthogonality = (m.transpose() * m - Matrix3::identity()).abs().max();
            if orthogonality > 1e-6 || m.determinant() < 0.0 {
                return Err((
                    format!("{field}.rotation"),
                    format!(
                        "is not a rotation (R^T R differs from I by {orthogonality:.1e}, det {:.3})",
                        m.determinant()
                    ),
                ));
            }
            m
        }
    };
    Ok(pose_from_parts(&rotation, &Vector3::from(xyz)))
}

pub(crate) fn transforms_of(result: &Value) -> Result<(Pose, Pose), (String, String)> {
    if !result.is_object() {
        return Err(("(top level)".into(), "must be a JSON object".into()));
    }
    if result.get("usable") == Some(&Value::Bool(false)) {
        return Err((
            "usable".into(),
            "false: the solver marked this result unusable (see its findings); calibrate again"
                .into(),
        ));
    }
    Ok((
        pose_at(result, "base", true)?,
        pose_at(result, "tool", false)?,
    ))
}

/// A calibration result of the identify / calibrate JSON shape, base translated by `x` mm:
/// what the record's and the store's tests take.
#[cfg(test)]
pub(crate) fn sample_result(x: f64) -> Value {
    serde_json::json!({
        "model": "rigid",
        "usable": true,
        "base": {"translation_mm": [x, 2.0, 3.0],
                 "rotation": [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]},
        "tool": {"translation_mm": [0.0, 0.0, 67.0]}
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn result(x: f64) -> Value {
        sample_result(x)
    }

    #[test]
    fn a_record_reads_its_transforms_and_carries_id_and_ts_in_its_payload() {
        let r = CalibrationRecord::new(
            result(1.0),
            "2026-12-13T00:00:00Z".into(),
            "test".into(),
            None,
        )
        .unwrap();
        let (base, tool) = r.transforms().unwrap();
        assert_eq!(base.translation.vector, Vector3::new(1.0, 2.0, 3.0));
        assert!((base.rotation * Vector3::x() - Vector3::y()).norm() < 1e-12);
        assert_eq!(tool.translation.vector.z, 67.0);
        let p = r.payload();
        assert_eq!(p["id"], Value::from(r.id.clone()));
        assert_eq!(p["model"], "rigid");
        assert_eq!(r.id.len(), 12);
        assert_eq!(r.id, calibration_id(&result(1.0)));
        assert_ne!(r.id, calibration_id(&result(1.5)));
    }

    #[test]
    fn bad_calibrations_name_the_field() {
        let cases = [
            (serde_json::json!([1, 2]), "(top level)"),
            (serde_json::json!({"usable": false, "base": {}}), "usable"),
            (
                serde_json::json!({"tool": {"translation_mm": [0, 0, 0]}}),
                "base: missing",
            ),
            (
                serde_json::json!({"base": {"translation_mm": [0, 0]}, "tool": {}}),
                "base.translation_mm",
            ),
            (
                serde_json::json!({"base": {"translation_mm": [0, 0, 0],
                    "rotation": [[1, 0, 0], [0, 2, 0], [0, 0, 1]]}, "tool": {"translation_mm": [0, 0, 0]}}),
                "base.rotation: is not a rotation",
            ),
            (
                serde_json::json!({"base": {"translation_mm": [0, 0, 0],
                    "rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}, "tool": {"translation_mm": [0, "a", 0]}}),
                "tool.translation_mm[1]",
            ),
        ];
        for (value, expected) in cases {
            let e =
                CalibrationRecord::new(value.clone(), "t".into(), "s".into(), None).unwrap_err();
            assert!(e.contains(expected), "{value}: {e}");
        }
    }
}
