//! The scripted expert: carries out one command at a time ("pick up the blue cup", then "put the
//! blue cup in the dish bin") with IK and motion primitives (approach above, descend, close, lift,
//! carry, lower, open, retreat), on real friction grasps. It detects a missed grasp or a dropped
//! object and retries once, so demonstrations include recoveries.
//!
//! It is a privileged policy: it reads object poses from the simulator. It serves as the
//! orchestrator's stand-in low-level policy and as the demonstrator for datasets.

mod episode;
mod kinematics;
pub mod perturbed;
mod trajectory;

use std::collections::VecDeque;

use std::f64::consts::{FRAC_PI_2, PI};

use crate::objects::{ReceptacleKind, Shape, FINGER_REACH};
use crate::task::{Command, Destination, ObjectSpec, ObjectState, Spot, TaskState, SUPPLY_FLOOR};
use crate::world::{World, ACTION_DIM};
pub use episode::{evaluate, run_episode, CommandRecord, EpisodeRecord, ExpertReport, Order};
pub use kinematics::{Kinematics, ToolTarget};

/// Height of the grasp site while moving between places: above every wall and object.
const TRANSIT_Z: f64 = 0.20;
/// The fingertips reach this far below the grasp site.
const FINGERTIP_BELOW_SITE: f64 = 0.013;
/// Keep the fingertips this far above whatever the object rests on.
const FINGERTIP_CLEARANCE: f64 = 0.006;
/// Release an object with its bottom this far above the floor it goes onto.
const RELEASE_GAP: f64 = 0.012;
/// An IK solution further than this from its target means the place is out of reach.
const IK_TOLERANCE: f64 = 0.01;
/// A take-over finds the gripper over its target within this distance in the plane...
const TAKE_OVER_XY: f64 = 0.015;
/// ...and at its grasp or release height within this one.
const TAKE_OVER_Z: f64 = 0.01;
/// A commanded gripper past this has finished closing (a closing one still may grasp).
const CLOSED_GRIP: f64 = 0.9;
/// Attempts per command: the first try and one retry.
const MAX_ATTEMPTS: u32 = 2;

/// Where the expert is with its current command.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ExpertStatus {
    Idle,
    Running,
    Succeeded,
    Failed(String),
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Stage {
    Approach,
    Descend,
    Close,
    Lift,
    /// Checks that the object is held; `then_place` continues a place command after a re-pick.
    VerifyGrasp {
        then_place: bool,
    },
    Carry,
    Lower,
    Open,
    Retreat,
    VerifyPlace,
}

const PICK: [Stage; 5] = [
    Stage::Approach,
    Stage::Descend,
    Stage::Close,
    Stage::Lift,
    Stage::VerifyGrasp { then_place: false },
];
const PLACE: [Stage; 5] = [
    Stage::Carry,
    Stage::Lower,
    Stage::Open,
    Stage::Retreat,
    Stage::VerifyPlace,
];

pub struct Expert {
    kin: Kinematics,
    command: Option<Command>,
    status: ExpertStatus,
    stages: VecDeque<Stage>,
    queue: VecDeque<[f32; ACTION_DIM]>,
    attempts: u32,
    /// Last commanded joints and gripper: each new motion starts where the last one ended.
    last: [f64; 6],
    grip: f64,
    /// Height of the grasp site above the held object's bottom, measured at the grasp.
    grasp_offset: f64,
    /// The finger axis chosen on approach, kept for the descent.
    grasp_axis: [f64; 3],
    /// Events worth logging or recording ("grasp missed, retrying").
    log: Vec<String>,
}

impl std::fmt::Debug for Expert {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Expert")
            .field("command", &self.command)
            .field("status", &self.status)
            .field("stages", &self.stages)
            .finish()
    }
}

