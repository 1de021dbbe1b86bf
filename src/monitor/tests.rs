//! The monitor's behaviour on scripted scenes: a static cell with pose noise, moves of one
//! component, of every component, of the world rig and of the camera, and rigs hidden for a
//! while. Time is a number here: an hour of frames runs in milliseconds.

use super::*;
use nalgebra::{Translation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const FPS: f64 = 10.0;

fn pose(x: f64, y: f64, z: f64, rz_deg: f64) -> Pose {
    Pose::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), rz_deg.to_radians()),
    )
}

/// A cell: the camera 1.2 m in front of the world rig, three components around it.
struct Scene {
    camera_from_world: Pose,
    world_from_component: Vec<Pose>,
    hidden: Vec<bool>,
    world_hidden: bool,
    noise_mm: f64,
    noise_deg: f64,
    rng: ChaCha8Rng,
}

impl Scene {
    fn new(noise_mm: f64, noise_deg: f64) -> Scene {
        Scene {
            camera_from_world: Pose::from_parts(
                Translation3::new(30.0, -20.0, 1200.0),
                UnitQuaternion::from_euler_angles(3.0, 0.1, 0.2),
            ),
            world_from_component: vec![
                pose(300.0, 0.0, 0.0, 10.0),
                pose(-250.0, 200.0, 20.0, -30.0),
                pose(0.0, -300.0, 5.0, 90.0),
            ],
            hidden: vec![false; 3],
            world_hidden: false,
            noise_mm,
            noise_deg,
            rng: ChaCha8Rng::seed_from_u64(7),
        }
    }

    fn jitter(&mut self, p: Pose) -> Pose {
        let t = Vector3::from_fn(|_, _| self.rng.gen_range(-1.0..1.0)) * self.noise_mm;
        let r =
            Vector3::from_fn(|_, _| self.rng.gen_range(-1.0..1.0)) * self.noise_deg.to_radians();
        Pose::from_parts(
            Translation3::from(p.translation.vector + t),
            UnitQuaternion::from_scaled_axis(r) * p.rotation,
        )
    }

    fn view(&mut self) -> (Option<Pose>, Vec<Option<Pose>>) {
        let world = (!self.world_hidden).then(|| self.camera_from_world);
        let world = world.map(|p| self.jitter(p));
        let comps = (0..self.world_from_component.len())
            .map(|i| {
                if self.hidden[i] {
                    None
                } else {
                    let p = self.camera_from_world * self.world_from_component[i];
                    Some(self.jitter(p))
                }
            })
            .collect();
        (world, comps)
    }
}

fn specs() -> Vec<ComponentSpec> {
    ["fixture-a", "pallet", "fixture-b"]
        .iter()
        .map(|n| ComponentSpec {
            name: n.to_string(),
            threshold_mm: 1.5,
            threshold_deg: 0.5,
        })
        .collect()
}

fn layout_of(scene: &Scene) -> Layout {
    Layout {
        world_from_component: scene
            .world_from_component
            .iter()
            .copied()
            .map(Some)
            .collect(),
        camera_from_world: Some(scene.camera_from_world),
    }
}

/// Runs frames from `t0_s` for `seconds`, calling `change` at each frame time first, and
/// returns every event.
fn run(
    monitor: &mut Monitor,
    scene: &mut Scene,
    t0_s: f64,
    seconds: f64,
    change: impl FnMut(f64, &mut Scene),
) -> Vec<MonitorEvent> {
    run_at(monitor, scene, t0_s, seconds, FPS, change)
}

/// [`run`] at `fps` frames per s.
fn run_at(
    monitor: &mut Monitor,
    scene: &mut Scene,
    t0_s: f64,
    seconds: f64,
    fps: f64,
    mut change: impl FnMut(f64, &mut Scene),
) -> Vec<MonitorEvent> {
    let mut all = Vec::new();
    let frames = (seconds * fps).round() as usize;
    for k in 0..frames {
        let t = t0_s + k as f64 / fps;
        change(t, scene);
        let (world, comps) = scene.view();
        let events = monitor.step(
            t,
            &View {
                camera_from_world: world,
                camera_from_component: &comps,
            },
        );
        all.extend(events.iter().copied());
    }
    all
}

fn kinds(events: &[MonitorEvent]) -> Vec<(EventKind, Option<usize>)> {
    events.iter().map(|e| (e.kind, e.component)).collect()
}

