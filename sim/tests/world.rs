//! The world's contract: determinism per seed, scoring, command predicates, rendering, bad input.

use sim::task::ObjectState;
use sim::{Command, Destination, Layout, Outcome, ReceptacleKind, SimError, TaskKind, World};

fn world(task: TaskKind, seed: u64) -> World {
    World::new(task.name(), seed).expect("world builds")
}

/// Drops `name` into the middle of a destination and lets it settle.
fn put(world: &mut World, name: &str, dest: Destination) {
    put_at(world, name, dest, [0.0, 0.0]);
}

/// Drops `name` at an offset from a destination's centre and lets it settle.
fn put_at(world: &mut World, name: &str, dest: Destination, offset: [f64; 2]) {
    let [x, y] = world
        .layout()
        .destination_center(dest)
        .expect("destination exists");
    // Above the bins' walls and anything already inside, so that nothing interpenetrates.
    let z = match dest {
        Destination::Receptacle(_) => 0.24,
        Destination::Spot(_) => 0.03 + world.layout().object(name).expect("object").pos[2],
    };
    world
        .set_object_pose(name, [x + offset[0], y + offset[1], z])
        .expect("teleport");
    let hold = world.state();
    for _ in 0..16 {
        world.step(&hold).expect("step");
    }
}

#[test]
fn every_task_resets_deterministically_per_seed() {
    for task in TaskKind::ALL {
        for seed in [0, 1, 7] {
            let mut a = world(task, seed);
            let mut b = world(task, seed);
            assert_eq!(a.layout(), b.layout(), "{task} seed {seed}: layouts differ");
            assert_eq!(
                a.task_state(),
                b.task_state(),
                "{task} seed {seed}: states differ"
            );
            let hold = a.state();
            for _ in 0..5 {
                a.step(&hold).unwrap();
                b.step(&hold).unwrap();
            }
            assert_eq!(
                a.task_state(),
                b.task_state(),
                "{task} seed {seed}: rollouts differ"
            );
            assert_eq!(a.state(), b.state());
        }
        let names = |s: u64| -> Vec<_> {
            Layout::generate(task, s)
                .objects
                .iter()
                .map(|o| (o.name.clone(), (o.pos[0] * 1e4) as i64))
                .collect()
        };
        assert_ne!(
            names(0),
            names(1),
            "{task}: seeds 0 and 1 gave the same layout"
        );
    }
}

#[test]
fn layouts_are_valid_over_many_seeds() {
    for task in TaskKind::ALL {
        for seed in 0..200 {
            let l = Layout::generate(task, seed);
            let range = match task {
                TaskKind::TableSetting => 2..=4,
                _ => 3..=5,
            };
            assert!(range.contains(&l.objects.len()), "{task} seed {seed}");
            let mut names: Vec<_> = l.objects.iter().map(|o| o.name.as_str()).collect();
            names.sort();
            names.dedup();
            assert_eq!(
                names.len(),
                l.objects.len(),
                "{task} seed {seed}: duplicate names"
            );
            for (i, a) in l.objects.iter().enumerate() {
                for b in &l.objects[i + 1..] {
                    let [ax, ay] = a.shape().footprint_half(a.yaw);
                    let [bx, by] = b.shape().footprint_half(b.yaw);
                    let apart = (a.pos[0] - b.pos[0]).abs() > ax + bx
                        || (a.pos[1] - b.pos[1]).abs() > ay + by;
                    assert!(apart, "{task} seed {seed}: {} overlaps {}", a.name, b.name);
                }
            }
        }
    }
}

#[test]
fn objects_rest_on_the_table_after_reset() {
    for task in TaskKind::ALL {
        let w = world(task, 2);
        for (spec, o) in w.layout().objects.iter().zip(&w.task_state().objects) {
            let dz = (o.pos[2] - spec.pos[2]).abs();
            let dxy = ((o.pos[0] - spec.pos[0]).powi(2) + (o.pos[1] - spec.pos[1]).powi(2)).sqrt();
            assert!(
                dz < 0.01 && dxy < 0.01,
                "{task}: {} moved {dxy:.3} / {dz:.3} while settling",
                o.name
            );
            assert!(!o.held);
        }
    }
}

