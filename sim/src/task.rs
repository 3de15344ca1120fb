//! The paper's three language-following tasks (Section V-B, Appendix D-B): seeded layouts, the
//! command vocabulary of ~2 s segments, a predicate per command, the episode score, and the
//! oracle that reads privileged state and names the next correct command.

use std::f64::consts::FRAC_PI_2;
use std::fmt;
use std::str::FromStr;

use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use crate::error::SimError;
use crate::objects::{Colour, ObjectKind, ReceptacleKind, Shape};

/// Which task a world is set up for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskKind {
    Bussing,
    TableSetting,
    GroceryBagging,
}

impl TaskKind {
    pub const ALL: [TaskKind; 3] = [
        TaskKind::Bussing,
        TaskKind::TableSetting,
        TaskKind::GroceryBagging,
    ];

    pub fn name(self) -> &'static str {
        match self {
            TaskKind::Bussing => "bussing",
            TaskKind::TableSetting => "table_setting",
            TaskKind::GroceryBagging => "grocery_bagging",
        }
    }

    /// The whole-task prompt, as a person would give it (the `flat` condition's command).
    pub fn prompt(self) -> &'static str {
        match self {
            TaskKind::Bussing => "bus the table",
            TaskKind::TableSetting => "set the table",
            TaskKind::GroceryBagging => "bag the groceries",
        }
    }
}

impl fmt::Display for TaskKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for TaskKind {
    type Err = SimError;
    fn from_str(s: &str) -> Result<Self, SimError> {
        let key = s.trim().to_ascii_lowercase().replace(['-', ' '], "_");
        TaskKind::ALL
            .into_iter()
            .find(|t| t.name() == key || t.prompt().replace(' ', "_") == key)
            .ok_or_else(|| SimError::UnknownTask(s.to_string()))
    }
}

/// A named spot around the place mat, for table setting.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Spot {
    OnMat,
    LeftOfMat,
    RightOfMat,
    BehindMat,
}

impl Spot {
    pub const ALL: [Spot; 4] = [
        Spot::OnMat,
        Spot::LeftOfMat,
        Spot::RightOfMat,
        Spot::BehindMat,
    ];

    /// Phrase after the object in a place command ("put the red plate on the mat").
    pub fn phrase(self) -> &'static str {
        match self {
            Spot::OnMat => "on the mat",
            Spot::LeftOfMat => "to the left of the mat",
            Spot::RightOfMat => "to the right of the mat",
            Spot::BehindMat => "behind the mat",
        }
    }

    /// Offset from the mat centre; "left" is the base camera's left (-x).
    fn offset(self) -> [f64; 2] {
        match self {
            Spot::OnMat => [0.0, 0.0],
            Spot::LeftOfMat => [-0.20, 0.0],
            Spot::RightOfMat => [0.195, 0.0],
            Spot::BehindMat => [0.0, 0.155],
        }
    }
}

/// Where an object should end up.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize)]
#[serde(tag = "type", content = "name", rename_all = "snake_case")]
pub enum Destination {
    Receptacle(ReceptacleKind),
    Spot(Spot),
}

impl Destination {
    /// Every destination a task can name: the receptacles objects go into, and the spots.
    pub fn all() -> Vec<Destination> {
        [
            ReceptacleKind::DishBin,
            ReceptacleKind::TrashBin,
            ReceptacleKind::GroceryBag,
        ]
        .map(Destination::Receptacle)
        .into_iter()
        .chain(Spot::ALL.map(Destination::Spot))
        .collect()
    }

    pub fn phrase(self) -> String {
        match self {
            Destination::Receptacle(r) => format!("in the {}", r.name()),
            Destination::Spot(s) => s.phrase().to_string(),
        }
    }
}

/// One object of a layout: its semantic name ("blue cup"), shape, start pose, and goal.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObjectSpec {
    pub name: String,
    pub kind: ObjectKind,
    pub colour: Colour,
    /// Start position of the object's centre (world frame, table top at z = 0).
    pub pos: [f64; 3],
    /// Start rotation about the vertical axis, in radians.
    pub yaw: f64,
    pub goal: Destination,
}

impl ObjectSpec {
    pub fn shape(&self) -> Shape {
        self.kind.shape()
    }
}

/// A static receptacle placed on the table.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReceptacleSpec {
    pub kind: ReceptacleKind,
    /// Centre of the receptacle's floor on the table.
    pub pos: [f64; 2],
}

/// One low-level command: a ~2 s segment of the task.
#[derive(Debug, Clone, PartialEq, Eq, Hash, Serialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Command {
    Pick {
        object: String,
    },
    Place {
        object: String,
        destination: Destination,
    },
}