#[test]
fn a_static_cell_gives_no_event_and_reports_its_noise() {
    let mut scene = Scene::new(0.15, 0.03);
    let mut m = Monitor::new(MonitorOptions::default(), specs(), Some(&layout_of(&scene))).unwrap();
    let events = run(&mut m, &mut scene, 0.0, 600.0, |_, _| {});
    assert!(events.is_empty(), "{:?}", kinds(&events));
    let s = m.state(0).unwrap();
    assert_eq!(s.status, Status::Ok);
    // Uniform noise of +-0.15 mm per axis on two poses: a spread of a few tenths of a mm.
    assert!(s.noise_mm > 0.05 && s.noise_mm < 1.0, "{}", s.noise_mm);
    assert!(s.noise_deg > 0.001 && s.noise_deg < 0.2, "{}", s.noise_deg);
}

#[test]
fn a_component_moved_by_3_mm_gives_one_moved_event_within_a_second() {
    let mut scene = Scene::new(0.05, 0.01);
    let mut m = Monitor::new(MonitorOptions::default(), specs(), Some(&layout_of(&scene))).unwrap();
    let events = run(&mut m, &mut scene, 0.0, 20.0, |t, s| {
        if (t - 5.0).abs() < 1e-9 {
            s.world_from_component[1] =
                Pose::from_parts(Translation3::new(3.0, 0.0, 0.0), UnitQuaternion::identity())
                    * s.world_from_component[1];
        }
    });
    assert_eq!(kinds(&events), vec![(EventKind::Moved, Some(1))]);
    let e = events[0];
    assert!(
        e.at_s - 5.0 <= 1.0,
        "told {} s after the move",
        e.at_s - 5.0
    );
    assert!((e.distance_mm - 3.0).abs() < 0.2, "{}", e.distance_mm);
    assert!((e.offset_mm[0] - 3.0).abs() < 0.2);
    assert_eq!(m.state(1).unwrap().status, Status::Moved);
    assert_eq!(m.state(0).unwrap().status, Status::Ok);

    // Put back: one `returned`.
    let events = run(&mut m, &mut scene, 20.0, 5.0, |t, s| {
        if (t - 20.0).abs() < 1e-9 {
            s.world_from_component[1] = Pose::from_parts(
                Translation3::new(-3.0, 0.0, 0.0),
                UnitQuaternion::identity(),
            ) * s.world_from_component[1];
        }
    });
    assert_eq!(kinds(&events), vec![(EventKind::Returned, Some(1))]);
    assert_eq!(m.state(1).unwrap().status, Status::Ok);
}

#[test]
fn a_move_below_the_threshold_gives_nothing() {
    let mut scene = Scene::new(0.05, 0.01);
    let mut m = Monitor::new(MonitorOptions::default(), specs(), Some(&layout_of(&scene))).unwrap();
    let events = run(&mut m, &mut scene, 0.0, 30.0, |t, s| {
        if (t - 5.0).abs() < 1e-9 {
            s.world_from_component[0] =
                Pose::from_parts(Translation3::new(0.0, 0.5, 0.0), UnitQuaternion::identity())
                    * s.world_from_component[0];
        }
    });
    assert!(events.is_empty(), "{:?}", kinds(&events));
    assert!((m.state(0).unwrap().distance_mm - 0.5).abs() < 0.1);
}

#[test]
fn the_world_rig_moved_is_one_reference_moved_and_no_component_alarm() {
    let mut scene = Scene::new(0.05, 0.01);
    let mut m = Monitor::new(MonitorOptions::default(), specs(), Some(&layout_of(&scene))).unwrap();
    // The world rig is pushed 10 mm along its x and turned 1 deg: camera_from_world changes,
    // camera_from_component does not.
    let push = pose(10.0, 0.0, 0.0, 1.0);
    let events = run(&mut m, &mut scene, 0.0, 20.0, |t, s| {
        if (t - 5.0).abs() < 1e-9 {
            let camera_from_component: Vec<Pose> = s
                .world_from_component
                .iter()
                .map(|w| s.camera_from_world * w)
                .collect();
            s.camera_from_world = s.camera_from_world * push;
            s.world_from_component = camera_from_component
                .iter()
                .map(|c| s.camera_from_world.inverse() * c)
                .collect();
        }
    });
    assert_eq!(kinds(&events), vec![(EventKind::ReferenceMoved, None)]);
    assert!(
        (events[0].distance_mm - 10.0).abs() < 0.5,
        "{}",
        events[0].distance_mm
    );
    assert!((events[0].angle_deg - 1.0).abs() < 0.05);
    for i in 0..3 {
        assert_eq!(m.state(i).unwrap().status, Status::Ok);
    }
    // Afterwards a single component's move is still told, measured in the new frame.
    let events = run(&mut m, &mut scene, 20.0, 10.0, |t, s| {
        if (t - 22.0).abs() < 1e-9 {
            s.world_from_component[2] = pose(0.0, 0.0, 4.0, 0.0) * s.world_from_component[2];
        }
    });
    assert_eq!(kinds(&events), vec![(EventKind::Moved, Some(2))]);
}