#[test]
fn scoring_hand_placed_configurations() {
    for task in TaskKind::ALL {
        for seed in [0, 5] {
            let mut w = world(task, seed);
            assert_eq!(w.score(), 0.0, "{task} seed {seed}: nothing placed yet");
            assert!(w.oracle_next().is_some());
            let objects = w.layout().objects.clone();
            // Spread over the bin floor so that drops do not stack.
            let spread = [
                [-0.04, -0.035],
                [0.04, 0.035],
                [-0.04, 0.035],
                [0.04, -0.035],
                [0.0, 0.0],
            ];
            for (i, o) in objects.iter().enumerate() {
                let offset = match o.goal {
                    Destination::Receptacle(_) => spread[i],
                    Destination::Spot(_) => [0.0, 0.0],
                };
                put_at(&mut w, &o.name, o.goal, offset);
                let expect = (i + 1) as f64 / objects.len() as f64;
                assert!(
                    (w.score() - expect).abs() < 1e-9,
                    "{task} seed {seed}: score {} after placing {} of {}",
                    w.score(),
                    i + 1,
                    objects.len()
                );
            }
            assert_eq!(w.score(), 1.0);
            assert_eq!(w.oracle_next(), None, "{task}: oracle should be done");
        }
    }
}

#[test]
fn bussing_wrong_bin_scores_zero() {
    let mut w = world(TaskKind::Bussing, 4);
    let objects = w.layout().objects.clone();
    for o in &objects {
        let wrong = match o.goal {
            Destination::Receptacle(ReceptacleKind::DishBin) => ReceptacleKind::TrashBin,
            _ => ReceptacleKind::DishBin,
        };
        put(&mut w, &o.name, Destination::Receptacle(wrong));
    }
    assert_eq!(w.score(), 0.0);
}

fn state_with(base: &sim::TaskState, name: &str, f: impl Fn(&mut ObjectState)) -> sim::TaskState {
    let mut s = base.clone();
    f(s.objects
        .iter_mut()
        .find(|o| o.name == name)
        .expect("object"));
    s
}

#[test]
fn pick_predicate_detects_the_wrong_object() {
    let w = world(TaskKind::GroceryBagging, 1);
    let start = w.task_state();
    let a = start.objects[0].name.clone();
    let b = start.objects[1].name.clone();
    let lift = |o: &mut ObjectState| {
        o.pos[2] += 0.1;
        o.held = true;
    };
    let pick_a = Command::Pick { object: a.clone() };
    assert_eq!(
        w.layout().outcome(&pick_a, &start, &start),
        Outcome::NotDone
    );
    let a_up = state_with(&start, &a, lift);
    assert_eq!(w.layout().outcome(&pick_a, &start, &a_up), Outcome::Done);
    let b_up = state_with(&start, &b, lift);
    assert_eq!(
        w.layout().outcome(&pick_a, &start, &b_up),
        Outcome::WrongObject { moved: b.clone() }
    );
    // Touching without lifting is not a pick.
    let a_touched = state_with(&start, &a, |o| o.held = true);
    assert_eq!(
        w.layout().outcome(&pick_a, &start, &a_touched),
        Outcome::NotDone
    );
}

#[test]
fn place_predicate_detects_wrong_object_and_destination() {
    let mut w = world(TaskKind::Bussing, 6);
    let start = w.task_state();
    let objects = w.layout().objects.clone();
    let dish = objects
        .iter()
        .find(|o| o.goal == Destination::Receptacle(ReceptacleKind::DishBin))
        .expect("bussing has a dish")
        .name
        .clone();
    let other = objects
        .iter()
        .find(|o| o.name != dish)
        .unwrap()
        .name
        .clone();
    let to_dish_bin = Command::Place {
        object: dish.clone(),
        destination: Destination::Receptacle(ReceptacleKind::DishBin),
    };
    put(
        &mut w,
        &other,
        Destination::Receptacle(ReceptacleKind::DishBin),
    );
    assert_eq!(
        w.outcome(&to_dish_bin, &start),
        Outcome::WrongObject {
            moved: other.clone()
        }
    );
    let mut w = world(TaskKind::Bussing, 6);
    put(
        &mut w,
        &dish,
        Destination::Receptacle(ReceptacleKind::TrashBin),
    );
    assert_eq!(
        w.outcome(&to_dish_bin, &start),
        Outcome::WrongDestination {
            at: "in the trash bin".into()
        }
    );
    put(
        &mut w,
        &dish,
        Destination::Receptacle(ReceptacleKind::DishBin),
    );
    assert_eq!(w.outcome(&to_dish_bin, &start), Outcome::Done);
}