impl Command {
    pub fn object(&self) -> &str {
        match self {
            Command::Pick { object } | Command::Place { object, .. } => object,
        }
    }
}

impl Command {
    /// The world's whole command grammar: a pick of every colour of every kind, and a place of
    /// it at every destination a task can name, whatever the scene holds. What a planner that
    /// is not told the scene may answer; `parse_command` still judges a command against one.
    pub fn grammar() -> Vec<Command> {
        let mut g = Vec::new();
        for object in grammar_objects() {
            g.push(Command::Pick {
                object: object.clone(),
            });
            for destination in Destination::all() {
                g.push(Command::Place {
                    object: object.clone(),
                    destination,
                });
            }
        }
        g
    }
}

/// Every object name the world can produce (`red cup`): each colour of each kind.
pub fn grammar_objects() -> Vec<String> {
    crate::objects::ObjectKind::ALL
        .iter()
        .flat_map(|k| Colour::ALL.map(|c| format!("{} {}", c.name(), k.name())))
        .collect()
}

impl fmt::Display for Command {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Command::Pick { object } => write!(f, "pick up the {object}"),
            Command::Place {
                object,
                destination,
            } => write!(f, "put the {object} {}", destination.phrase()),
        }
    }
}

/// What a command achieved, judged from privileged state.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
#[serde(tag = "outcome", rename_all = "snake_case")]
pub enum Outcome {
    /// The named object was picked up, or is at the named destination.
    Done,
    /// A different object than the one named was picked up or put there.
    WrongObject {
        moved: String,
    },
    /// The named object went somewhere else than the named destination.
    WrongDestination {
        at: String,
    },
    NotDone,
}

/// Privileged state of one object, for scoring and the oracle.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ObjectState {
    pub name: String,
    pub pos: [f64; 3],
    /// Orientation quaternion (w, x, y, z).
    pub quat: [f64; 4],
    /// Both fingers touch it.
    pub held: bool,
}

/// Privileged state of the whole scene: what the oracle and the scorer read.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TaskState {
    pub objects: Vec<ObjectState>,
    /// Position of the grasp point between the fingertips.
    pub gripper_pos: [f64; 3],
    /// Gripper closure: 0 = open, 1 = closed.
    pub gripper: f64,
}

impl TaskState {
    pub fn object(&self, name: &str) -> Option<&ObjectState> {
        self.objects.iter().find(|o| o.name == name)
    }

    pub fn held(&self) -> Option<&ObjectState> {
        self.objects.iter().find(|o| o.held)
    }
}

/// A picked-up object must be this far above where the command found it.
const LIFT_MIN: f64 = 0.03;
/// A table-setting item counts as placed within this distance of its spot.
pub const SPOT_TOLERANCE: f64 = 0.05;

/// A seeded random layout of one task: the objects, the receptacles, and the rules.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Layout {
    pub task: TaskKind,
    pub seed: u64,
    pub objects: Vec<ObjectSpec>,
    pub receptacles: Vec<ReceptacleSpec>,
}

/// Table region (x range, y range) where loose objects start.
const LOOSE_REGION: ([f64; 2], [f64; 2]) = ([-0.19, 0.17], [0.29, 0.61]);
/// Gap kept between loose objects' footprints at the start.
const LAYOUT_GAP: f64 = 0.025;

impl Layout {
    /// The layout of `task` for `seed`: the same seed always gives the same layout.
    pub fn generate(task: TaskKind, seed: u64) -> Layout {
        // Mix the task in so that seed 3 of two tasks are unrelated draws.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ ((task as u64 + 1) << 56));
        let mut layout = match task {
            TaskKind::Bussing => Self::bussing(&mut rng, seed),
            TaskKind::TableSetting => Self::table_setting(&mut rng, seed),
            TaskKind::GroceryBagging => Self::grocery_bagging(&mut rng, seed),
        };
        // The oracle works through `objects` in order. A fixed order of kinds, then colours, is
        // one that a planner looking at the scene can know (the draw order cannot be seen, and
        // positions tie); names are unique, so there are no ties.
        layout.objects.sort_by_key(|o| (o.kind, o.colour));
        layout
    }

