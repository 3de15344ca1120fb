//! Whole episodes across sim, planner and orchestrator with the scripted expert as the policy.

use orchestrator::episode::{self, Condition, EndReason, EndedBy, EpisodeConfig, Event};
use orchestrator::policies::{ExpertPolicy, LowLevel, PrivilegedPolicy};
use planner::{Flat, Human, HumanQueue, Oracle};
use sim::Outcome;

#[test]
fn flat_and_oracle_episodes_complete_with_the_expert() {
    let stop = episode::stop_flag();
    let cfg = EpisodeConfig::new("bussing", Condition::Flat, 2);
    let flat = episode::run(
        &cfg,
        &mut LowLevel::expert(),
        &mut Flat.into(),
        &stop,
        |_| {},
    )
    .unwrap();
    assert_eq!(flat.score, 1.0, "{:#?}", flat.commands);
    assert_eq!(flat.end, EndReason::Completed);
    assert!(flat
        .commands
        .iter()
        .all(|c| c.text == "bus the table" && c.outcome.is_none()));
    assert_eq!(flat.language_following, None);

    let cfg = EpisodeConfig::new("table_setting", Condition::Hl, 2);
    let mut events = Vec::new();
    let hl = episode::run(
        &cfg,
        &mut LowLevel::expert(),
        &mut Oracle::as_planner_standin().into(),
        &stop,
        |e| events.push(e.clone()),
    )
    .unwrap();
    assert_eq!(hl.score, 1.0, "{:#?}", hl.commands);
    assert_eq!(hl.language_following, Some(1.0));
    assert!(hl.commands.iter().all(|c| c.source.contains("not a VLM")));
    assert!(hl.commands.iter().all(|c| c.outcome == Some(Outcome::Done)));
    // Events come in order: started first, finished last, commands before their end.
    assert!(matches!(events.first(), Some(Event::Started { .. })));
    assert!(matches!(events.last(), Some(Event::Finished { score, .. }) if *score == 1.0));
    let ticks: Vec<u64> = events
        .iter()
        .filter_map(|e| match e {
            Event::Command { tick, .. }
            | Event::CommandEnded { tick, .. }
            | Event::Chunk { tick, .. } => Some(*tick),
            _ => None,
        })
        .collect();
    assert!(
        ticks.windows(2).all(|w| w[0] <= w[1]),
        "event ticks go back in time"
    );
}