#[test]
fn table_setting_spots_and_tolerance() {
    let mut w = world(TaskKind::TableSetting, 3);
    let item = w.layout().objects[0].clone();
    let [x, y] = w.layout().destination_center(item.goal).unwrap();
    w.set_object_pose(&item.name, [x + 0.08, y, item.pos[2] - 0.008 + 0.002])
        .unwrap();
    assert_eq!(w.score(), 0.0, "8 cm off the spot is outside the tolerance");
    put(&mut w, &item.name, item.goal);
    assert!(w.score() > 0.0);
}

#[test]
fn oracle_follows_the_plan_and_puts_a_held_object_away() {
    let w = world(TaskKind::Bussing, 9);
    let plan = w.layout().oracle_plan();
    assert_eq!(plan.len(), 2 * w.layout().objects.len());
    assert_eq!(w.oracle_next().as_ref(), Some(&plan[0]));
    let state = state_with(&w.task_state(), plan[0].object(), |o| o.held = true);
    assert_eq!(w.layout().oracle_next(&state).as_ref(), Some(&plan[1]));
}

#[test]
fn the_grammar_holds_every_command_any_layout_understands_once() {
    let grammar: Vec<String> = Command::grammar().iter().map(|c| c.to_string()).collect();
    let unique: std::collections::BTreeSet<&String> = grammar.iter().collect();
    assert_eq!(unique.len(), grammar.len());
    // 11 kinds x 10 colours, a pick and 7 places each.
    assert_eq!(grammar.len(), 11 * 10 * 8);
    for task in TaskKind::ALL {
        for seed in 0..40 {
            for c in Layout::generate(task, seed).vocabulary() {
                assert!(unique.contains(&c.to_string()), "{task} seed {seed}: {c}");
            }
        }
    }
}

#[test]
fn commands_parse_and_print() {
    let l = Layout::generate(TaskKind::TableSetting, 0);
    for c in l.vocabulary() {
        assert_eq!(l.parse_command(&c.to_string()).unwrap(), c);
    }
    let first = l.vocabulary()[0].to_string();
    let shouted = format!("  {}. ", first.to_uppercase());
    assert_eq!(l.parse_command(&shouted).unwrap().to_string(), first);
    let err = l.parse_command("dance a jig").unwrap_err();
    assert!(matches!(err, SimError::UnknownCommand { .. }));
    assert!(err.to_string().contains("dance a jig"), "{err}");
}

#[test]
fn cameras_render_distinct_non_blank_images() {
    let mut w = world(TaskKind::Bussing, 3);
    for size in [224, 96] {
        let obs = w.observe(size, size).unwrap();
        assert_eq!(obs.images.len(), 2);
        let base = obs.image("base_0_rgb").unwrap();
        let wrist = obs.image("wrist_0_rgb").unwrap();
        for img in [base, wrist] {
            assert_eq!(img.data.len(), (size * size * 3) as usize);
            let mean = img.data.iter().map(|&v| v as f64).sum::<f64>() / img.data.len() as f64;
            let var = img
                .data
                .iter()
                .map(|&v| (v as f64 - mean).powi(2))
                .sum::<f64>()
                / img.data.len() as f64;
            assert!(
                var.sqrt() > 10.0,
                "image is nearly uniform (std {:.1})",
                var.sqrt()
            );
        }
        let diff = base
            .data
            .iter()
            .zip(&wrist.data)
            .filter(|(a, b)| a.abs_diff(**b) > 30)
            .count();
        assert!(diff > base.data.len() / 4, "the two cameras look alike");
    }
    // Same scene, same picture; a moved arm changes the wrist view.
    let a = w.render("wrist_0_rgb", 64, 64).unwrap();
    assert_eq!(a, w.render("wrist_0_rgb", 64, 64).unwrap());
    let mut action = w.state();
    action[0] += 0.4;
    for _ in 0..10 {
        w.step(&action).unwrap();
    }
    assert_ne!(a, w.render("wrist_0_rgb", 64, 64).unwrap());
    let png = a.to_png();
    assert_eq!(&png[1..4], b"PNG");
}