    fn bussing(rng: &mut ChaCha8Rng, seed: u64) -> Layout {
        const DISHES: [ObjectKind; 5] = [
            ObjectKind::Cup,
            ObjectKind::Bowl,
            ObjectKind::Plate,
            ObjectKind::Fork,
            ObjectKind::Spoon,
        ];
        const TRASH: [ObjectKind; 3] = [ObjectKind::ChipBag, ObjectKind::Wrapper, ObjectKind::Can];
        let n = rng.gen_range(3..=5);
        let n_trash = rng.gen_range(1..=(n - 1).min(2));
        let mut kinds: Vec<(ObjectKind, Destination)> = Vec::new();
        for _ in 0..n - n_trash {
            let k = *DISHES.choose(rng).expect("non-empty");
            kinds.push((k, Destination::Receptacle(ReceptacleKind::DishBin)));
        }
        for _ in 0..n_trash {
            let k = *TRASH.choose(rng).expect("non-empty");
            kinds.push((k, Destination::Receptacle(ReceptacleKind::TrashBin)));
        }
        kinds.shuffle(rng);
        let receptacles = vec![
            ReceptacleSpec {
                kind: ReceptacleKind::DishBin,
                pos: [0.31, 0.44],
            },
            ReceptacleSpec {
                kind: ReceptacleKind::TrashBin,
                pos: [-0.32, 0.44],
            },
        ];
        let objects = place_objects(rng, &kinds, LOOSE_REGION.0, LOOSE_REGION.1, 0.0, LAYOUT_GAP);
        Layout {
            task: TaskKind::Bussing,
            seed,
            objects,
            receptacles,
        }
    }

    fn table_setting(rng: &mut ChaCha8Rng, seed: u64) -> Layout {
        const ITEMS: [(ObjectKind, Spot); 4] = [
            (ObjectKind::Plate, Spot::OnMat),
            (ObjectKind::Fork, Spot::LeftOfMat),
            (ObjectKind::Spoon, Spot::RightOfMat),
            (ObjectKind::Cup, Spot::BehindMat),
        ];
        let n = rng.gen_range(2..=4);
        let mut items = ITEMS.to_vec();
        items.shuffle(rng);
        items.truncate(n);
        let kinds: Vec<(ObjectKind, Destination)> = items
            .into_iter()
            .map(|(k, s)| (k, Destination::Spot(s)))
            .collect();
        let supply = [0.36, 0.32];
        let ([hx, hy], _) = ReceptacleKind::SupplyBin.inner_half_and_wall();
        let objects = place_objects(
            rng,
            &kinds,
            [supply[0] - hx, supply[0] + hx],
            [supply[1] - hy, supply[1] + hy],
            SUPPLY_FLOOR,
            0.012,
        );
        Layout {
            task: TaskKind::TableSetting,
            seed,
            objects,
            receptacles: vec![
                ReceptacleSpec {
                    kind: ReceptacleKind::PlaceMat,
                    pos: [-0.10, 0.47],
                },
                ReceptacleSpec {
                    kind: ReceptacleKind::SupplyBin,
                    pos: supply,
                },
            ],
        }
    }

    fn grocery_bagging(rng: &mut ChaCha8Rng, seed: u64) -> Layout {
        const GROCERIES: [ObjectKind; 5] = [
            ObjectKind::Can,
            ObjectKind::ChipBag,
            ObjectKind::CerealBox,
            ObjectKind::Bottle,
            ObjectKind::Apple,
        ];
        let n = rng.gen_range(3..=5);
        let kinds: Vec<(ObjectKind, Destination)> = (0..n)
            .map(|_| {
                (
                    *GROCERIES.choose(rng).expect("non-empty"),
                    Destination::Receptacle(ReceptacleKind::GroceryBag),
                )
            })
            .collect();
        let objects = place_objects(rng, &kinds, [-0.24, 0.12], LOOSE_REGION.1, 0.0, LAYOUT_GAP);
        Layout {
            task: TaskKind::GroceryBagging,
            seed,
            objects,
            receptacles: vec![ReceptacleSpec {
                kind: ReceptacleKind::GroceryBag,
                pos: [0.29, 0.47],
            }],
        }
    }

