use super::*;
use crate::geometry::pose_from_parts;
use crate::robot::RobotModel;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// An ideal camera: 800 px focal length, 1280 x 720, no bounds.
struct Pinhole;
impl Projection for Pinhole {
    fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        (p.z > 1.0).then(|| Vector2::new(800.0 * p.x / p.z + 640.0, 800.0 * p.y / p.z + 360.0))
    }
}

fn square(
    id: u32,
    centre: Vector3<f64>,
    rig: CornerRig,
) -> Vec<(CornerRig, u32, u8, Vector3<f64>)> {
    [(-1.0, 1.0), (1.0, 1.0), (1.0, -1.0), (-1.0, -1.0)]
        .iter()
        .enumerate()
        .map(|(k, (x, y))| {
            (
                rig,
                id,
                k as u8,
                centre + Vector3::new(30.0 * x, 30.0 * y, 0.0),
            )
        })
        .collect()
}

/// A UR3 on a table seen from 2 m above, `stops` stops with 0.2 px of noise per corner.
fn scene(stops: usize) -> (Vec<ImageObservation>, BundleState) {
    let robot = RobotModel::preset("ur3").unwrap();
    let truth = BundleState {
        camera_from_world: vec![pose_from_parts(
            &exp_so3(&Vector3::new(std::f64::consts::PI, 0.0, 0.0)),
            &Vector3::new(0.0, 0.0, 2000.0),
        )],
        world_from_base: pose_from_parts(
            &exp_so3(&Vector3::new(0.0, 0.0, 0.3)),
            &Vector3::new(400.0, 300.0, 0.0),
        ),
        flange_from_tool: pose_from_parts(
            &exp_so3(&Vector3::new(0.1, -0.2, 0.4)),
            &Vector3::new(5.0, -3.0, 60.0),
        ),
    };
    let mut corners = Vec::new();
    for (id, (x, y)) in [(0.0, 0.0), (120.0, 0.0), (0.0, 120.0), (120.0, 120.0)]
        .iter()
        .enumerate()
    {
        corners.extend(square(
            id as u32,
            Vector3::new(*x, *y, 0.0),
            CornerRig::World,
        ));
    }
    corners.extend(square(0, Vector3::new(0.0, 0.0, 0.0), CornerRig::Tool));
    corners.extend(square(1, Vector3::new(0.0, 70.0, 10.0), CornerRig::Tool));
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let images = (0..stops)
        .map(|stop| {
            let q: Vec<f64> = [0.0, -1.2, 1.3, -1.6, -1.57, 0.0]
                .iter()
                .map(|q| q + rng.gen_range(-0.5..0.5))
                .collect();
            let base_from_flange = robot.base_from_flange(&q);
            let observed = corners
                .iter()
                .map(|&(rig, marker_id, corner, rig_point_mm)| {
                    let image = ImageObservation {
                        camera: 0,
                        stop: stop as i64,
                        base_from_flange,
                        corners: vec![],
                    };
                    let c = CornerObservation {
                        rig,
                        marker_id,
                        corner,
                        rig_point_mm,
                        pixel: Vector2::zeros(),
                    };
                    let uv = model_pixel(&Pinhole, &truth, 0, &image.base_from_flange, &c)
                        .expect("in front of the camera");
                    let noise =
                        Vector2::new(rng.gen_range(-0.35..0.35), rng.gen_range(-0.35..0.35));
                    CornerObservation {
                        pixel: uv + noise,
                        ..c
                    }
                })
                .collect();
            ImageObservation {
                camera: 0,
                stop: stop as i64,
                base_from_flange,
                corners: observed,
            }
        })
        .collect();
    (images, truth)
}

fn perturbed(s: &BundleState) -> BundleState {
    let nudge = pose_from_parts(
        &exp_so3(&Vector3::new(0.01, -0.01, 0.02)),
        &Vector3::new(5.0, -4.0, 3.0),
    );
    BundleState {
        camera_from_world: s.camera_from_world.iter().map(|p| p * nudge).collect(),
        world_from_base: s.world_from_base * nudge,
        flange_from_tool: s.flange_from_tool * nudge,
    }
}