impl Expert {
    pub fn new(world: &World) -> Expert {
        let c = world.commanded();
        Expert {
            kin: Kinematics::new(world.model()),
            command: None,
            status: ExpertStatus::Idle,
            stages: VecDeque::new(),
            queue: VecDeque::new(),
            attempts: 0,
            last: [
                c[0] as f64,
                c[1] as f64,
                c[2] as f64,
                c[3] as f64,
                c[4] as f64,
                c[5] as f64,
            ],
            grip: c[6] as f64,
            grasp_offset: 0.0,
            grasp_axis: [1.0, 0.0, 0.0],
            log: Vec::new(),
        }
    }

    /// A fresh expert for `cmd` from the world as it is, at the stage the world is in, as DAgger
    /// needs it to label a learned policy's states: the gripper already above the object goes
    /// straight down (opening fingers shut on nothing), at the object it closes, with the object
    /// in hand a pick lifts and a place over its drop point lowers or lets go. Anywhere else the
    /// stages start from the beginning (an approach from wherever the arm is; a place whose
    /// object is not held picks it first).
    pub fn take_over(world: &World, cmd: Command) -> Expert {
        let state = world.task_state();
        let found = world
            .layout()
            .object(cmd.object())
            .cloned()
            .zip(state.object(cmd.object()).cloned());
        let is_pick = matches!(cmd, Command::Pick { .. });
        let mut expert = Expert::new(world);
        expert.set_command(cmd);
        let Some((spec, obj)) = found else {
            return expert; // the first stage names what is missing
        };
        let (tool, _) = expert.kin.forward(&expert.last);
        let below_transit = tool[2] < TRANSIT_Z - 0.01;
        let near = |xy: [f64; 2]| (tool[0] - xy[0]).hypot(tool[1] - xy[1]) < TAKE_OVER_XY;
        let stages: &[Stage] = if obj.held {
            expert.grasp_offset = tool[2] - (obj.pos[2] - spec.shape().half_height());
            let over_drop = expert.destination().ok().and_then(|dest| {
                let xy = expert.drop_point(world, dest, &spec.name).ok()?;
                near(xy).then(|| expert.release_height(dest))
            });
            match (is_pick, over_drop) {
                (true, _) => &[Stage::Lift, Stage::VerifyGrasp { then_place: false }],
                (false, Some(z)) if tool[2] - z < TAKE_OVER_Z => {
                    &[Stage::Open, Stage::Retreat, Stage::VerifyPlace]
                }
                (false, Some(_)) => &[
                    Stage::Lower,
                    Stage::Open,
                    Stage::Retreat,
                    Stage::VerifyPlace,
                ],
                (false, None) => &PLACE,
            }
        } else if is_pick && near([obj.pos[0], obj.pos[1]]) && below_transit {
            expert.grasp_axis = expert.finger_axis_for(world, &spec, &obj);
            let verify = Stage::VerifyGrasp { then_place: false };
            // Fingers shut on nothing open again on the way down (Descend opens them).
            let closed_on_nothing = expert.grip > CLOSED_GRIP;
            if tool[2] - grasp_height(&spec, &obj).0 < TAKE_OVER_Z && !closed_on_nothing {
                &[Stage::Close, Stage::Lift, verify]
            } else {
                &[Stage::Descend, Stage::Close, Stage::Lift, verify]
            }
        } else {
            return expert;
        };
        expert.stages = stages.iter().copied().collect();
        expert
    }

    pub fn status(&self) -> &ExpertStatus {
        &self.status
    }

    pub fn command(&self) -> Option<&Command> {
        self.command.as_ref()
    }

    /// Takes the events logged since the last call.
    pub fn take_log(&mut self) -> Vec<String> {
        std::mem::take(&mut self.log)
    }

    /// Starts carrying out `cmd`, dropping whatever motion was under way.
    pub fn set_command(&mut self, cmd: Command) {
        self.stages = match cmd {
            Command::Pick { .. } => PICK.into_iter().collect(),
            Command::Place { .. } => PLACE.into_iter().collect(),
        };
        self.queue.clear();
        self.attempts = 1;
        self.command = Some(cmd);
        self.status = ExpertStatus::Running;
    }

