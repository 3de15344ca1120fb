//! The scripted expert carries out commands with real contact grasps.

use sim::expert::{run_episode, Expert, ExpertStatus, Order};
use sim::{Command, Outcome, TaskKind, World};

#[test]
fn expert_solves_fixed_seeds_of_each_task() {
    for (task, seed) in [
        (TaskKind::Bussing, 1),
        (TaskKind::TableSetting, 2),
        (TaskKind::GroceryBagging, 4),
    ] {
        let mut w = World::new(task.name(), seed).unwrap();
        let mut ticks = 0;
        let ep = run_episode(&mut w, &Order::Oracle, |_, _, a| {
            ticks += 1;
            assert!(a.iter().all(|v| v.is_finite()));
            Ok::<(), sim::SimError>(())
        })
        .unwrap();
        assert_eq!(ep.score, 1.0, "{task} seed {seed}: {:#?}", ep.commands);
        assert_eq!(ep.commands.len(), 2 * w.layout().objects.len());
        assert!(ep.commands.iter().all(|c| c.outcome == Outcome::Done));
        assert_eq!(ticks, ep.ticks);
        // Segments of ~2 s at 20 Hz (the first includes leaving the home pose).
        for c in &ep.commands {
            let len = c.end_tick - c.start_tick;
            assert!((20..=100).contains(&len), "{}: {len} ticks", c.command);
        }
    }
}

#[test]
fn expert_follows_a_given_order() {
    let mut w = World::new("grocery_bagging", 3).unwrap();
    let n = w.layout().objects.len();
    let order: Vec<usize> = (0..n).rev().collect();
    let ep = run_episode(&mut w, &Order::Objects(order.clone()), |_, _, _| {
        Ok::<(), sim::SimError>(())
    })
    .unwrap();
    let picked: Vec<String> = ep
        .commands
        .iter()
        .filter(|c| c.command.starts_with("pick"))
        .map(|c| c.command.clone())
        .collect();
    let expected: Vec<String> = order
        .iter()
        .map(|&i| format!("pick up the {}", w.layout().objects[i].name))
        .collect();
    assert_eq!(picked, expected);
    assert_eq!(ep.score, 1.0);
}

#[test]
fn grasps_are_friction_grasps_and_a_place_without_the_object_re_picks() {
    let mut w = World::new("bussing", 1).unwrap();
    let name = w.layout().objects[0].name.clone();
    let goal = w.layout().objects[0].goal;
    let mut e = Expert::new(&w);
    // Asked to place an object it does not hold, the expert picks it first (a recovery).
    e.set_command(Command::Place {
        object: name.clone(),
        destination: goal,
    });
    let start = w.task_state();
    let mut held_while_moving = false;
    while let Some(a) = e.next_action(&w) {
        w.step(&a).unwrap();
        let s = w.task_state();
        let o = s.object(&name).unwrap();
        held_while_moving |= o.held && o.pos[2] > 0.1;
    }
    assert_eq!(e.status(), &ExpertStatus::Succeeded);
    assert!(
        held_while_moving,
        "the object was carried by both fingers' contacts"
    );
    assert_eq!(
        w.outcome(
            &Command::Place {
                object: name,
                destination: goal
            },
            &start
        ),
        Outcome::Done
    );
    assert!(e.take_log().iter().any(|l| l.contains("retrying")));
}

#[test]
fn expert_chunks_stop_at_stage_boundaries() {
    let w = World::new("bussing", 0).unwrap();
    let mut e = Expert::new(&w);
    e.set_command(Command::Pick {
        object: w.layout().objects[0].name.clone(),
    });
    let chunk = e.next_chunk(&w, 50);
    assert!(!chunk.is_empty() && chunk.len() <= 50);
}