    pub fn prompt(&self) -> &'static str {
        self.task.prompt()
    }

    pub fn object(&self, name: &str) -> Option<&ObjectSpec> {
        self.objects.iter().find(|o| o.name == name)
    }

    pub fn receptacle(&self, kind: ReceptacleKind) -> Option<&ReceptacleSpec> {
        self.receptacles.iter().find(|r| r.kind == kind)
    }

    /// The destinations that place commands of this task may name.
    pub fn destinations(&self) -> Vec<Destination> {
        let mut d: Vec<Destination> = self.objects.iter().map(|o| o.goal).collect();
        if self.task == TaskKind::TableSetting {
            d.extend(Spot::ALL.map(Destination::Spot));
        }
        d.sort();
        d.dedup();
        d
    }

    /// Every command this layout understands: a pick per object and a place per
    /// (object, destination), wrong pairings included so that a person can ask for them.
    pub fn vocabulary(&self) -> Vec<Command> {
        let mut v = Vec::new();
        for o in &self.objects {
            v.push(Command::Pick {
                object: o.name.clone(),
            });
        }
        for o in &self.objects {
            for d in self.destinations() {
                v.push(Command::Place {
                    object: o.name.clone(),
                    destination: d,
                });
            }
        }
        v
    }

    /// Reads a typed command ("Pick up the blue cup.") against the vocabulary.
    pub fn parse_command(&self, text: &str) -> Result<Command, SimError> {
        let norm = normalize_text(text);
        self.vocabulary()
            .into_iter()
            .find(|c| c.to_string() == norm)
            .ok_or_else(|| SimError::UnknownCommand {
                text: text.to_string(),
                task: self.task.name(),
                examples: self
                    .vocabulary()
                    .iter()
                    .take(3)
                    .map(|c| c.to_string())
                    .collect::<Vec<_>>()
                    .join("\", \""),
            })
    }

    /// The point an object's centre should reach for a destination (x, y) and the region test.
    pub fn destination_center(&self, dest: Destination) -> Option<[f64; 2]> {
        match dest {
            Destination::Receptacle(r) => self.receptacle(r).map(|r| r.pos),
            Destination::Spot(s) => self.receptacle(ReceptacleKind::PlaceMat).map(|m| {
                let o = s.offset();
                [m.pos[0] + o[0], m.pos[1] + o[1]]
            }),
        }
    }

    /// Whether an object rests at a destination (released, inside the bin or near the spot).
    pub fn is_at(&self, dest: Destination, obj: &ObjectState) -> bool {
        if obj.held {
            return false;
        }
        let Some(c) = self.destination_center(dest) else {
            return false;
        };
        let [x, y, z] = obj.pos;
        match dest {
            Destination::Receptacle(r) => {
                let ([hx, hy], wall) = r.inner_half_and_wall();
                (x - c[0]).abs() < hx && (y - c[1]).abs() < hy && z < wall + 0.05
            }
            Destination::Spot(_) => {
                let d = ((x - c[0]).powi(2) + (y - c[1]).powi(2)).sqrt();
                d < SPOT_TOLERANCE && z < 0.08
            }
        }
    }

    /// The per-episode score: objects at their goal / objects.
    pub fn score(&self, state: &TaskState) -> f64 {
        if self.objects.is_empty() {
            return 0.0;
        }
        let done = self
            .objects
            .iter()
            .filter(|spec| {
                state
                    .object(&spec.name)
                    .is_some_and(|o| self.is_at(spec.goal, o))
            })
            .count();
        done as f64 / self.objects.len() as f64
    }

    /// The command predicate: what `cmd`, issued when the scene was `start`, has achieved by `now`.
    pub fn outcome(&self, cmd: &Command, start: &TaskState, now: &TaskState) -> Outcome {
        let lifted = |o: &ObjectState| {
            o.held
                && start
                    .object(&o.name)
                    .is_some_and(|s| o.pos[2] > s.pos[2] + LIFT_MIN)
        };
        match cmd {
            Command::Pick { object } => {
                if now.object(object).is_some_and(lifted) {
                    return Outcome::Done;
                }
                match now.objects.iter().find(|o| o.name != *object && lifted(o)) {
                    Some(other) => Outcome::WrongObject {
                        moved: other.name.clone(),
                    },
                    None => Outcome::NotDone,
                }
            }
            Command::Place {
                object,
                destination,
            } => {
                let Some(target) = now.object(object) else {
                    return Outcome::NotDone;
                };
                if self.is_at(*destination, target) {
                    return Outcome::Done;
                }
                let newly_at = |o: &ObjectState, d: Destination| {
                    self.is_at(d, o) && !start.object(&o.name).is_some_and(|s| self.is_at(d, s))
                };
                if let Some(other) = now
                    .objects
                    .iter()
                    .find(|o| o.name != *object && newly_at(o, *destination))
                {
                    return Outcome::WrongObject {
                        moved: other.name.clone(),
                    };
                }
                match self
                    .destinations()
                    .into_iter()
                    .find(|d| d != destination && newly_at(target, *d))
                {
                    Some(d) => Outcome::WrongDestination { at: d.phrase() },
                    None => Outcome::NotDone,
                }
            }
        }
    }

    /// The oracle: the next correct command from privileged state, `None` once the task is done.
    /// A held object is put where it belongs; otherwise the first misplaced object is picked.
    pub fn oracle_next(&self, state: &TaskState) -> Option<Command> {
        if let Some(held) = state.held() {
            if let Some(spec) = self.object(&held.name) {
                return Some(Command::Place {
                    object: spec.name.clone(),
                    destination: spec.goal,
                });
            }
        }
        self.objects
            .iter()
            .find(|spec| {
                state
                    .object(&spec.name)
                    .is_some_and(|o| !self.is_at(spec.goal, o))
            })
            .map(|spec| Command::Pick {
                object: spec.name.clone(),
            })
    }

    /// The oracle's full plan from the start: pick then place, object by object.
    pub fn oracle_plan(&self) -> Vec<Command> {
        self.plan_in_order(&(0..self.objects.len()).collect::<Vec<_>>())
    }

    /// Pick then place for each object in `order` (indices into `objects`; unknown ones skipped).
    pub fn plan_in_order(&self, order: &[usize]) -> Vec<Command> {
        order
            .iter()
            .filter_map(|&i| self.objects.get(i))
            .flat_map(|o| {
                [
                    Command::Pick {
                        object: o.name.clone(),
                    },
                    Command::Place {
                        object: o.name.clone(),
                        destination: o.goal,
                    },
                ]
            })
            .collect()
    }
}