#[test]
fn arm_tracks_position_targets() {
    let mut w = world(TaskKind::Bussing, 0);
    let mut target = w.state();
    target[0] += 0.3;
    target[2] += 0.2;
    target[6] = 1.0;
    for _ in 0..40 {
        w.step(&target).unwrap();
    }
    let s = w.state();
    for i in 0..6 {
        assert!(
            (s[i] - target[i]).abs() < 0.02,
            "joint {i}: {} vs target {}",
            s[i],
            target[i]
        );
    }
    assert!(s[6] > 0.95, "gripper closed to {}", s[6]);
}

#[test]
fn bad_inputs_error_cleanly() {
    assert!(matches!(
        World::new("juggling", 0),
        Err(SimError::UnknownTask(_))
    ));
    let e = World::new("juggling", 0).unwrap_err().to_string();
    assert!(e.contains("juggling") && e.contains("bussing"), "{e}");
    assert_eq!(
        "Bag the groceries".parse::<TaskKind>().unwrap(),
        TaskKind::GroceryBagging
    );
    assert_eq!(
        "table-setting".parse::<TaskKind>().unwrap(),
        TaskKind::TableSetting
    );

    let mut w = world(TaskKind::Bussing, 0);
    let before = w.task_state();
    assert!(matches!(
        w.step(&[0.0; 6]),
        Err(SimError::ActionLength {
            got: 6,
            expected: 7
        })
    ));
    let mut nan = w.state();
    nan[3] = f32::NAN;
    assert!(matches!(
        w.step(&nan),
        Err(SimError::ActionNotFinite { index: 3, .. })
    ));
    let mut inf = w.state();
    inf[6] = f32::INFINITY;
    assert!(matches!(
        w.step(&inf),
        Err(SimError::ActionNotFinite { index: 6, .. })
    ));
    assert_eq!(w.tick(), 0, "a refused action must not advance the world");
    assert_eq!(w.task_state(), before);
    assert!(matches!(
        w.observe(225, 100),
        Err(SimError::ImageTooLarge { .. })
    ));
    assert!(matches!(w.observe(0, 10), Err(SimError::ImageEmpty { .. })));
    assert!(matches!(
        w.render("top_cam", 10, 10),
        Err(SimError::UnknownCamera(_))
    ));
    assert!(matches!(
        w.set_object_pose("golden teapot", [0.0; 3]),
        Err(SimError::UnknownObject { .. })
    ));
    // Out-of-range targets are clamped, not refused.
    w.step(&[100.0, 0.0, 0.0, 0.0, 0.0, 0.0, 5.0]).unwrap();
}

#[test]
fn control_tick_is_twenty_hertz_of_two_millisecond_steps() {
    let tick = sim::world::SUBSTEPS as f64 * sim::scene::PHYSICS_DT;
    assert!((tick - 1.0 / sim::CONTROL_HZ).abs() < 1e-12);
    let mut w = World::new("bussing", 0).unwrap();
    let t0 = w.time();
    let hold = w.state();
    w.step(&hold).unwrap();
    assert!((w.time() - t0 - 0.05).abs() < 1e-9);
}

