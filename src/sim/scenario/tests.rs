use super::*;

const RIGS: &[&str] = &["world", "fixture-a", "pallet", "tool"];

/// The virtual cell's camera and robot (defaults), so its paths show both rigs.
const ROBOT_CELL: &str = "camera_position_mm = [600.0, -500.0, 1000.0]\n\
    camera_target_mm = [145.0, 75.0, 30.0]\nsupersampling = 1\nnoise_sigma = 1.0\n\
    [robot]\nmodel = \"ur3\"\ntool_rig = \"tool\"\n";

fn parse(text: &str) -> Result<Scenario, ScenarioError> {
    Scenario::from_toml_str(text, "s.toml", RIGS)
}

#[test]
fn moves_hides_and_light_follow_the_timeline() {
    let s = parse(
        r#"
duration_s = 20.0
[[component]]
rig = "fixture-a"
translation_mm = [300.0, 0.0, 0.0]
[[move]]
at_s = 5.0
rig = "fixture-a"
translation_mm = [3.0, 0.0, 0.0]
[[move]]
at_s = 8.0
rig = "world"
translation_mm = [0.0, 10.0, 0.0]
[[hide]]
rig = "fixture-a"
from_s = 10.0
to_s = 12.0
[[light]]
at_s = 15.0
gain = 0.7
offset = 5.0
"#,
    )
    .unwrap();
    assert_eq!(s.frame_count(), Some(200));
    let before = s.at(4.9);
    assert!((before.world_from_component[0].translation.x - 300.0).abs() < 1e-9);
    let after = s.at(5.0);
    assert!((after.world_from_component[0].translation.x - 303.0).abs() < 1e-9);
    // The world rig moved: the component stays in the room, so in b it moved by -10 mm in y.
    let w = s.at(9.0);
    assert!((w.world_from_component[0].translation.y + 10.0).abs() < 1e-9);
    assert_eq!(w.camera_from_component[0], after.camera_from_component[0]);
    assert!(s.at(11.0).component_hidden[0] && !s.at(12.0).component_hidden[0]);
    assert_eq!((s.at(16.0).gain, s.at(16.0).offset), (0.7, 5.0));
    assert_eq!(s.at(1.0).gain, 1.0);
}

#[test]
fn bad_scenarios_name_the_key() {
    let e = |t: &str| parse(t).unwrap_err().to_string();
    assert!(e("fps = 0.0").contains("fps"));
    assert!(
        e("[[component]]\nrig = \"nope\"\ntranslation_mm = [0.0, 0.0, 0.0]")
            .contains("unknown rig 'nope'")
    );
    assert!(e("[[move]]\nat_s = -1.0\nrig = \"world\"").contains("move[0].at_s"));
    assert!(e("[[hide]]\nrig = \"camera\"\nfrom_s = 3.0\nto_s = 2.0").contains("hide[0].to_s"));
    assert!(e("[[light]]\nat_s = 1.0\ngain = 9.0").contains("light[0].gain"));
    assert!(e("colour = 3").contains("unknown field"));
    assert!(e("camera_position_mm = [1e9, 0.0, 0.0]").contains("camera_position_mm"));
}

#[test]
fn a_robot_table_takes_the_virtual_cells_geometry_by_default() {
    let s = parse(ROBOT_CELL).unwrap();
    let r = s.robot.as_ref().unwrap();
    let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 1, 1280, 720);
    assert_eq!(r.world_from_base, cell.world_from_base);
    assert_eq!(r.flange_from_tool, cell.flange_from_tool);
    assert_eq!(r.home_q_rad, cell.nominal_q_rad);
    assert_eq!(r.tool_rig, "tool");
    // Given parts replace the defaults.
    let s = parse(
        "[robot]\nmodel = \"ur5\"\ntool_rig = \"tool\"\nbase_translation_mm = [0.0, 400.0, 0.0]\n\
         base_rotation_deg = [0.0, 0.0, 90.0]\ntool_translation_mm = [0.0, 0.0, 60.0]\n\
         tool_rotation_deg = [0.0, 0.0, 0.0]\nhome_q_rad = [0.0, -1.6, 1.6, -1.6, -1.6, 0.0]\n",
    )
    .unwrap();
    let r = s.robot.unwrap();
    assert_eq!(r.model.name, "ur5");
    assert!((r.world_from_base.translation.vector - Vector3::new(0.0, 400.0, 0.0)).norm() < 1e-12);
    assert!((r.world_from_base.rotation.angle().to_degrees() - 90.0).abs() < 1e-9);
    assert_eq!(r.flange_from_tool, Pose::translation(0.0, 0.0, 60.0));
    assert_eq!(r.home_q_rad[1], -1.6);
    // Without a [robot]: no truth, nothing drawn.
    let plain = parse("fps = 5.0").unwrap();
    assert!(plain.robot.is_none() && plain.at(0.0).world_from_base.is_none());
    assert!(plain.at(0.0).tool_hidden && plain.camera_from_tool(0.0, None).is_none());
}