#[test]
fn too_few_stops_leave_every_std_undetermined_and_say_how_many_more() {
    let options = BundleOptions::default();
    let (images, truth) = scene(3);
    let result = adjust(&images, &[Pinhole], &perturbed(&truth), &options).unwrap();
    assert!(result.termination.converged(), "{:?}", result.termination);
    let s = solution(&result, &[], 1);
    assert!(
        s.parameters.iter().all(|p| p.std.is_none()),
        "{:?}",
        s.parameters
    );
    assert!(!s.is_usable());
    assert!(
        s.findings
            .iter()
            .any(|f| f.contains("3 poses give 18 equations")
                && f.contains("record at least 3 more poses")),
        "{:?}",
        s.findings
    );
    // Six stops are enough (6 x 6 equations for 12 unknowns: 24 degrees of freedom).
    let (images, truth) = scene(6);
    let result = adjust(&images, &[Pinhole], &perturbed(&truth), &options).unwrap();
    let cov = &result.base_tool_covariance;
    let error =
        result.state.world_from_base.translation.vector - truth.world_from_base.translation.vector;
    for i in 0..3 {
        let std = cov.std(i).expect("determined");
        assert!(
            error[i].abs() < 5.0 * std,
            "axis {i}: error {} std {std}",
            error[i]
        );
    }
    assert!((3..12).all(|i| cov.std(i).is_some()));
}

#[test]
fn errors_say_why_the_adjustment_cannot_run() {
    let (images, truth) = scene(4);
    let options = BundleOptions::default();
    let err = adjust(&images[..0], &[Pinhole], &truth, &options).unwrap_err();
    assert_eq!(
        err.to_string(),
        "0 corners give 0 equations, fewer than the 18 unknowns (base, tool and 1 camera(s))"
    );
    let mut behind = truth.clone();
    behind.camera_from_world[0].translation.vector.z = -100.0;
    let err = adjust(&images, &[Pinhole], &behind, &options).unwrap_err();
    assert!(
        matches!(
            err,
            BundleError::BehindCamera {
                image: 0,
                stop: 0,
                camera: 0,
                rig: "world",
                marker_id: 0,
                corner: 0
            }
        ),
        "{err}"
    );
    assert!(
        err.to_string()
            .contains("corner 0 of marker 0 of the world rig in image 0"),
        "{err}"
    );
    let err = adjust(&images, &[Pinhole, Pinhole], &truth, &options).unwrap_err();
    assert!(matches!(err, BundleError::UnknownCamera { .. }), "{err}");
}

#[test]
fn the_cluster_robust_covariance_groups_corners_by_identity_not_by_coordinates() {
    // 40 stops: enough clusters for the sandwich estimate (twice the 18 parameters).
    let (images, truth) = scene(40);
    let options = BundleOptions::default();
    let a = adjust(&images, &[Pinhole], &truth, &options).unwrap();
    // The same corners with their zero coordinates written as -0.0 in every other image:
    // equal numbers with other bits, so clusters keyed on the float bits would split.
    let mut flipped = images.clone();
    for image in flipped.iter_mut().step_by(2) {
        for c in &mut image.corners {
            c.rig_point_mm = c.rig_point_mm.map(|v| if v == 0.0 { -0.0 } else { v });
        }
    }
    let b = adjust(&flipped, &[Pinhole], &truth, &options).unwrap();
    let (ma, mb) = (
        &a.base_tool_covariance.matrix,
        &b.base_tool_covariance.matrix,
    );
    assert!(
        (ma - mb).norm() <= 1e-9 * ma.norm(),
        "the covariance changed with the bits of equal coordinates"
    );
    // Giving two corners of one rig the same identity merges their clusters: it matters.
    let mut merged = images.clone();
    for image in &mut merged {
        for c in &mut image.corners {
            if c.rig == CornerRig::World {
                c.marker_id = 0;
                c.corner = 0;
            }
        }
    }
    let m = adjust(&merged, &[Pinhole], &truth, &options).unwrap();
    assert!((&m.base_tool_covariance.matrix - ma).norm() > 1e-6 * ma.norm());
}
