//! The reference layout as the box keeps it in `STATE_DIR/layout/layout-NNNNNN.json` (the
//! versioned store): each component's world_from_component and the camera_from_world at the
//! time, why the version was written, and the components alarmed as moved then. Pure: the
//! shell stores and loads it.
//!
//! Must not touch: files.

use serde::{Deserialize, Serialize};

use crate::geometry::Pose;
use crate::monitor::{ComponentSpec, Layout};

/// A pose as stored and published: translation (mm) and unit quaternion (w, x, y, z).
#[derive(Debug, Clone, Copy, Serialize, Deserialize, PartialEq)]
pub struct StoredPose {
    pub translation_mm: [f64; 3],
    pub quaternion_wxyz: [f64; 4],
}

impl From<&Pose> for StoredPose {
    fn from(p: &Pose) -> Self {
        let q = p.rotation.quaternion();
        StoredPose {
            translation_mm: [p.translation.x, p.translation.y, p.translation.z],
            quaternion_wxyz: [q.w, q.i, q.j, q.k],
        }
    }
}

impl StoredPose {
    pub fn to_pose(self) -> Option<Pose> {
        let [w, x, y, z] = self.quaternion_wxyz;
        let t = self.translation_mm;
        let all = [w, x, y, z, t[0], t[1], t[2]];
        if all.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let q = nalgebra::Quaternion::new(w, x, y, z);
        if (q.norm() - 1.0).abs() > 1e-3 {
            return None;
        }
        Some(Pose::from_parts(
            nalgebra::Vector3::from(t).into(),
            nalgebra::UnitQuaternion::from_quaternion(q),
        ))
    }
}

/// The reference layout as stored in `STATE_DIR/layout/layout-NNNNNN.json`.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct StoredLayout {
    /// Why this version was written (`established`, `rebaseline`, `reference_moved`, ...).
    pub reason: String,
    pub ts: String,
    pub camera_from_world: Option<StoredPose>,
    /// world_from_component by component name.
    pub components: std::collections::BTreeMap<String, StoredPose>,
    /// Components alarmed as moved when this version was written (restored after a restart,
    /// so a component still out of place is not alarmed twice).
    #[serde(default)]
    pub moved: Vec<String>,
}

impl StoredLayout {
    /// The monitor's layout for `components` (a component the stored version lacks, or whose
    /// pose does not read, has no reference).
    pub fn to_layout(&self, components: &[ComponentSpec]) -> Layout {
        Layout {
            world_from_component: components
                .iter()
                .map(|c| self.components.get(&c.name).and_then(|p| p.to_pose()))
                .collect(),
            camera_from_world: self.camera_from_world.and_then(|p| p.to_pose()),
        }
    }
}
