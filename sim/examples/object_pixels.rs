//! What the objects of start scenes measure in each camera: projected box width and visible
//! pixels (those that change when the object is moved away, so the arm's occlusion counts).
//! `cargo run --release -p sim --example object_pixels -- SIZE FIRST_SEED COUNT [PNG_DIR]`
//! (with a folder, each task's first scene is written there from every camera).

use sim::scene::ALL_CAMERAS;
use sim::{Layout, TaskKind, World};

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let argv: Vec<String> = std::env::args().skip(1).collect();
    let png_dir = argv.get(3).map(std::path::PathBuf::from);
    let args: Vec<u64> = argv[..3]
        .iter()
        .map(|a| a.parse().expect("SIZE FIRST_SEED COUNT"))
        .collect();
    let (size, first, count) = (args[0] as u32, args[1], args[2]);
    for camera in ALL_CAMERAS {
        let (mut widths, mut visible, mut hidden, mut out, mut n) = (vec![], vec![], 0, 0, 0);
        for task in TaskKind::ALL {
            for seed in first..first + count {
                let layout = Layout::generate(task, seed);
                let mut w = World::from_layout(layout.clone())?;
                let with = w.render(camera, size, size)?;
                if let (Some(dir), true) = (&png_dir, seed == first) {
                    std::fs::create_dir_all(dir)?;
                    with.save_png(&dir.join(format!("{}-{camera}.png", task.name())))?;
                }
                for o in &layout.objects {
                    n += 1;
                    let Some(b) = w.object_box(camera, &o.name, size, size)? else {
                        out += 1;
                        continue;
                    };
                    let pos = w.task_state().object(&o.name).unwrap().pos;
                    w.set_object_pose(&o.name, [3.0, 3.0, -0.7])?;
                    let without = w.render(camera, size, size)?;
                    w.set_object_pose(&o.name, pos)?;
                    let changed = (0..(size * size) as usize)
                        .filter(|&i| {
                            (0..3)
                                .any(|c| with.data[3 * i + c].abs_diff(without.data[3 * i + c]) > 8)
                        })
                        .count();
                    widths.push(b.width());
                    visible.push(changed as f64);
                    hidden += (changed < 4) as usize;
                }
            }
        }
        let mut nz: Vec<f64> = visible.iter().copied().filter(|v| *v >= 4.0).collect();
        println!(
            "{camera:<12} {size} px, {n} objects: out of view {out}, hidden {hidden}; box width min {:.1} p10 {:.1} median {:.1}; visible px of the seen p10 {:.0} median {:.0}",
            quantile(&mut widths, 0.0),
            quantile(&mut widths, 0.1),
            quantile(&mut widths, 0.5),
            quantile(&mut nz, 0.1),
            quantile(&mut nz, 0.5),
        );
    }
    Ok(())
}
