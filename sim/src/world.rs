//! `World`: one task layout simulated in MuJoCo, driven at the 20 Hz control rate.
//!
//! State and action are 7-dim: 6 joint positions (rad) and the gripper (0 = open, 1 = closed).
//! An action is a set of position targets, held for one control period (25 physics steps of 2 ms).

use std::collections::HashMap;
use std::sync::Arc;

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

use crate::camera::{Pinhole, PixelBox};
use crate::error::SimError;
use crate::scene::{self, ALL_CAMERAS, ARM_JOINTS, CAMERAS, FINGER_TRAVEL, HOME, MAX_IMAGE_SIZE};
use crate::task::{Command, Layout, ObjectState, Outcome, TaskKind, TaskState};

pub const STATE_DIM: usize = 7;
pub const ACTION_DIM: usize = 7;
pub const CONTROL_HZ: f64 = 20.0;
/// Physics steps per control tick: 50 ms / `scene::PHYSICS_DT`.
pub const SUBSTEPS: usize = 25;
/// Physics time let pass before the first observation, so that objects rest on the table.
const SETTLE_STEPS: usize = 150;

/// An RGB image, row-major, 3 bytes a pixel.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub data: Vec<u8>,
}

impl Image {
    /// Encodes as PNG.
    pub fn to_png(&self) -> Vec<u8> {
        let mut out = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut out, self.width, self.height);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.set_compression(png::Compression::Fast);
            // Writing into a Vec cannot fail, and the size matches by construction.
            let mut w = enc.write_header().expect("PNG header to memory");
            w.write_image_data(&self.data).expect("PNG data to memory");
        }
        out
    }

    pub fn save_png(&self, path: &std::path::Path) -> Result<(), SimError> {
        std::fs::write(path, self.to_png()).map_err(|source| SimError::Io {
            path: path.display().to_string(),
            source,
        })
    }
}

/// What the robot perceives: one image per camera and the proprioceptive state.
#[derive(Debug, Clone)]
pub struct Observation {
    /// (camera name, image), in the order they were asked for (`scene::CAMERAS` by default).
    pub images: Vec<(String, Image)>,
    pub state: [f32; STATE_DIM],
}

impl Observation {
    pub fn image(&self, camera: &str) -> Option<&Image> {
        self.images
            .iter()
            .find(|(n, _)| n == camera)
            .map(|(_, i)| i)
    }
}

/// Indices into MuJoCo's arrays, looked up once.
#[derive(Debug, Clone)]
struct Ids {
    arm_qpos: [usize; 6],
    finger_qpos: [usize; 2],
    grasp_site: usize,
    finger_geoms: [usize; 2],
    /// (free joint qpos address, geom id) per layout object.
    objects: Vec<(usize, usize)>,
    /// MuJoCo ids of `scene::ALL_CAMERAS`.
    cameras: [usize; ALL_CAMERAS.len()],
}

pub struct World {
    layout: Layout,
    data: MjData<Arc<MjModel>>,
    ids: Ids,
    /// Renderers by image size, made on first use (each is its own offscreen GL context).
    renderers: HashMap<(u32, u32), MjRenderer>,
    tick: u64,
}

impl std::fmt::Debug for World {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("World")
            .field("task", &self.layout.task)
            .field("seed", &self.layout.seed)
            .field("tick", &self.tick)
            .finish()
    }
}

impl World {
    /// A fresh world for `task` ("bussing", "table_setting", "grocery_bagging") and `seed`.
    pub fn new(task: &str, seed: u64) -> Result<World, SimError> {
        let task: TaskKind = task.parse()?;
        Self::from_layout(Layout::generate(task, seed))
    }

    pub fn from_layout(layout: Layout) -> Result<World, SimError> {
        let xml = scene::mjcf(&layout);
        let model =
            Arc::new(MjModel::from_xml_string(&xml).map_err(|e| SimError::Model(e.to_string()))?);
        let ids = Self::lookup(&model, &layout)?;
        let mut data = MjData::new(model);
        for (i, q) in HOME.iter().enumerate() {
            data.qpos_mut()[ids.arm_qpos[i]] = *q;
        }
        let mut world = World {
            layout,
            data,
            ids,
            renderers: HashMap::new(),
            tick: 0,
        };
        world.set_targets(&HOME, 0.0);
        for _ in 0..SETTLE_STEPS {
            world.data.step();
        }
        world.data.forward();
        Ok(world)
    }