#[test]
fn bad_robot_keys_are_named() {
    let e = |t: &str| parse(t).unwrap_err().to_string();
    let robot = "[robot]\nmodel = \"ur3\"\ntool_rig = \"tool\"\n";
    let with = |extra: &str| e(&format!("{robot}{extra}"));
    assert!(e("[robot]\nmodel = \"ur4\"\ntool_rig = \"tool\"")
        .contains("robot.model: unknown robot model 'ur4'"));
    assert!(e("[robot]\nmodel = \"ur3\"\ntool_rig = \"gripper\"")
        .contains("robot.tool_rig: unknown rig 'gripper'"));
    assert!(e("[robot]\nmodel = \"ur3\"\ntool_rig = \"world\"").contains("robot.tool_rig"));
    assert!(e("[robot]\ntool_rig = \"tool\"").contains("model"));
    assert!(e("[robot]\nmodel = \"ur3\"").contains("tool_rig"));
    assert!(with("colour = 1").contains("unknown field"));
    assert!(with("base_translation_mm = [1e9, 0.0, 0.0]").contains("robot.base_translation_mm"));
    assert!(with("tool_translation_mm = [0.0, 1e9, 0.0]").contains("robot.tool_translation_mm"));
    assert!(with("base_rotation_deg = [0.0, 0.0, 400.0]").contains("robot.base_rotation_deg"));
    assert!(with("tool_rotation_deg = [0.0, -400.0, 0.0]").contains("robot.tool_rotation_deg"));
    assert!(with("base_translation_mm = [0.0, 0.0]").contains("base_translation_mm"));
    assert!(
        with("home_q_rad = [0.0, 1.0]").contains("robot.home_q_rad: 2 joint values, but ur3 has 6")
    );
    assert!(with("home_q_rad = [0.0, 1.0, 2.0, 3.0, 4.0, 90.0]").contains("robot.home_q_rad"));
    // "robot" needs a [robot]; the tool rig moves only with the robot; it is no component.
    let m = e("[[move]]\nat_s = 1.0\nrig = \"robot\"");
    assert!(
        m.contains("move[0].rig") && m.contains("needs a [robot]"),
        "{m}"
    );
    assert!(e("[[hide]]\nrig = \"robot\"\nfrom_s = 1.0\nto_s = 2.0").contains("hide[0].rig"));
    let m = with("[[move]]\nat_s = 1.0\nrig = \"tool\"");
    assert!(
        m.contains("move[0].rig") && m.contains("move \"robot\""),
        "{m}"
    );
    let c = with("[[component]]\nrig = \"tool\"\ntranslation_mm = [0.0, 0.0, 0.0]");
    assert!(
        c.contains("component[0].rig") && c.contains("tool rig"),
        "{c}"
    );
    assert!(e("[[move]]\nat_s = 1.0\nrig = \"nope\"").contains("world, camera)"));
    assert!(with("[[move]]\nat_s = 1.0\nrig = \"nope\"").contains("world, camera, robot)"));
}

#[test]
fn the_robot_base_moves_and_hides_on_the_timeline() {
    let s = parse(&format!(
        "{ROBOT_CELL}[[move]]\nat_s = 2.0\nrig = \"robot\"\ntranslation_mm = [2.0, 0.0, 0.0]\n\
         rotation_deg = [0.0, 0.0, 1.0]\n\
         [[move]]\nat_s = 4.0\nrig = \"world\"\ntranslation_mm = [0.0, 5.0, 0.0]\n\
         [[hide]]\nrig = \"robot\"\nfrom_s = 6.0\nto_s = 7.0\n\
         [[hide]]\nrig = \"tool\"\nfrom_s = 8.0\nto_s = 9.0\n"
    ))
    .unwrap();
    let start = s.robot.as_ref().unwrap().world_from_base;
    let q = s.robot.as_ref().unwrap().home_q_rad.clone();
    assert_eq!(s.at(1.9).world_from_base, Some(start));
    let moved = s.at(2.0).world_from_base.unwrap();
    // Translated in the room's axes, turned about its own origin.
    assert!(
        (moved.translation.vector - start.translation.vector - Vector3::new(2.0, 0.0, 0.0)).norm()
            < 1e-9
    );
    assert!(
        ((start.rotation.inverse() * moved.rotation)
            .angle()
            .to_degrees()
            - 1.0)
            .abs()
            < 1e-9
    );
    // The world rig moved by +5 mm in y: the base, still in the room, is 5 mm lower in y in b.
    let w = s.at(4.0).world_from_base.unwrap();
    assert!(
        (w.translation.vector - moved.translation.vector + Vector3::new(0.0, 5.0, 0.0)).norm()
            < 1e-9
    );
    // camera_from_tool follows the base and the joints.
    let at = s.at(2.0);
    let truth = at.camera_from_world * moved * s.robot.as_ref().unwrap().base_from_tool(Some(&q));
    let got = s.camera_from_tool(2.0, Some(&q)).unwrap();
    assert!((got.translation.vector - truth.translation.vector).norm() < 1e-9);
    let mut bent = q.clone();
    bent[0] += 0.1;
    let other = s.camera_from_tool(2.0, Some(&bent)).unwrap();
    assert!((other.translation.vector - got.translation.vector).norm() > 1.0);
    // Wrong length or non-finite: the home joints.
    assert_eq!(s.camera_from_tool(2.0, Some(&q[..3])), Some(got));
    let mut nan = q.clone();
    nan[2] = f64::NAN;
    assert_eq!(s.camera_from_tool(2.0, Some(&nan)), Some(got));
    assert!(!s.at(5.0).tool_hidden && s.at(6.5).tool_hidden && s.at(8.5).tool_hidden);
    assert!(!s.at(7.5).tool_hidden && !s.at(6.5).world_hidden);
}

