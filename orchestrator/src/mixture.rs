//! The VLM pre-training mixture's labels from the simulator: for a frame of a world, the facts
//! `planner::vlm::mixture` makes questions of, read from the privileged state and projected
//! through each camera (`sim::camera`). The frames themselves are observations as π0 gets them.

use std::collections::BTreeMap;

use planner::vlm::mixture::{FrameFacts, ObjectFacts};
use sim::{Colour, World};

/// `[y_min, x_min, y_max, x_max]` of a pixel box as fractions of a `size` px image.
fn frac_box(b: &sim::PixelBox, size: u32) -> [f64; 4] {
    let s = size as f64;
    [b.y_min / s, b.x_min / s, b.y_max / s, b.x_max / s]
}

/// `[y, x]` of a point as fractions, when it lands inside the image.
fn frac_point(cam: &sim::Pinhole, p: [f64; 3], size: u32) -> Option<[f64; 2]> {
    let [x, y] = cam.project(p, size, size)?;
    let s = size as f64;
    ((0.0..s).contains(&x) && (0.0..s).contains(&y)).then(|| [y / s, x / s])
}

/// The facts of `world` now, for frame `frame` of the mixture rendered from `cameras` at `size`
/// px, with the commands `issued` so far; `decision`: the last of them has just ended.
pub fn frame_facts(
    world: &World,
    cameras: &[String],
    frame: usize,
    size: u32,
    issued: &[planner::Issued],
    decision: bool,
) -> Result<FrameFacts, sim::SimError> {
    let layout = world.layout();
    let state = world.task_state();
    let cams: Vec<(String, sim::Pinhole)> = cameras
        .iter()
        .map(|c| Ok((c.to_string(), world.camera(c)?)))
        .collect::<Result<_, sim::SimError>>()?;
    let mut objects = Vec::with_capacity(layout.objects.len());
    for (spec, obj) in layout.objects.iter().zip(&state.objects) {
        let mut boxes = BTreeMap::new();
        let mut centres = BTreeMap::new();
        for (name, cam) in &cams {
            let b = world.object_box(name, &spec.name, size, size)?;
            boxes.insert(name.clone(), b.map(|b| frac_box(&b, size)));
            centres.insert(name.clone(), frac_point(cam, obj.pos, size));
        }
        let at = layout
            .destinations()
            .into_iter()
            .find(|d| layout.is_at(*d, obj))
            .map(destination_words);
        objects.push(ObjectFacts {
            name: spec.name.clone(),
            boxes,
            centres,
            at,
        });
    }
    // Objects of this scene's kinds in colours it does not have: `detect` must answer `none`.
    let mut absent = Vec::new();
    for spec in &layout.objects {
        for c in Colour::ALL {
            let name = format!("{} {}", c.name(), spec.kind.name());
            if layout.object(&name).is_none() && !absent.contains(&name) {
                absent.push(name);
            }
        }
    }
    let g = state.gripper_pos;
    let nearest = state
        .objects
        .iter()
        .min_by(|a, b| dist2(a.pos, g).total_cmp(&dist2(b.pos, g)))
        .map(|o| o.name.clone());
    Ok(FrameFacts {
        frame,
        task: layout.prompt().to_string(),
        seed: layout.seed,
        tick: world.tick(),
        objects,
        absent,
        gripper: cams
            .iter()
            .map(|(n, cam)| (n.clone(), frac_point(cam, g, size)))
            .collect(),
        held: state.held().map(|o| o.name.clone()),
        nearest,
        issued: issued.to_vec(),
        decision,
        last: None,
        next: world
            .oracle_next()
            .map_or_else(|| planner::vlm::text::DONE.to_string(), |c| c.to_string()),
        destinations: layout
            .destinations()
            .into_iter()
            .map(destination_words)
            .collect(),
    })
}

/// A destination as an answer names it: `dish bin`, `to the left of the mat`.
fn destination_words(d: sim::Destination) -> String {
    planner::vlm::progress::destination_words(&d.phrase()).to_string()
}

fn dist2(a: [f64; 3], b: [f64; 3]) -> f64 {
    (0..3).map(|i| (a[i] - b[i]).powi(2)).sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_fresh_scene_has_every_object_on_the_table_and_the_first_pick_next() {
        let world = World::new("bussing", 7).unwrap();
        let cameras: Vec<String> = sim::scene::ALL_CAMERAS.map(String::from).to_vec();
        let f = frame_facts(&world, &cameras, 0, 96, &[], true).unwrap();
        assert_eq!(f.objects.len(), world.layout().objects.len());
        assert!(f.objects.iter().all(|o| o.at.is_none()), "{f:?}");
        assert_eq!(f.held, None);
        assert_eq!(f.next, world.layout().oracle_plan()[0].to_string());
        assert!(
            f.destinations.contains(&"dish bin".to_string()),
            "{:?}",
            f.destinations
        );
        // Both base cameras frame the whole table: every object has a box there, and its
        // centre is inside it; the table view shows it larger.
        for o in &f.objects {
            assert_eq!(o.boxes.len(), 3, "{o:?}");
            for cam in ["base_0_rgb", "base_1_rgb"] {
                let b = o.boxes[cam].unwrap_or_else(|| panic!("{} out of view in {cam}", o.name));
                let c = o.centres[cam].unwrap();
                assert!(
                    b[0] <= c[0] && c[0] <= b[2] && b[1] <= c[1] && c[1] <= b[3],
                    "{o:?}"
                );
            }
            let width = |cam: &str| o.boxes[cam].map(|b| b[3] - b[1]).unwrap();
            assert!(width("base_1_rgb") > width("base_0_rgb"), "{o:?}");
        }
        assert!(
            !f.absent.is_empty() && f.absent.iter().all(|a| world.layout().object(a).is_none())
        );
    }
}