/// Height of the supply bin's floor above the table.
pub(crate) const SUPPLY_FLOOR: f64 = 0.008;

fn normalize_text(text: &str) -> String {
    text.trim()
        .trim_end_matches(['.', '!'])
        .split_whitespace()
        .collect::<Vec<_>>()
        .join(" ")
        .to_ascii_lowercase()
}

/// Draws colours (unique per kind, so names are unique) and overlap-free poses whose footprints
/// stay inside the region.
fn place_objects(
    rng: &mut ChaCha8Rng,
    kinds: &[(ObjectKind, Destination)],
    xr: [f64; 2],
    yr: [f64; 2],
    floor: f64,
    gap: f64,
) -> Vec<ObjectSpec> {
    let mut kinds = kinds.to_vec();
    let mut attempts = 0;
    'attempt: loop {
        attempts += 1;
        // A draw that cannot be packed is retried; one that keeps failing loses its last object,
        // so that every seed terminates with a valid layout.
        if attempts % 100 == 0 && kinds.len() > 1 {
            kinds.pop();
        }
        let mut placed: Vec<ObjectSpec> = Vec::with_capacity(kinds.len());
        for &(kind, goal) in &kinds {
            let used: Vec<Colour> = placed
                .iter()
                .filter(|o| o.kind == kind)
                .map(|o| o.colour)
                .collect();
            let colour = *Colour::ALL
                .iter()
                .filter(|c| !used.contains(c))
                .collect::<Vec<_>>()
                .choose(rng)
                .expect("fewer objects of one kind than colours");
            let shape = kind.shape();
            let mut ok = None;
            for _ in 0..200 {
                let yaw = rng.gen_range(-FRAC_PI_2..FRAC_PI_2);
                let [cx, cy] = shape.clearance_half(yaw);
                if xr[1] - xr[0] < 2.0 * cx || yr[1] - yr[0] < 2.0 * cy {
                    continue;
                }
                let x = rng.gen_range(xr[0] + cx..=xr[1] - cx);
                let y = rng.gen_range(yr[0] + cy..=yr[1] - cy);
                let [fx, fy] = shape.footprint_half(yaw);
                // Bodies keep a gap, and no body lies where another's fingers must go.
                let apart = |a: [f64; 2], b: [f64; 2], p: &ObjectSpec, g: f64| {
                    (p.pos[0] - x).abs() > a[0] + b[0] + g || (p.pos[1] - y).abs() > a[1] + b[1] + g
                };
                let clear = placed.iter().all(|p| {
                    let pf = p.shape().footprint_half(p.yaw);
                    let pc = p.shape().clearance_half(p.yaw);
                    apart([fx, fy], pf, p, gap)
                        && apart([cx, cy], pf, p, 0.0)
                        && apart([fx, fy], pc, p, 0.0)
                });
                if clear {
                    ok = Some((x, y, yaw));
                    break;
                }
            }
            let Some((x, y, yaw)) = ok else {
                continue 'attempt;
            };
            placed.push(ObjectSpec {
                name: format!("{} {}", colour.name(), kind.name()),
                kind,
                colour: *colour,
                pos: [x, y, floor + shape.half_height() + 0.001],
                yaw,
                goal,
            });
        }
        return placed;
    }
}