    fn lookup(model: &MjModel, layout: &Layout) -> Result<Ids, SimError> {
        let id = |kind: MjtObjBase, name: &str| {
            model
                .name_to_id(kind, name)
                .ok_or_else(|| SimError::Model(format!("scene has no {kind:?} named {name}")))
        };
        let qadr = |joint: usize| model.jnt_qposadr()[joint] as usize;
        let mut arm_qpos = [0; 6];
        for (i, (name, _)) in ARM_JOINTS.iter().enumerate() {
            arm_qpos[i] = qadr(id(MjtObjBase::mjOBJ_JOINT, name)?);
        }
        let objects = (0..layout.objects.len())
            .map(|i| {
                Ok((
                    qadr(id(MjtObjBase::mjOBJ_JOINT, &format!("obj{i}_joint"))?),
                    id(MjtObjBase::mjOBJ_GEOM, &format!("obj{i}_geom"))?,
                ))
            })
            .collect::<Result<Vec<_>, SimError>>()?;
        Ok(Ids {
            arm_qpos,
            finger_qpos: [
                qadr(id(MjtObjBase::mjOBJ_JOINT, "finger_left")?),
                qadr(id(MjtObjBase::mjOBJ_JOINT, "finger_right")?),
            ],
            grasp_site: id(MjtObjBase::mjOBJ_SITE, scene::GRASP_SITE)?,
            finger_geoms: [
                id(MjtObjBase::mjOBJ_GEOM, scene::FINGER_GEOMS[0])?,
                id(MjtObjBase::mjOBJ_GEOM, scene::FINGER_GEOMS[1])?,
            ],
            objects,
            cameras: [
                id(MjtObjBase::mjOBJ_CAMERA, ALL_CAMERAS[0])?,
                id(MjtObjBase::mjOBJ_CAMERA, ALL_CAMERAS[1])?,
                id(MjtObjBase::mjOBJ_CAMERA, ALL_CAMERAS[2])?,
            ],
        })
    }

    pub fn layout(&self) -> &Layout {
        &self.layout
    }

    pub fn task(&self) -> TaskKind {
        self.layout.task
    }

