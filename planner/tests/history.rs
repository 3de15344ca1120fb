//! What the planner's own history leaves open as its next answer.

use planner::vlm::{History, SceneReading, GIVEN_UP_S};
use planner::{Grammar, Issued, Step};

fn grammar() -> Grammar {
    Grammar {
        objects: ["red cup", "blue cup", "red cereal box"]
            .map(String::from)
            .into(),
        destinations: ["in the dish bin", "to the left of the mat"]
            .map(String::from)
            .into(),
    }
}

fn issued(text: &str, seconds: f64, finished: bool) -> Issued {
    Issued {
        text: text.into(),
        seconds,
        finished,
    }
}

fn reading(seen: &[&str], sure: &[&str]) -> SceneReading {
    SceneReading {
        seen: seen.iter().map(|s| s.to_string()).collect(),
        sure: sure.iter().map(|s| s.to_string()).collect(),
    }
}

/// Every step the grammar's commands and `done` leave open after `issued`.
fn open(issued: &[Issued], r: Option<&SceneReading>) -> Vec<String> {
    let g = grammar();
    let h = History::read(issued, &g);
    let mut answers = g.commands();
    answers.push("done".into());
    answers
        .into_iter()
        .filter(|c| h.allows(g.step(c).unwrap(), r))
        .collect()
}

#[test]
fn a_command_of_the_grammar_reads_as_its_step_and_other_text_as_none() {
    let g = grammar();
    assert_eq!(g.step("pick up the red cup"), Some(Step::Pick("red cup")));
    assert_eq!(
        g.step("put the red cereal box to the left of the mat"),
        Some(Step::Place("red cereal box"))
    );
    assert_eq!(g.step("done"), Some(Step::Done));
    for text in [
        "pick up the green cup",
        "put the red cup in the sink",
        "put the red cup",
        "bus the table",
        "",
    ] {
        assert_eq!(g.step(text), None, "{text:?}");
    }
    for c in g.commands() {
        assert!(g.step(&c).is_some(), "{c:?}");
    }
}

#[test]
fn after_a_finished_pick_only_a_place_of_its_object_is_open() {
    let after = [issued("pick up the red cup", 3.0, true)];
    assert_eq!(
        open(&after, None),
        [
            "put the red cup in the dish bin",
            "put the red cup to the left of the mat"
        ]
    );
    // Whatever the reader reads.
    assert_eq!(
        open(&after, Some(&reading(&["blue cup"], &["blue cup"]))),
        open(&after, None)
    );
    // Still held while a place of it is going when the re-plan period asks; not once that
    // place has run past the time any command took, nor after a place of another object.
    let g = grammar();
    let holding = |place: Issued| {
        let h = [issued("pick up the red cup", 3.0, true), place];
        History::read(&h, &g).holding.map(str::to_string)
    };
    assert_eq!(
        holding(issued("put the red cup in the dish bin", 8.0, false)),
        Some("red cup".to_string())
    );
    assert_eq!(
        holding(issued("put the red cup in the dish bin", 12.0, false)),
        None
    );
    assert_eq!(
        holding(issued("put the blue cup in the dish bin", 3.0, false)),
        None
    );
    assert_eq!(
        holding(issued("put the red cup in the dish bin", 3.0, true)),
        None
    );
}

#[test]
fn a_pick_that_ran_past_the_time_any_pick_took_unfinished_is_given_up() {
    let h = |seconds| {
        let g = grammar();
        History::read(&[issued("pick up the red cup", seconds, false)], &g)
            .allows(Step::Pick("red cup"), None)
    };
    assert!(!h(GIVEN_UP_S));
    assert!(!h(40.0));
    // Cut off by the re-plan period before that: it may go on.
    assert!(h(8.0));
    // Unfinished, nothing is held: places, other picks and done stay open.
    let stuck = [issued("pick up the red cup", 12.0, false)];
    let o = open(&stuck, None);
    assert!(!o.contains(&"pick up the red cup".to_string()));
    for c in [
        "pick up the blue cup",
        "put the red cup in the dish bin",
        "done",
    ] {
        assert!(o.contains(&c.to_string()), "{c} in {o:?}");
    }
}

#[test]
fn an_object_put_away_is_picked_again_only_when_the_reader_is_sure_of_it() {
    let done = [
        issued("pick up the red cup", 3.0, true),
        issued("put the red cup in the dish bin", 2.5, true),
    ];
    let g = grammar();
    let h = History::read(&done, &g);
    assert_eq!(h.put_away, ["red cup"]);
    assert_eq!(h.holding, None);
    let red = Step::Pick("red cup");
    assert!(!h.allows(red, None));
    assert!(!h.allows(red, Some(&reading(&["red cup"], &[]))));
    assert!(h.allows(red, Some(&reading(&["red cup"], &["red cup"]))));
    // Half-seen in the bin, it holds nothing open: the task may be done.
    assert!(h.allows(Step::Done, Some(&reading(&["red cup"], &[]))));
    // A place the judge did not call finished put nothing away.
    let unfinished = [
        issued("pick up the red cup", 3.0, true),
        issued("put the red cup in the dish bin", 11.0, false),
    ];
    assert!(History::read(&unfinished, &g).put_away.is_empty());
}

#[test]
fn with_a_reader_picks_name_what_it_reads_and_the_task_is_not_done_while_one_is_open() {
    let r = reading(&["blue cup"], &[]);
    assert_eq!(
        open(&[], Some(&r))
            .iter()
            .filter(|c| c.starts_with(planner::PICK) || *c == "done")
            .collect::<Vec<_>>(),
        ["pick up the blue cup"]
    );
    // The blue cup given up, nothing open is read: done is open again.
    let gave_up = [issued("pick up the blue cup", 16.0, false)];
    assert!(open(&gave_up, Some(&r)).contains(&"done".to_string()));
    assert!(open(&[], Some(&reading(&[], &[]))).contains(&"done".to_string()));
    // While the reader is sure of an open object, picks name what it is sure of.
    let picks = |issued: &[Issued], r: &SceneReading| -> Vec<String> {
        open(issued, Some(r))
            .into_iter()
            .filter(|c| c.starts_with(planner::PICK))
            .collect()
    };
    let both = reading(&["blue cup", "red cup"], &["blue cup"]);
    assert_eq!(picks(&[], &both), ["pick up the blue cup"]);
    assert!(!open(&[], Some(&both)).contains(&"done".to_string()));
    // Once that one is given up, what is merely seen is open.
    assert_eq!(picks(&gave_up, &both), ["pick up the red cup"]);
    // Without a reader every pick is open, and done.
    let o = open(&[], None);
    assert!(o.contains(&"pick up the red cereal box".to_string()));
    assert!(o.contains(&"done".to_string()));
}