    /// The next action for the current command; `None` once it has succeeded or failed.
    pub fn next_action(&mut self, world: &World) -> Option<[f32; ACTION_DIM]> {
        loop {
            if let Some(a) = self.queue.pop_front() {
                return Some(a);
            }
            if self.status != ExpertStatus::Running {
                return None;
            }
            match self.stages.pop_front() {
                Some(stage) => {
                    if let Err(why) = self.run_stage(stage, world) {
                        self.finish(ExpertStatus::Failed(why));
                    }
                }
                None => self.finish(ExpertStatus::Succeeded),
            }
        }
    }

    /// Up to `n` actions planned ahead, as a chunking policy would return them. The world is
    /// read at each stage boundary, so the chunk is what the expert would do open loop.
    pub fn next_chunk(&mut self, world: &World, n: usize) -> Vec<[f32; ACTION_DIM]> {
        let mut chunk = Vec::with_capacity(n);
        while chunk.len() < n {
            if !chunk.is_empty()
                && self.queue.is_empty()
                && self.stages.front().is_some_and(|s| s.reads_world())
            {
                break;
            }
            match self.next_action(world) {
                Some(a) => chunk.push(a),
                None => break,
            }
        }
        chunk
    }

    /// Up to `n` actions planned open loop from the world as it is now, through every stage but
    /// the checks of an outcome (a grasp, a placement), which only the executed motion can
    /// answer: the chunk this expert would execute from here, DAgger's label for the state.
    pub fn plan_ahead(&mut self, world: &World, n: usize) -> Vec<[f32; ACTION_DIM]> {
        let mut chunk = Vec::with_capacity(n);
        while chunk.len() < n {
            if self.queue.is_empty() && self.stages.front().is_some_and(|s| s.checks_outcome()) {
                break;
            }
            match self.next_action(world) {
                Some(a) => chunk.push(a),
                None => break,
            }
        }
        chunk
    }

    fn finish(&mut self, status: ExpertStatus) {
        if let ExpertStatus::Failed(why) = &status {
            self.log.push(format!("failed: {why}"));
        }
        self.status = status;
        self.stages.clear();
    }

