//! Inverse kinematics of the grasp site by damped least squares on MuJoCo's Jacobian, run on a
//! scratch copy of the model so that the simulated robot is never disturbed.

use std::sync::Arc;

use mujoco_rs::prelude::*;

use crate::scene::{ARM_JOINTS, GRASP_SITE};

/// A grasp-site pose target: position, and the world direction the fingers close along
/// (the gripper's local x). The tool axis always points straight down.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ToolTarget {
    pub pos: [f64; 3],
    pub finger_axis: [f64; 3],
}

pub struct Kinematics {
    data: MjData<Arc<MjModel>>,
    site: usize,
    qpos: [usize; 6],
    dofs: [usize; 6],
    nv: usize,
}

/// DLS damping; large enough to stay smooth near singularities, small enough to converge fast.
const LAMBDA: f64 = 0.03;
const MAX_ITERS: usize = 200;
const POS_TOL: f64 = 5e-4;
const ROT_TOL: f64 = 5e-3;

impl Kinematics {
    pub fn new(model: Arc<MjModel>) -> Kinematics {
        let joint = |name: &str| {
            model
                .name_to_id(MjtObjBase::mjOBJ_JOINT, name)
                .expect("arm joints exist in every scene")
        };
        let mut qpos = [0; 6];
        let mut dofs = [0; 6];
        for (i, (name, _)) in ARM_JOINTS.iter().enumerate() {
            let j = joint(name);
            qpos[i] = model.jnt_qposadr()[j] as usize;
            dofs[i] = model.jnt_dofadr()[j] as usize;
        }
        let site = model
            .name_to_id(MjtObjBase::mjOBJ_SITE, GRASP_SITE)
            .expect("grasp site exists in every scene");
        let nv = model.ffi().nv as usize;
        Kinematics {
            data: MjData::new(model),
            site,
            qpos,
            dofs,
            nv,
        }
    }

    fn set(&mut self, q: &[f64; 6]) {
        let qpos = self.data.qpos_mut();
        for i in 0..6 {
            qpos[self.qpos[i]] = q[i];
        }
        self.data.kinematics();
        self.data.com_pos();
    }

    /// Grasp-site position and rotation matrix (row-major) at joint positions `q`.
    pub fn forward(&mut self, q: &[f64; 6]) -> ([f64; 3], [f64; 9]) {
        self.set(q);
        (
            self.data.site_xpos()[self.site],
            self.data.site_xmat()[self.site],
        )
    }

    /// Joint positions that put the grasp site at `target`, starting the search from `seed`.
    /// Returns the solution and its final position error in metres.
    // Index loops here read as the Jacobian's rows and columns do.
    #[allow(clippy::needless_range_loop)]
    pub fn solve(&mut self, target: &ToolTarget, seed: &[f64; 6]) -> ([f64; 6], f64) {
        let want = desired_rotation(target.finger_axis);
        let mut q = *seed;
        let mut pos_err = f64::INFINITY;
        for _ in 0..MAX_ITERS {
            let (p, m) = self.forward(&q);
            let ep = [
                target.pos[0] - p[0],
                target.pos[1] - p[1],
                target.pos[2] - p[2],
            ];
            let er = rotation_error(&want, &m);
            pos_err = norm(ep);
            if pos_err < POS_TOL && norm(er) < ROT_TOL {
                break;
            }
            let (jp, jr) = self.data.jac_site(true, true, self.site);
            let mut j = [[0f64; 6]; 6];
            for c in 0..6 {
                let d = self.dofs[c];
                for r in 0..3 {
                    j[r][c] = jp[r * self.nv + d];
                    j[r + 3][c] = jr[r * self.nv + d];
                }
            }
            let e = [ep[0], ep[1], ep[2], er[0], er[1], er[2]];
            let dq = dls_step(&j, &e, LAMBDA);
            let step_norm = norm6(&dq);
            // Cap each step so that a far target is approached along a smooth path.
            let scale = if step_norm > 0.3 {
                0.3 / step_norm
            } else {
                1.0
            };
            for i in 0..6 {
                let limit = ARM_JOINTS[i].1;
                q[i] = (q[i] + scale * dq[i]).clamp(-limit, limit);
            }
        }
        (q, pos_err)
    }
}

/// Rotation whose columns are the gripper's local axes in the world: x along the fingers' closing
/// direction, y (the tool axis) straight down, z = x × y.
fn desired_rotation(finger_axis: [f64; 3]) -> [[f64; 3]; 3] {
    let x = normalize([finger_axis[0], finger_axis[1], 0.0]);
    let y = [0.0, 0.0, -1.0];
    let z = cross(x, y);
    // Rows of the matrix; column k is local axis k.
    [[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]]
}

/// Axis-angle error (world frame) taking the current rotation `m` (row-major) to `want`:
/// 0.5 * sum_k (current_k × want_k), accurate for small errors and well-signed for large ones.
fn rotation_error(want: &[[f64; 3]; 3], m: &[f64; 9]) -> [f64; 3] {
    let mut e = [0.0; 3];
    for k in 0..3 {
        let cur = [m[k], m[3 + k], m[6 + k]];
        let des = [want[0][k], want[1][k], want[2][k]];
        let c = cross(cur, des);
        for i in 0..3 {
            e[i] += 0.5 * c[i];
        }
    }
    e
}

/// dq = Jᵀ (J Jᵀ + λ² I)⁻¹ e.
fn dls_step(j: &[[f64; 6]; 6], e: &[f64; 6], lambda: f64) -> [f64; 6] {
    let mut a = [[0f64; 6]; 6];
    for r in 0..6 {
        for c in 0..6 {
            a[r][c] = (0..6).map(|k| j[r][k] * j[c][k]).sum::<f64>();
        }
        a[r][r] += lambda * lambda;
    }
    let y = solve6(a, *e);
    let mut dq = [0f64; 6];
    for c in 0..6 {
        dq[c] = (0..6).map(|r| j[r][c] * y[r]).sum();
    }
    dq
}

/// Gaussian elimination with partial pivoting; the matrix is symmetric positive definite.
#[allow(clippy::needless_range_loop)] // the row operations read as they are written on paper
fn solve6(mut a: [[f64; 6]; 6], mut b: [f64; 6]) -> [f64; 6] {
    for col in 0..6 {
        let piv = (col..6)
            .max_by(|&i, &k| a[i][col].abs().total_cmp(&a[k][col].abs()))
            .unwrap_or(col);
        a.swap(col, piv);
        b.swap(col, piv);
        let d = a[col][col];
        for row in col + 1..6 {
            let f = a[row][col] / d;
            for k in col..6 {
                a[row][k] -= f * a[col][k];
            }
            b[row] -= f * b[col];
        }
    }
    let mut x = [0f64; 6];
    for row in (0..6).rev() {
        let s: f64 = (row + 1..6).map(|k| a[row][k] * x[k]).sum();
        x[row] = (b[row] - s) / a[row][row];
    }
    x
}

pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn norm(a: [f64; 3]) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

fn norm6(a: &[f64; 6]) -> f64 {
    a.iter().map(|v| v * v).sum::<f64>().sqrt()
}

fn normalize(a: [f64; 3]) -> [f64; 3] {
    let n = norm(a).max(1e-12);
    [a[0] / n, a[1] / n, a[2] / n]
}