    pub fn prompt(&self) -> &'static str {
        self.layout.prompt()
    }

    /// Control ticks since the start.
    pub fn tick(&self) -> u64 {
        self.tick
    }

    /// Simulated time in seconds.
    pub fn time(&self) -> f64 {
        self.data.time()
    }

    /// The proprioceptive state: 6 joint positions and the gripper closure in [0, 1].
    pub fn state(&self) -> [f32; STATE_DIM] {
        let q = self.data.qpos();
        let mut s = [0f32; STATE_DIM];
        for i in 0..6 {
            s[i] = q[self.ids.arm_qpos[i]] as f32;
        }
        s[6] = (self.finger_closure() as f32).clamp(0.0, 1.0);
        s
    }

    fn finger_closure(&self) -> f64 {
        let q = self.data.qpos();
        (q[self.ids.finger_qpos[0]] + q[self.ids.finger_qpos[1]]) / (2.0 * FINGER_TRAVEL)
    }

    /// Renders the default cameras (`scene::CAMERAS`) at `width` x `height` and reads the state.
    pub fn observe(&mut self, width: u32, height: u32) -> Result<Observation, SimError> {
        self.observe_cameras(&CAMERAS, width, height)
    }

    /// Renders `cameras` (names of `scene::ALL_CAMERAS`), in that order, and reads the state.
    pub fn observe_cameras(
        &mut self,
        cameras: &[impl AsRef<str>],
        width: u32,
        height: u32,
    ) -> Result<Observation, SimError> {
        let mut images = Vec::with_capacity(cameras.len());
        for cam in cameras {
            let cam = cam.as_ref();
            images.push((cam.to_string(), self.render(cam, width, height)?));
        }
        Ok(Observation {
            images,
            state: self.state(),
        })
    }

    /// Renders one camera.
    pub fn render(&mut self, camera: &str, width: u32, height: u32) -> Result<Image, SimError> {
        let cam_index = ALL_CAMERAS
            .iter()
            .position(|c| *c == camera)
            .ok_or_else(|| SimError::UnknownCamera(camera.to_string()))?;
        if width == 0 || height == 0 {
            return Err(SimError::ImageEmpty { width, height });
        }
        if width > MAX_IMAGE_SIZE || height > MAX_IMAGE_SIZE {
            return Err(SimError::ImageTooLarge {
                width,
                height,
                max: MAX_IMAGE_SIZE,
            });
        }
        let renderer = match self.renderers.entry((width, height)) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => e.insert(
                MjRenderer::builder()
                    .width(width)
                    .height(height)
                    .num_visual_internal_geom(0)
                    .build(self.data.model())
                    .map_err(|err| SimError::Render(err.to_string()))?,
            ),
        };
        renderer.set_camera(MjvCamera::new_fixed(self.ids.cameras[cam_index]));
        renderer
            .sync_data(&mut self.data)
            .map_err(|e| SimError::Render(e.to_string()))?;
        renderer
            .render()
            .map_err(|e| SimError::Render(e.to_string()))?;
        let data = renderer
            .rgb_flat()
            .ok_or_else(|| SimError::Render("RGB rendering is disabled".into()))?
            .to_vec();
        Ok(Image {
            width,
            height,
            data,
        })
    }

    /// Applies one action (6 joint targets in rad, gripper 0..1) for one control period.
    /// Targets beyond the joint limits are clamped, as a robot's controller would.
    pub fn step(&mut self, action: &[f32]) -> Result<(), SimError> {
        if action.len() != ACTION_DIM {
            return Err(SimError::ActionLength {
                got: action.len(),
                expected: ACTION_DIM,
            });
        }
        if let Some((index, &value)) = action.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(SimError::ActionNotFinite { index, value });
        }
        let mut joints = [0f64; 6];
        for i in 0..6 {
            let limit = ARM_JOINTS[i].1;
            joints[i] = (action[i] as f64).clamp(-limit, limit);
        }
        self.set_targets(&joints, (action[6] as f64).clamp(0.0, 1.0));
        for _ in 0..SUBSTEPS {
            self.data.step();
        }
        self.tick += 1;
        Ok(())
    }

    fn set_targets(&mut self, joints: &[f64; 6], gripper: f64) {
        let ctrl = self.data.ctrl_mut();
        ctrl[..6].copy_from_slice(joints);
        ctrl[6] = gripper * FINGER_TRAVEL;
    }

    /// Privileged object poses, the grasp point and the gripper closure.
    pub fn task_state(&self) -> TaskState {
        let q = self.data.qpos();
        let held = self.held_geoms();
        let objects = self
            .layout
            .objects
            .iter()
            .zip(&self.ids.objects)
            .map(|(spec, &(adr, geom))| ObjectState {
                name: spec.name.clone(),
                pos: [q[adr], q[adr + 1], q[adr + 2]],
                quat: [q[adr + 3], q[adr + 4], q[adr + 5], q[adr + 6]],
                held: held.contains(&geom),
            })
            .collect();
        TaskState {
            objects,
            gripper_pos: self.data.site_xpos()[self.ids.grasp_site],
            gripper: self.finger_closure().clamp(0.0, 1.0),
        }
    }

    /// Geoms touched by both finger pads at once.
    fn held_geoms(&self) -> Vec<usize> {
        let [left, right] = self.ids.finger_geoms;
        let mut touch: HashMap<usize, [bool; 2]> = HashMap::new();
        for c in self.data.contact() {
            let (a, b) = (c.geom[0] as usize, c.geom[1] as usize);
            for (finger, other) in [(a, b), (b, a)] {
                if finger == left {
                    touch.entry(other).or_default()[0] = true;
                } else if finger == right {
                    touch.entry(other).or_default()[1] = true;
                }
            }
        }
        touch
            .into_iter()
            .filter(|(_, [l, r])| *l && *r)
            .map(|(g, _)| g)
            .collect()
    }

    /// The per-episode score of the current scene.
    pub fn score(&self) -> f64 {
        self.layout.score(&self.task_state())
    }

    /// The oracle's next correct command, `None` once the task is complete.
    pub fn oracle_next(&self) -> Option<Command> {
        self.layout.oracle_next(&self.task_state())
    }

    /// What `cmd`, issued when the scene was `start`, has achieved so far.
    pub fn outcome(&self, cmd: &Command, start: &TaskState) -> Outcome {
        self.layout.outcome(cmd, start, &self.task_state())
    }

    /// The index of a layout object, or an error naming the scene's objects.
    fn object_index(&self, name: &str) -> Result<usize, SimError> {
        let objects = &self.layout.objects;
        objects
            .iter()
            .position(|o| o.name == name)
            .ok_or_else(|| SimError::UnknownObject {
                name: name.to_string(),
                known: objects
                    .iter()
                    .map(|o| o.name.as_str())
                    .collect::<Vec<_>>()
                    .join(", "),
            })
    }

    /// Moves an object to a pose, at rest (for tests and hand-placed configurations).
    pub fn set_object_pose(&mut self, name: &str, pos: [f64; 3]) -> Result<(), SimError> {
        let index = self.object_index(name)?;
        let adr = self.ids.objects[index].0;
        let model = self.data.model_clone();
        let dof = model.jnt_dofadr()[model
            .name_to_id(MjtObjBase::mjOBJ_JOINT, &format!("obj{index}_joint"))
            .expect("looked up at construction")] as usize;
        let q = self.data.qpos_mut();
        q[adr..adr + 3].copy_from_slice(&pos);
        self.data.qvel_mut()[dof..dof + 6].fill(0.0);
        self.data.forward();
        Ok(())
    }

    /// A camera's pose now, as it renders (the wrist camera moves with the arm).
    pub fn camera(&self, name: &str) -> Result<Pinhole, SimError> {
        let i = ALL_CAMERAS
            .iter()
            .position(|c| *c == name)
            .ok_or_else(|| SimError::UnknownCamera(name.to_string()))?;
        let id = self.ids.cameras[i];
        Ok(Pinhole {
            pos: self.data.cam_xpos()[id],
            xmat: self.data.cam_xmat()[id],
            fovy: self.data.model().cam_fovy()[id],
        })
    }

    /// Points on an object's surface, in world coordinates, that bound its silhouette from
    /// any viewpoint: a box's corners, a cylinder's rims, and a sphere or capsule sampled
    /// every 15 degrees (its outline is then found to a fraction of a pixel).
    pub fn object_surface(&self, name: &str) -> Result<Vec<[f64; 3]>, SimError> {
        let index = self.object_index(name)?;
        let geom = self.ids.objects[index].1;
        let model = self.data.model();
        let size = model.geom_size()[geom];
        let (pos, m) = (self.data.geom_xpos()[geom], self.data.geom_xmat()[geom]);
        let ring = |r: f64, z: f64| {
            (0..24).map(move |k| {
                let a = k as f64 * std::f64::consts::PI / 12.0;
                [r * a.cos(), r * a.sin(), z]
            })
        };
        // Sphere samples: rings at every 15 degrees of latitude, and the poles.
        let ball = |r: f64, z: f64| {
            (1..12)
                .flat_map(move |i| {
                    let lat = -std::f64::consts::FRAC_PI_2 + i as f64 * std::f64::consts::PI / 12.0;
                    ring(r * lat.cos(), z + r * lat.sin())
                })
                .chain([[0.0, 0.0, z + r], [0.0, 0.0, z - r]])
        };
        let local: Vec<[f64; 3]> = match model.geom_type()[geom] {
            MjtGeomBase::mjGEOM_BOX => (0..8)
                .map(|k| std::array::from_fn(|a| if k >> a & 1 == 1 { size[a] } else { -size[a] }))
                .collect(),
            MjtGeomBase::mjGEOM_CYLINDER => ring(size[0], size[1])
                .chain(ring(size[0], -size[1]))
                .collect(),
            MjtGeomBase::mjGEOM_CAPSULE => ball(size[0], size[1])
                .chain(ball(size[0], -size[1]))
                .collect(),
            MjtGeomBase::mjGEOM_SPHERE => ball(size[0], 0.0).collect(),
            // Anything else: the corners of MuJoCo's bounding box in the geom's frame.
            _ => {
                let aabb = model.geom_aabb()[geom];
                (0..8)
                    .map(|k| {
                        std::array::from_fn(|a| {
                            let sign = if k >> a & 1 == 1 { 1.0 } else { -1.0 };
                            aabb[a] + sign * aabb[3 + a]
                        })
                    })
                    .collect()
            }
        };
        Ok(local
            .iter()
            .map(|l| {
                std::array::from_fn(|r| {
                    pos[r] + m[3 * r] * l[0] + m[3 * r + 1] * l[1] + m[3 * r + 2] * l[2]
                })
            })
            .collect())
    }

    /// An object's box in a camera's `width` x `height` image, clipped to it; `None` when it is
    /// out of view (behind the camera or wholly outside the image). Occlusion is not judged.
    pub fn object_box(
        &self,
        camera: &str,
        object: &str,
        width: u32,
        height: u32,
    ) -> Result<Option<PixelBox>, SimError> {
        let cam = self.camera(camera)?;
        let surface = self.object_surface(object)?;
        Ok(cam
            .bound(&surface, width, height)
            .and_then(|b| b.clipped(width, height)))
    }

    /// The compiled model, for kinematics on a scratch copy (the expert's IK).
    pub(crate) fn model(&self) -> Arc<MjModel> {
        self.data.model_clone()
    }

    /// The joint targets the arm was last commanded (what a new trajectory continues from).
    pub fn commanded(&self) -> [f32; ACTION_DIM] {
        let ctrl = self.data.ctrl();
        let mut a = [0f32; ACTION_DIM];
        for i in 0..6 {
            a[i] = ctrl[i] as f32;
        }
        a[6] = (ctrl[6] / FINGER_TRAVEL) as f32;
        a
    }
}