    fn object<'a>(&self, world: &'a World) -> Result<&'a ObjectSpec, String> {
        let name = self.command.as_ref().map(|c| c.object()).unwrap_or("");
        world
            .layout()
            .object(name)
            .ok_or_else(|| format!("no object named {name:?} in this layout"))
    }

    fn run_stage(&mut self, stage: Stage, world: &World) -> Result<(), String> {
        let spec = self.object(world)?.clone();
        let state = world.task_state();
        let obj = state
            .object(&spec.name)
            .ok_or_else(|| format!("{} is not in the scene", spec.name))?
            .clone();
        let held = obj.held;
        match stage {
            Stage::Approach => {
                let axis = self.finger_axis_for(world, &spec, &obj);
                self.grasp_axis = axis;
                let above = [obj.pos[0], obj.pos[1], TRANSIT_Z];
                let (here, _) = self.kin.forward(&self.last);
                let lift = [here[0], here[1], TRANSIT_Z];
                // Straight up first where the arm is low; where that is out of reach (an arm a
                // learned policy left stretched out), straight to the point above the object.
                if here[2] >= TRANSIT_Z - 0.03
                    || self
                        .move_through(&[lift, above], axis, [self.grip, 0.0], 0.6)
                        .is_err()
                {
                    self.move_through(&[above], axis, [self.grip, 0.0], 0.6)?;
                }
            }
            Stage::Descend => {
                let axis = self.grasp_axis;
                let (z, bottom) = grasp_height(&spec, &obj);
                self.grasp_offset = z - bottom;
                // From the transit height, or lower where a take-over finds the arm on its way.
                let (here, _) = self.kin.forward(&self.last);
                let line = vertical([obj.pos[0], obj.pos[1]], here[2].min(TRANSIT_Z), z, 5);
                self.move_through(&line, axis, [0.0, 0.0], 0.7)?;
            }
            Stage::Close => self.hold([self.grip, 1.0], 0.45),
            Stage::Lift => {
                let (here, m) = self.kin.forward(&self.last);
                let axis = [m[0], m[3], m[6]];
                let line = vertical([here[0], here[1]], here[2], TRANSIT_Z, 4);
                self.move_through(&line, axis, [1.0, 1.0], 0.6)?;
            }
            Stage::VerifyGrasp { then_place } => {
                if !held {
                    self.retry("grasp missed", held)?;
                } else if then_place {
                    self.stages.extend(PLACE);
                }
            }
            Stage::Carry => {
                if !held {
                    // A place command given while the object lies somewhere: pick it first.
                    return self.retry("object not in hand", held);
                }
                let dest = self.destination()?;
                let [x, y] = self.drop_point(world, dest, &spec.name)?;
                let (here, m) = self.kin.forward(&self.last);
                let axis = [m[0], m[3], m[6]];
                let mut path = Vec::new();
                if here[2] < TRANSIT_Z - 0.03 {
                    path.push([here[0], here[1], TRANSIT_Z]);
                }
                path.push([x, y, TRANSIT_Z]);
                self.move_through(&path, axis, [1.0, 1.0], 0.8)?;
            }
            Stage::Lower => {
                if !held {
                    return self.retry("object dropped while carrying", held);
                }
                let dest = self.destination()?;
                let (here, m) = self.kin.forward(&self.last);
                let axis = [m[0], m[3], m[6]];
                let z = self.release_height(dest);
                let line = vertical([here[0], here[1]], here[2], z, 4);
                self.move_through(&line, axis, [1.0, 1.0], 0.6)?;
            }
            Stage::Open => self.hold([self.grip, 0.0], 0.35),
            Stage::Retreat => {
                let (here, m) = self.kin.forward(&self.last);
                let axis = [m[0], m[3], m[6]];
                let line = vertical([here[0], here[1]], here[2], TRANSIT_Z, 3);
                self.move_through(&line, axis, [0.0, 0.0], 0.45)?;
            }
            Stage::VerifyPlace => {
                let dest = self.destination()?;
                if !world.layout().is_at(dest, &obj) {
                    self.retry("object not at its destination", held)?;
                }
            }
        }
        Ok(())
    }

    /// Starts the command over (a re-pick, then the place if it was a place), once.
    fn retry(&mut self, why: &str, held: bool) -> Result<(), String> {
        if self.attempts >= MAX_ATTEMPTS {
            return Err(format!("{why} after {} attempts", self.attempts));
        }
        self.attempts += 1;
        self.log
            .push(format!("{why}; retrying (attempt {})", self.attempts));
        let is_place = matches!(self.command, Some(Command::Place { .. }));
        self.stages.clear();
        if held && is_place {
            self.stages.extend(PLACE);
            return Ok(());
        }
        self.stages
            .extend([Stage::Approach, Stage::Descend, Stage::Close, Stage::Lift]);
        self.stages.push_back(Stage::VerifyGrasp {
            then_place: is_place,
        });
        Ok(())
    }

    fn destination(&self) -> Result<Destination, String> {
        match &self.command {
            Some(Command::Place { destination, .. }) => Ok(*destination),
            _ => Err("not a place command".into()),
        }
    }

    /// Height of the grasp site when the held object is let go over `dest`.
    fn release_height(&self, dest: Destination) -> f64 {
        floor_height(dest) + self.grasp_offset + RELEASE_GAP
    }

    /// Where in a destination to let go: a spot's centre, or the free-most point of a bin.
    fn drop_point(&self, world: &World, dest: Destination, name: &str) -> Result<[f64; 2], String> {
        let layout = world.layout();
        let c = layout
            .destination_center(dest)
            .ok_or_else(|| format!("this layout has no place {:?}", dest.phrase()))?;
        let Destination::Receptacle(kind) = dest else {
            return Ok(c);
        };
        let ([hx, hy], _) = kind.inner_half_and_wall();
        let (ox, oy) = (hx * 0.45, hy * 0.45);
        let candidates = [
            [c[0], c[1]],
            [c[0] - ox, c[1] - oy],
            [c[0] + ox, c[1] + oy],
            [c[0] - ox, c[1] + oy],
            [c[0] + ox, c[1] - oy],
        ];
        let state = world.task_state();
        let others: Vec<[f64; 3]> = state
            .objects
            .iter()
            .filter(|o| o.name != name && layout.is_at(dest, o))
            .map(|o| o.pos)
            .collect();
        let clearance = |p: &[f64; 2]| {
            others
                .iter()
                .map(|o| ((o[0] - p[0]).powi(2) + (o[1] - p[1]).powi(2)).sqrt())
                .fold(f64::INFINITY, f64::min)
        };
        Ok(candidates
            .into_iter()
            .max_by(|a, b| clearance(a).total_cmp(&clearance(b)))
            .unwrap_or(c))
    }

    /// The direction the fingers should close along: across an elongated object's narrow side,
    /// or, for round objects, the direction with the most room for the open fingers, turning
    /// the wrist as little as that allows. Of an axis' two signs, the one nearer the current.
    fn finger_axis_for(&mut self, world: &World, spec: &ObjectSpec, obj: &ObjectState) -> [f64; 3] {
        let (_, m) = self.kin.forward(&self.last);
        let current = normalize2([m[0], m[3]]);
        let along = |yaw: f64| [-yaw.sin(), yaw.cos()];
        let axis = match spec.shape() {
            Shape::Box { half } if spec.shape().is_elongated() => {
                let narrow = if half[0] > half[1] { 0.0 } else { -FRAC_PI_2 };
                along(yaw_of(&obj.quat) + narrow)
            }
            Shape::Capsule { .. } => along(yaw_of(&obj.quat)),
            _ => {
                let state = world.task_state();
                let score = |a: [f64; 2]| {
                    let room = [1.0, -1.0]
                        .into_iter()
                        .map(|s| {
                            let p = [
                                obj.pos[0] + s * FINGER_REACH * a[0],
                                obj.pos[1] + s * FINGER_REACH * a[1],
                            ];
                            free_space(world, &state, p, &spec.name)
                        })
                        .fold(f64::INFINITY, f64::min);
                    let turn = (a[0] * current[0] + a[1] * current[1])
                        .abs()
                        .min(1.0)
                        .acos();
                    room.min(0.03) - 0.005 * turn
                };
                (0..12)
                    .map(|k| along(k as f64 * PI / 12.0))
                    .max_by(|a, b| score(*a).total_cmp(&score(*b)))
                    .unwrap_or(current)
            }
        };
        if axis[0] * current[0] + axis[1] * current[1] < 0.0 {
            [-axis[0], -axis[1], 0.0]
        } else {
            [axis[0], axis[1], 0.0]
        }
    }

    /// Solves IK along `points` (each seeded by the previous solution) and queues the motion.
    fn move_through(
        &mut self,
        points: &[[f64; 3]],
        finger_axis: [f64; 3],
        grip: [f64; 2],
        min_duration: f64,
    ) -> Result<(), String> {
        let mut seed = self.last;
        let mut waypoints = Vec::with_capacity(points.len());
        for p in points {
            let target = ToolTarget {
                pos: *p,
                finger_axis,
            };
            let (mut q, mut err) = self.kin.solve(&target, &seed);
            if err > IK_TOLERANCE {
                // From a pose no motion of its own left the arm in (a learned policy's), the
                // solver can settle in a poor local minimum: start it again from the working
                // posture.
                (q, err) = self.kin.solve(&target, &crate::scene::HOME);
            }
            if err > IK_TOLERANCE {
                return Err(format!(
                    "({:.3}, {:.3}, {:.3}) is out of reach (IK error {:.3} m)",
                    p[0], p[1], p[2], err
                ));
            }
            waypoints.push(q);
            seed = q;
        }
        self.queue
            .extend(trajectory::plan(self.last, &waypoints, grip, min_duration));
        self.last = seed;
        self.grip = grip[1];
        Ok(())
    }

    fn hold(&mut self, grip: [f64; 2], duration: f64) {
        self.queue
            .extend(trajectory::plan(self.last, &[self.last], grip, duration));
        self.grip = grip[1];
    }
}