/// The label projection against the renderer: take an object out of the scene and the pixels
/// that change are its own. Their box must match the projected box of its bounding corners
/// (which can only be larger: the corners bound a cylinder, a sphere or a turned box), and the
/// projected centre must fall on a changed pixel, in every camera.
#[test]
fn projected_object_boxes_and_centres_match_the_rendered_pixels() {
    const S: u32 = 224;
    let mut checked = std::collections::BTreeMap::new();
    for (task, seed) in [
        (TaskKind::Bussing, 3),
        (TaskKind::TableSetting, 4),
        (TaskKind::GroceryBagging, 5),
    ] {
        let names: Vec<String> = Layout::generate(task, seed)
            .objects
            .iter()
            .map(|o| o.name.clone())
            .collect();
        for name in &names {
            for camera in sim::scene::ALL_CAMERAS {
                let mut w = world(task, seed);
                let with = w.render(camera, S, S).unwrap();
                let projected = w.object_box(camera, name, S, S).unwrap();
                let cam = w.camera(camera).unwrap();
                let centre = w.task_state().object(name).unwrap().pos;
                let centre = cam.project(centre, S, S);
                w.set_object_pose(name, [3.0, 3.0, -0.7]).unwrap();
                let without = w.render(camera, S, S).unwrap();
                let changed: Vec<(u32, u32)> = (0..S * S)
                    .filter(|&i| {
                        let i = 3 * i as usize;
                        (0..3).any(|c| with.data[i + c].abs_diff(without.data[i + c]) > 8)
                    })
                    .map(|i| (i % S, i / S))
                    .collect();
                let Some(b) = projected else {
                    assert!(
                        changed.len() < 4,
                        "{task:?} {seed} {name} in {camera}: projected out of view, yet {} pixels change",
                        changed.len()
                    );
                    continue;
                };
                if changed.len() < 4 {
                    continue; // hidden behind the arm or another object
                }
                let x_min = changed.iter().map(|p| p.0).min().unwrap() as f64;
                let x_max = changed.iter().map(|p| p.0).max().unwrap() as f64 + 1.0;
                let y_min = changed.iter().map(|p| p.1).min().unwrap() as f64;
                let y_max = changed.iter().map(|p| p.1).max().unwrap() as f64 + 1.0;
                let what = format!(
                    "{task:?} {seed} {name} in {camera}: rendered [{x_min}, {y_min}, {x_max}, {y_max}], projected {b:?}"
                );
                // Rendered pixels inside the projected box, to a pixel of rounding.
                assert!(
                    x_min >= b.x_min - 1.5
                        && y_min >= b.y_min - 1.5
                        && x_max <= b.x_max + 1.5
                        && y_max <= b.y_max + 1.5,
                    "{what}"
                );
                // Where what renders fills most of the projected box (nothing in front of the
                // object: the wrist camera's fingers hide some), the box is tight.
                let area = (x_max - x_min) * (y_max - y_min);
                if area < 0.45 * b.width() * b.height() {
                    continue;
                }
                // The centre is checked in the base cameras, which nothing stands in front of at
                // the home pose (the fingers at the wrist camera's edges can hide it there).
                let [u, v] = centre.expect("a visible object's centre is in front of the camera");
                let near = changed.iter().any(|&(x, y)| {
                    (x as f64 + 0.5 - u).abs() <= 1.5 && (y as f64 + 0.5 - v).abs() <= 1.5
                });
                assert!(
                    near || camera == "wrist_0_rgb",
                    "{what}: centre ({u:.1}, {v:.1}) on no changed pixel"
                );
                *checked.entry(camera).or_insert(0) += 1;
            }
        }
    }
    // At the home pose the arm hides 5 of these 13 objects from the base camera and none from
    // the table camera across from it; the wrist camera sees some whole.
    assert!(checked["base_0_rgb"] >= 8, "{checked:?}");
    assert_eq!(checked["base_1_rgb"], 13, "{checked:?}");
    assert!(checked["wrist_0_rgb"] >= 3, "{checked:?}");
}

/// The table camera was framed to resolve the objects: at 96 px their median width there is at
/// least 1.5 times the first base camera's, and nothing of the working area is out of its view.
#[test]
fn the_table_camera_shows_the_objects_larger_than_the_base_camera() {
    let mut widths: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
    for task in TaskKind::ALL {
        for seed in 0..10 {
            let w = world(task, seed);
            for o in &w.layout().objects {
                for (i, camera) in ["base_0_rgb", "base_1_rgb"].into_iter().enumerate() {
                    let b = w.object_box(camera, &o.name, 96, 96).unwrap();
                    let b =
                        b.unwrap_or_else(|| panic!("{task:?} {seed} {} out of {camera}", o.name));
                    widths[i].push(b.width());
                }
            }
            for r in &w.layout().receptacles {
                let cam = w.camera("base_1_rgb").unwrap();
                let [x, y] = cam.project([r.pos[0], r.pos[1], 0.0], 96, 96).unwrap();
                assert!(
                    (0.0..96.0).contains(&x) && (0.0..96.0).contains(&y),
                    "{r:?}"
                );
            }
        }
    }
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    };
    let (base, table) = (median(&mut widths[0]), median(&mut widths[1]));
    assert!(
        table >= 1.5 * base,
        "median width {table:.1} px against {base:.1}"
    );
}