#[test]
fn a_bumped_camera_is_one_camera_moved_and_no_component_alarm() {
    let mut scene = Scene::new(0.05, 0.01);
    let mut m = Monitor::new(MonitorOptions::default(), specs(), Some(&layout_of(&scene))).unwrap();
    let events = run(&mut m, &mut scene, 0.0, 20.0, |t, s| {
        if (t - 5.0).abs() < 1e-9 {
            // The camera moves 20 mm sideways and tilts 2 deg; the cell stays.
            s.camera_from_world = pose(20.0, 0.0, 0.0, 2.0) * s.camera_from_world;
        }
    });
    assert_eq!(kinds(&events), vec![(EventKind::CameraMoved, None)]);
    assert!(
        (events[0].distance_mm - 20.0).abs() < 0.5,
        "{}",
        events[0].distance_mm
    );
    assert!(
        (events[0].angle_deg - 2.0).abs() < 0.05,
        "{}",
        events[0].angle_deg
    );
    for i in 0..3 {
        assert_eq!(m.state(i).unwrap().status, Status::Ok);
    }
}

#[test]
fn every_component_moved_together_is_one_reference_moved() {
    let mut scene = Scene::new(0.05, 0.01);
    let mut m = Monitor::new(MonitorOptions::default(), specs(), Some(&layout_of(&scene))).unwrap();
    let shift = pose(0.0, 5.0, 0.0, 0.0);
    let events = run(&mut m, &mut scene, 0.0, 20.0, |t, s| {
        if (t - 5.0).abs() < 1e-9 {
            for w in &mut s.world_from_component {
                *w = shift * *w;
            }
        }
    });
    assert_eq!(kinds(&events), vec![(EventKind::ReferenceMoved, None)]);
    assert!((events[0].distance_mm - 5.0).abs() < 0.3);
}

#[test]
fn a_passing_arm_is_no_alarm_and_a_lasting_absence_is_missing_then_found() {
    let mut scene = Scene::new(0.05, 0.01);
    let mut m = Monitor::new(MonitorOptions::default(), specs(), Some(&layout_of(&scene))).unwrap();
    // Hidden for 10 s, and the world rig too for 3 of them.
    let events = run(&mut m, &mut scene, 0.0, 30.0, |t, s| {
        s.hidden[0] = (5.0..15.0).contains(&t);
        s.world_hidden = (6.0..9.0).contains(&t);
    });
    assert!(events.is_empty(), "{:?}", kinds(&events));
    // Hidden for 40 s: one `missing` after missing_after_s, one `found` when back.
    let events = run(&mut m, &mut scene, 30.0, 60.0, |t, s| {
        s.hidden[0] = (35.0..75.0).contains(&t);
    });
    assert_eq!(
        kinds(&events),
        vec![(EventKind::Missing, Some(0)), (EventKind::Found, Some(0))]
    );
    assert!((events[0].at_s - 65.0).abs() < 0.2, "{}", events[0].at_s);
    assert!((events[1].at_s - 75.0).abs() < 0.2, "{}", events[1].at_s);
    assert_eq!(m.state(0).unwrap().status, Status::Ok);
}

#[test]
fn without_a_stored_layout_the_first_steady_views_establish_it() {
    let mut scene = Scene::new(0.05, 0.01);
    scene.hidden[2] = true;
    let mut m = Monitor::new(MonitorOptions::default(), specs(), None).unwrap();
    let events = run(&mut m, &mut scene, 0.0, 5.0, |_, _| {});
    assert_eq!(
        kinds(&events),
        vec![
            (EventKind::ReferenceEstablished, Some(0)),
            (EventKind::ReferenceEstablished, Some(1))
        ]
    );
    let layout = m.layout();
    assert!(layout.camera_from_world.is_some());
    assert!(layout.world_from_component[2].is_none());
    let r = layout.world_from_component[0].unwrap();
    assert!((r.translation.vector - scene.world_from_component[0].translation.vector).norm() < 0.1);
}