impl Stage {
    /// Stages whose plan depends on where things are when they start.
    fn reads_world(&self) -> bool {
        !matches!(self, Stage::Close | Stage::Open)
    }

    fn checks_outcome(&self) -> bool {
        matches!(self, Stage::VerifyGrasp { .. } | Stage::VerifyPlace)
    }
}

/// Free room around a table point: distance to the nearest other object's footprint or wall.
fn free_space(world: &World, state: &TaskState, p: [f64; 2], except: &str) -> f64 {
    let obj_xy = state
        .object(except)
        .map(|o| [o.pos[0], o.pos[1]])
        .unwrap_or(p);
    let mut room = f64::INFINITY;
    for (spec, o) in world.layout().objects.iter().zip(&state.objects) {
        if o.name == except {
            continue;
        }
        let [hx, hy] = spec.shape().footprint_half(yaw_of(&o.quat));
        let dx = ((p[0] - o.pos[0]).abs() - hx).max(0.0);
        let dy = ((p[1] - o.pos[1]).abs() - hy).max(0.0);
        room = room.min((dx * dx + dy * dy).sqrt());
    }
    for r in &world.layout().receptacles {
        let ([hx, hy], wall) = r.kind.inner_half_and_wall();
        if wall <= 0.0 {
            continue;
        }
        let (dx, dy) = ((p[0] - r.pos[0]).abs(), (p[1] - r.pos[1]).abs());
        // A finger outside the walls of a bin that holds the object would close through a wall.
        let d = if dx < hx && dy < hy {
            (hx - dx).min(hy - dy)
        } else if inside_bin(r.pos, hx, hy, obj_xy) {
            0.0
        } else {
            let ox = (dx - hx).max(0.0);
            let oy = (dy - hy).max(0.0);
            (ox * ox + oy * oy).sqrt() - 0.008
        };
        room = room.min(d.max(0.0));
    }
    room
}

