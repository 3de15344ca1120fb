//! Smooth joint-space trajectories sampled at the control rate: a polyline through IK waypoints,
//! traversed with a minimum-jerk time law, slow enough that no joint exceeds its speed limit.

use crate::scene::ARM_MAX_VELOCITY;
use crate::world::CONTROL_HZ;

/// The peak speed of a minimum-jerk profile is 1.875x its mean speed.
const MIN_JERK_PEAK: f64 = 1.875;
/// Share of the joint speed limit the expert plans for, leaving the servo some headroom.
const SPEED_SHARE: f64 = 0.6;

/// Min-jerk position law on [0, 1].
fn min_jerk(s: f64) -> f64 {
    let s = s.clamp(0.0, 1.0);
    s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)
}

/// Samples joint targets (6 joints + gripper) from `start` through `waypoints`, lasting at least
/// `min_duration` seconds; the gripper moves linearly from `grip[0]` to `grip[1]`.
pub fn plan(
    start: [f64; 6],
    waypoints: &[[f64; 6]],
    grip: [f64; 2],
    min_duration: f64,
) -> Vec<[f32; 7]> {
    let mut points = Vec::with_capacity(waypoints.len() + 1);
    points.push(start);
    points.extend_from_slice(waypoints);
    // Cumulative path length per joint, in the max-norm that the speed limit is stated in.
    let mut cum = vec![0.0];
    for w in points.windows(2) {
        let d = (0..6)
            .map(|i| (w[1][i] - w[0][i]).abs())
            .fold(0.0, f64::max);
        cum.push(cum.last().copied().unwrap_or(0.0) + d);
    }
    let length = *cum.last().unwrap_or(&0.0);
    let duration = (length * MIN_JERK_PEAK / (ARM_MAX_VELOCITY * SPEED_SHARE)).max(min_duration);
    let ticks = (duration * CONTROL_HZ).ceil().max(1.0) as usize;
    (1..=ticks)
        .map(|k| {
            let s = min_jerk(k as f64 / ticks as f64);
            let q = point_at(&points, &cum, s * length);
            let g = grip[0] + (grip[1] - grip[0]) * (k as f64 / ticks as f64);
            [
                q[0] as f32,
                q[1] as f32,
                q[2] as f32,
                q[3] as f32,
                q[4] as f32,
                q[5] as f32,
                g as f32,
            ]
        })
        .collect()
}

fn point_at(points: &[[f64; 6]], cum: &[f64], at: f64) -> [f64; 6] {
    for i in 1..points.len() {
        if at <= cum[i] || i == points.len() - 1 {
            let seg = cum[i] - cum[i - 1];
            let u = if seg > 1e-12 {
                ((at - cum[i - 1]) / seg).clamp(0.0, 1.0)
            } else {
                1.0
            };
            let mut q = [0.0; 6];
            for j in 0..6 {
                q[j] = points[i - 1][j] + u * (points[i][j] - points[i - 1][j]);
            }
            return q;
        }
    }
    points[0]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn respects_the_speed_limit_and_ends_on_target() {
        let start = [0.0; 6];
        let goal = [1.5, -0.7, 0.3, 0.0, 2.0, -1.0];
        let traj = plan(start, &[goal], [0.0, 1.0], 0.2);
        let mut prev = start;
        for a in &traj {
            for j in 0..6 {
                let v = (a[j] as f64 - prev[j]).abs() * CONTROL_HZ;
                assert!(v <= ARM_MAX_VELOCITY, "joint {j} at {v} rad/s");
                prev[j] = a[j] as f64;
            }
        }
        let last = traj.last().unwrap();
        for j in 0..6 {
            assert!((last[j] as f64 - goal[j]).abs() < 1e-5);
        }
        assert_eq!(last[6], 1.0);
    }

    #[test]
    fn holds_for_the_minimum_duration() {
        let traj = plan([0.1; 6], &[[0.1; 6]], [1.0, 0.0], 0.5);
        assert_eq!(traj.len(), 10);
        assert!(traj.iter().all(|a| (a[0] - 0.1).abs() < 1e-7));
    }
}