#[test]
fn rebaseline_accepts_the_current_layout() {
    let mut scene = Scene::new(0.05, 0.01);
    let mut m = Monitor::new(MonitorOptions::default(), specs(), Some(&layout_of(&scene))).unwrap();
    run(&mut m, &mut scene, 0.0, 10.0, |t, s| {
        if (t - 2.0).abs() < 1e-9 {
            s.world_from_component[0] = pose(8.0, 0.0, 0.0, 0.0) * s.world_from_component[0];
        }
    });
    assert_eq!(m.state(0).unwrap().status, Status::Moved);
    let r = m.rebaseline(Some(0)).unwrap();
    assert_eq!(r.events.len(), 1);
    assert_eq!(m.state(0).unwrap().status, Status::Ok);
    let events = run(&mut m, &mut scene, 10.0, 10.0, |_, _| {});
    assert!(events.is_empty(), "{:?}", kinds(&events));
    assert!(m.rebaseline(Some(7)).is_err());
}

#[test]
fn bad_options_and_thresholds_are_errors_naming_the_field() {
    let o = MonitorOptions {
        persist_s: f64::NAN,
        ..MonitorOptions::default()
    };
    assert!(Monitor::new(o, specs(), None)
        .unwrap_err()
        .to_string()
        .contains("persist_s"));
    let mut s = specs();
    s[1].threshold_mm = 0.0;
    let e = Monitor::new(MonitorOptions::default(), s, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("pallet") && e.contains("threshold_mm"), "{e}");
}

#[test]
fn no_event_over_a_million_steps_at_three_times_the_rendered_noise() {
    // The demo cell's rendered static frames (1280x720, 50 mm markers 1.3 m away) show a
    // robust spread of 0.46-0.54 mm and 0.056-0.079 deg per view of world_from_component (two
    // poses' noise): about 0.2 mm and 0.025 deg per axis of one pose, uniform +-0.35 mm and
    // +-0.043 deg. Three times that (+-0.8 mm and +-0.13 deg per pose, which with the world
    // rig's rotation acting on the components' distance gives 0.85 mm per axis of a view), for
    // a million frames (28 hours at 10 fps).
    let mut scene = Scene::new(0.8, 0.13);
    let mut m = Monitor::new(MonitorOptions::default(), specs(), Some(&layout_of(&scene))).unwrap();
    let events = run(&mut m, &mut scene, 0.0, 100_000.0, |_, _| {});
    assert!(
        events.is_empty(),
        "{} events: {:?}",
        events.len(),
        &kinds(&events)[..events.len().min(10)]
    );
}

#[test]
fn a_box_at_a_quarter_of_the_frame_rate_is_no_noisier_and_still_tells_a_move() {
    // The noise of the million-step test, but 2.5 frames per s (a slow core, or a box under
    // load, processing a quarter of a 10 fps camera's frames) for three hours. With a filter
    // of one second's views (min_views = 1, as before it existed) that is two or three
    // views, and the noise crosses the 1.5 mm threshold now and then: false alarms.
    let hours = 3.0 * 3600.0;
    let one_second = MonitorOptions {
        min_views: 1,
        ..MonitorOptions::default()
    };
    let mut scene = Scene::new(0.8, 0.13);
    let mut m = Monitor::new(one_second, specs(), Some(&layout_of(&scene))).unwrap();
    let false_alarms = run_at(&mut m, &mut scene, 0.0, hours, 2.5, |_, _| {});
    assert!(
        false_alarms.iter().any(|e| e.kind == EventKind::Moved),
        "the case is no test: {:?}",
        kinds(&false_alarms)
    );
    // The default filter reaches back for 8 views: quiet.
    let mut scene = Scene::new(0.8, 0.13);
    let mut m = Monitor::new(MonitorOptions::default(), specs(), Some(&layout_of(&scene))).unwrap();
    let events = run_at(&mut m, &mut scene, 0.0, hours, 2.5, |_, _| {});
    assert!(
        events.is_empty(),
        "{} events: {:?} (with one second's views: {})",
        events.len(),
        &kinds(&events)[..events.len().min(10)],
        false_alarms.len()
    );
    // A 3 mm move is told, later than at 10 fps (the median follows once half the 8 views
    // are new) but within 3 s.
    let start = hours;
    let events = run_at(&mut m, &mut scene, start, 20.0, 2.5, |t, s| {
        if (t - (start + 2.0)).abs() < 1e-9 {
            s.world_from_component[1] =
                Pose::from_parts(Translation3::new(3.0, 0.0, 0.0), UnitQuaternion::identity())
                    * s.world_from_component[1];
        }
    });
    assert_eq!(kinds(&events), vec![(EventKind::Moved, Some(1))]);
    let after_s = events[0].at_s - (start + 2.0);
    assert!(after_s <= 3.0, "told {after_s} s after the move");
    println!(
        "2.5 fps, 3 h: {} false alarms with one second's views, none with 8; a 3 mm move told after {after_s:.1} s",
        false_alarms.iter().filter(|e| e.kind == EventKind::Moved).count()
    );
}