fn inside_bin(c: [f64; 2], hx: f64, hy: f64, p: [f64; 2]) -> bool {
    (p[0] - c[0]).abs() < hx && (p[1] - c[1]).abs() < hy
}

fn normalize2(a: [f64; 2]) -> [f64; 2] {
    let n = (a[0] * a[0] + a[1] * a[1]).sqrt().max(1e-12);
    [a[0] / n, a[1] / n]
}

/// The grasp site's height for grasping `obj`, and the object's bottom.
fn grasp_height(spec: &ObjectSpec, obj: &ObjectState) -> (f64, f64) {
    let bottom = obj.pos[2] - spec.shape().half_height();
    (
        obj.pos[2].max(bottom + FINGERTIP_BELOW_SITE + FINGERTIP_CLEARANCE),
        bottom,
    )
}

fn vertical(xy: [f64; 2], from: f64, to: f64, n: usize) -> Vec<[f64; 3]> {
    (1..=n)
        .map(|k| [xy[0], xy[1], from + (to - from) * k as f64 / n as f64])
        .collect()
}

/// Height of the surface a destination's objects rest on.
fn floor_height(dest: Destination) -> f64 {
    match dest {
        Destination::Receptacle(ReceptacleKind::SupplyBin) => SUPPLY_FLOOR,
        Destination::Receptacle(_) | Destination::Spot(Spot::OnMat) => 0.004,
        Destination::Spot(_) => 0.0,
    }
}

/// Rotation about the vertical of a (w, x, y, z) quaternion.
fn yaw_of(q: &[f64; 4]) -> f64 {
    let [w, x, y, z] = *q;
    (2.0 * (w * z + x * y)).atan2(1.0 - 2.0 * (y * y + z * z))
}