#[test]
fn a_rendered_robot_frame_shows_the_tool_rig_where_camera_from_tool_puts_it() {
    use crate::vision::FramePipeline;
    use rand::SeedableRng;
    let cell = VirtualCell::new(RobotModel::preset("ur3").unwrap(), 1, 1280, 720);
    let scenario = parse(ROBOT_CELL).unwrap();
    assert_eq!(
        scenario.at(0.0).camera_from_world,
        cell.cameras[0].camera_from_world
    );
    let rigs = [cell.world_rig.clone(), cell.tool_rig.clone()];
    let camera = cell.cameras[0].model;
    let renderer = ScenarioRenderer::new(scenario, camera, &rigs[0], &rigs).unwrap();
    let mut pipeline = FramePipeline::new(camera, &rigs).unwrap();
    let mut rng = rand::rngs::StdRng::seed_from_u64(7);
    let path = cell.path(2, 0.35, &mut rng).unwrap();
    let mut qs: Vec<Option<&[f64]>> = path.iter().map(|q| Some(q.as_slice())).collect();
    qs.push(None);
    for (i, q) in qs.into_iter().enumerate() {
        let image = renderer.render_at(i as u64, q).unwrap();
        let obs = pipeline.process(&image).unwrap();
        let truth = renderer
            .scenario()
            .camera_from_tool(renderer.time_of(i as u64), q)
            .unwrap();
        let seen = obs
            .pose_of(1)
            .expect("the tool rig is seen")
            .camera_from_rig;
        let d_mm = (seen.translation.vector - truth.translation.vector).norm();
        let d_deg = (seen.rotation.inverse() * truth.rotation)
            .angle()
            .to_degrees();
        assert!(
            d_mm < 1.0 && d_deg < 0.3,
            "pose {i}: {d_mm} mm, {d_deg} deg"
        );
        let world = obs
            .pose_of(0)
            .expect("the world rig is seen")
            .camera_from_rig;
        assert!(
            (world.translation.vector - cell.cameras[0].camera_from_world.translation.vector)
                .norm()
                < 1.0
        );
    }
    // Without the tool rig among the rigs: an error naming it.
    let e = ScenarioRenderer::new(parse(ROBOT_CELL).unwrap(), camera, &rigs[0], &rigs[..1])
        .unwrap_err()
        .to_string();
    assert!(e.contains("'tool'"), "{e}");
    // Joints that carry the tool rig behind the camera or far out of view: nothing drawn,
    // no panic.
    for (base, behind) in [
        ("[1100.0, -1100.0, 2000.0]", true),
        ("[600.0, -500.0, 1000.0]", false),
    ] {
        let text = format!("{ROBOT_CELL}base_translation_mm = {base}\n");
        let r = ScenarioRenderer::new(parse(&text).unwrap(), camera, &rigs[0], &rigs).unwrap();
        for q in [
            [0.0, -1.6, 0.0, -1.6, 0.0, 0.0],
            [3.0, -3.0, 3.0, 3.0, 3.0, 3.0],
        ] {
            let z = r
                .scenario()
                .camera_from_tool(0.0, Some(&q))
                .unwrap()
                .translation
                .z;
            assert!(!behind || z < 0.0, "{base}: z = {z} mm");
            let image = r.render_at(0, Some(&q)).unwrap();
            let obs = pipeline.process(&image).unwrap();
            assert!(obs.pose_of(0).is_some());
            assert!(!behind || obs.pose_of(1).is_none());
        }
    }
}