#[test]
fn a_threshold_at_the_smallest_detectable_move_tells_a_move_just_above_it_and_no_noise() {
    // Unknown for the first seconds.
    let mut scene = Scene::new(0.8, 0.13);
    let mut m = Monitor::new(MonitorOptions::default(), specs(), Some(&layout_of(&scene))).unwrap();
    run(
        &mut m,
        &mut scene,
        0.0,
        OFFSET_KNOWN_AFTER_S - 1.0,
        |_, _| {},
    );
    assert_eq!(m.state(1).unwrap().min_detectable_mm, None);
    // The noise of the million-step test; its smallest detectable move, measured as the box
    // measures it (the component's state after a minute of static views).
    let mut scene = Scene::new(0.8, 0.13);
    let mut m = Monitor::new(MonitorOptions::default(), specs(), Some(&layout_of(&scene))).unwrap();
    run(&mut m, &mut scene, 0.0, 60.0, |_, _| {});
    let s = m.state(1).unwrap();
    let (mm, deg) = (s.min_detectable_mm.unwrap(), s.min_detectable_deg.unwrap());
    // A second's views at 10 fps (both ends of the span included); with the reference at the
    // truth, the offset's rms is about the filtered spread, one view's over sqrt(views).
    assert!((10..=11).contains(&s.views), "{}", s.views);
    let modelled = MIN_DETECTABLE_RMS * s.noise_mm / (s.views as f64).sqrt();
    assert!(
        mm > 0.5 * modelled && mm < 2.0 * modelled,
        "{mm} against {modelled}"
    );
    // Every component's thresholds at its own figure (the world rig's rotation noise acts on
    // each component's distance from it).
    let figures: Vec<(f64, f64)> = (0..3)
        .map(|i| {
            let s = m.state(i).unwrap();
            (s.min_detectable_mm.unwrap(), s.min_detectable_deg.unwrap())
        })
        .collect();
    let at_the_figure = || {
        let mut specs = specs();
        for (s, (mm, deg)) in specs.iter_mut().zip(&figures) {
            (s.threshold_mm, s.threshold_deg) = (*mm, *deg);
        }
        specs
    };
    // An hour of static frames (36 000, three components): no event.
    let mut m = Monitor::new(
        MonitorOptions::default(),
        at_the_figure(),
        Some(&layout_of(&scene)),
    )
    .unwrap();
    let events = run(&mut m, &mut scene, 0.0, 3600.0, |_, _| {});
    assert!(
        events.is_empty(),
        "{} mm, {} deg: {:?}",
        mm,
        deg,
        kinds(&events)
    );
    // A move of 1.3 times the figure is told; one of half the figure is not.
    for (factor, told) in [(1.3, true), (0.5, false)] {
        let mut scene = Scene::new(0.8, 0.13);
        let mut m = Monitor::new(
            MonitorOptions::default(),
            at_the_figure(),
            Some(&layout_of(&scene)),
        )
        .unwrap();
        let events = run(&mut m, &mut scene, 0.0, 60.0, |t, s| {
            if (t - 10.0).abs() < 1e-9 {
                s.world_from_component[1] = Pose::from_parts(
                    Translation3::new(factor * mm, 0.0, 0.0),
                    UnitQuaternion::identity(),
                ) * s.world_from_component[1];
            }
        });
        let expected = if told {
            vec![(EventKind::Moved, Some(1))]
        } else {
            vec![]
        };
        assert_eq!(kinds(&events), expected, "a move of {factor} x {mm:.3} mm");
    }
    println!(
        "smallest detectable moves (mm, deg): {figures:.3?}; the pallet's ({mm:.3} mm) from \
         one view's {:.3} mm and {} views",
        s.noise_mm, s.views
    );
}
