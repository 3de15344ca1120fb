//! `cargo run --release -p low_level --example reference_check -- DIR`: the library side of
//! `pi0 reference-check DIR`, printing each output's max abs difference (exit 1 beyond 1e-4).

fn main() {
    let dir = std::env::args()
        .nth(1)
        .unwrap_or_else(|| "low_level/tests/data/pi0_reference".into());
    match low_level::tools::reference::check(std::path::Path::new(&dir)) {
        Ok(diffs) => {
            let mut bad = false;
            for d in &diffs {
                println!("{:40} max|diff| = {:.3e}", d.name, d.max_abs_diff);
                // NaN counts as a failure.
                bad |= d.max_abs_diff.is_nan() || d.max_abs_diff > 1e-4;
            }
            std::process::exit(bad as i32);
        }
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(2);
        }
    }
}