#[test]
fn human_commands_typed_mid_run_drive_the_episode() {
    let stop = episode::stop_flag();
    let queue = HumanQueue::new();
    let mut source = Human::new(queue.clone()).into();
    let layout = sim::Layout::generate(sim::TaskKind::GroceryBagging, 1);
    let first = &layout.objects[0];
    let plan = [
        format!("pick up the {}", first.name),
        format!("put the {} in the bag", first.name),
    ];
    let mut cfg = EpisodeConfig::new("grocery_bagging", Condition::Human, 1);
    cfg.max_steps = 400;
    let mut typed = 0;
    let report = episode::run(&cfg, &mut LowLevel::expert(), &mut source, &stop, |e| {
        // A person types a command whenever the robot waits for one.
        let due = matches!(e, Event::Started { .. } | Event::Waiting { .. });
        if due && typed < plan.len() {
            queue.push(plan[typed].clone());
            typed += 1;
        }
    })
    .unwrap();
    let issued: Vec<&str> = report.commands.iter().map(|c| c.text.as_str()).collect();
    assert_eq!(issued, plan.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(report
        .commands
        .iter()
        .all(|c| c.source == "human" && c.outcome == Some(Outcome::Done)));
    assert!(
        (report.score - 1.0 / layout.objects.len() as f64).abs() < 1e-9,
        "score {} of {} objects: {:#?}",
        report.score,
        layout.objects.len(),
        report.commands
    );
    assert_eq!(
        report.end,
        EndReason::StepLimit,
        "nobody typed more, so the episode runs out"
    );
}

#[test]
fn a_stop_request_ends_the_episode() {
    let stop = episode::stop_flag();
    let cfg = EpisodeConfig::new("bussing", Condition::Human, 0);
    let flag = stop.clone();
    let report = episode::run(
        &cfg,
        &mut LowLevel::expert(),
        &mut Oracle::as_human().into(),
        &stop,
        |e| {
            if matches!(e, Event::Chunk { tick, .. } if *tick >= 32) {
                flag.store(true, std::sync::atomic::Ordering::Relaxed);
            }
        },
    )
    .unwrap();
    assert_eq!(report.end, EndReason::Stopped);
    assert!(report.ticks < 80);
}

/// The expert until its `n`-th chunk, then an error, as a policy server that goes away would.
struct FailsAfter {
    inner: ExpertPolicy,
    chunks: usize,
    n: usize,
}

impl PrivilegedPolicy for FailsAfter {
    fn name(&self) -> String {
        "fails-after".into()
    }

    fn chunk(
        &mut self,
        world: &sim::World,
        command: &str,
        horizon: usize,
        executes: usize,
    ) -> anyhow::Result<Vec<orchestrator::policies::Action>> {
        self.chunks += 1;
        if self.chunks > self.n {
            anyhow::bail!("the policy server closed the connection");
        }
        self.inner.chunk(world, command, horizon, executes)
    }
}

#[test]
fn an_episode_that_fails_part_way_keeps_its_report() {
    let stop = episode::stop_flag();
    let cfg = EpisodeConfig::new("bussing", Condition::Human, 0);
    let mut policy = LowLevel::Privileged(Box::new(FailsAfter {
        inner: ExpertPolicy::new(),
        chunks: 0,
        n: 3,
    }));
    let mut events = Vec::new();
    let err = episode::run(
        &cfg,
        &mut policy,
        &mut Oracle::as_human().into(),
        &stop,
        |e| events.push(e.clone()),
    )
    .unwrap_err();
    let text = format!("{err:#}");
    assert!(
        text.contains("the policy server closed the connection"),
        "{text}"
    );
    let failed = err
        .downcast_ref::<episode::EpisodeFailed>()
        .expect("the error carries the partial report");
    let r = &failed.report;
    assert_eq!(r.end, EndReason::Failed);
    assert_eq!(r.chunks, 3);
    assert!(r.ticks > 0, "{r:#?}");
    let last = r
        .commands
        .last()
        .expect("the command in progress is logged");
    assert_eq!(last.ended_by, EndedBy::Error);
    assert!(matches!(
        events.last(),
        Some(Event::Finished {
            end: EndReason::Failed,
            ..
        })
    ));
}

/// A low level that never moves the arm.
struct HoldsStill;

impl PrivilegedPolicy for HoldsStill {
    fn name(&self) -> String {
        "holds-still".into()
    }

    fn chunk(
        &mut self,
        world: &sim::World,
        _command: &str,
        _horizon: usize,
        executes: usize,
    ) -> anyhow::Result<Vec<orchestrator::policies::Action>> {
        Ok(vec![world.commanded(); executes])
    }
}

/// Each segment says what the arm did about the object its command names: the expert reaches,
/// grasps and lifts what it is told to and drops nothing; an arm that never moves reaches
/// nothing and runs out of time.
#[test]
fn segments_say_what_the_arm_did() {
    let stop = episode::stop_flag();
    let mut cfg = EpisodeConfig::new("bussing", Condition::Human, 3);
    cfg.max_steps = 400;
    let r = episode::run(
        &cfg,
        &mut LowLevel::expert(),
        &mut Oracle::as_human().into(),
        &stop,
        |_| {},
    )
    .unwrap();
    let done: Vec<_> = r
        .commands
        .iter()
        .filter(|c| c.outcome == Some(Outcome::Done))
        .collect();
    assert!(done.len() >= 2, "{:#?}", r.commands);
    for c in &done {
        let m = c.motion.as_ref().expect("a task command has its motion");
        assert!(m.approached && m.grasped_named && !m.dropped, "{c:#?}");
        if c.text.starts_with("pick up") {
            assert!(m.lifted, "{c:#?}");
        }
    }
    let s = &r.segments;
    assert_eq!(s.segments, r.commands.len());
    let places_done = done.iter().filter(|c| c.text.starts_with("put")).count();
    assert_eq!(s.placed_right, places_done);
    assert_eq!((s.dropped, s.placed_wrong), (0, 0));

    let mut cfg = EpisodeConfig::new("bussing", Condition::Human, 3);
    cfg.max_steps = 450;
    let r = episode::run(
        &cfg,
        &mut LowLevel::Privileged(Box::new(HoldsStill)),
        &mut Oracle::as_human().into(),
        &stop,
        |_| {},
    )
    .unwrap();
    let s = &r.segments;
    assert_eq!(s.segments, 1, "{:#?}", r.commands);
    assert_eq!(
        (s.approached, s.grasped_any, s.lifted, s.timed_out),
        (0, 0, 0, 1),
        "{s:#?}"
    );
    let m = r.commands[0].motion.as_ref().unwrap();
    assert!(m.closest_m > orchestrator::segment::APPROACH_M, "{m:#?}");

    // The flat condition's whole-task prompt names no object: no motion, no segments.
    let mut cfg = EpisodeConfig::new("bussing", Condition::Flat, 3);
    cfg.max_steps = 40;
    let r = episode::run(
        &cfg,
        &mut LowLevel::expert(),
        &mut Flat.into(),
        &stop,
        |_| {},
    )
    .unwrap();
    assert!(r.commands.iter().all(|c| c.motion.is_none()));
    assert_eq!(r.segments.segments, 0);
}

/// The expert stands in for a low level that does what it is told: a command naming an object
/// the scene does not hold holds the arm still (the command stalls out and the source decides
/// again, the episode's time spent), where only the whole-task prompt makes it follow the
/// oracle's plan.
#[test]
fn the_expert_holds_still_for_an_object_the_scene_does_not_hold() {
    let world = sim::World::new("bussing", 1001).unwrap();
    let held: Vec<String> = world
        .layout()
        .vocabulary()
        .iter()
        .map(|c| c.to_string())
        .collect();
    let absent = sim::Command::grammar()
        .into_iter()
        .map(|c| c.to_string())
        .find(|c| c.starts_with("pick up") && !held.contains(c))
        .expect("a pick the scene cannot carry out");
    let mut expert = ExpertPolicy::new();
    let still = expert.chunk(&world, &absent, 50, 16).unwrap();
    assert_eq!(still, vec![world.commanded(); 16], "{absent}");
    let mut expert = ExpertPolicy::new();
    assert!(!expert
        .chunk(&world, "Bus the table.", 50, 16)
        .unwrap()
        .is_empty());
    let mut expert = ExpertPolicy::new();
    assert!(!expert.chunk(&world, &held[0], 50, 16).unwrap().is_empty());
}
