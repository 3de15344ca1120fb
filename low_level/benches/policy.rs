//! `cargo bench -p low_level [-- small|pi0|all [ITERS]]`: the π0 policy latency table
//! (random weights, f32 and bf16), as `pi0 bench policy` prints it. Defaults to the
//! small preset; the 3.3B preset needs ~14 GB of RAM in f32.

use low_level::tools::bench;
use low_level::{Pi0Config, WeightDtype};

fn main() -> Result<(), low_level::Error> {
    // cargo passes `--bench`; the rest are ours.
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let which = args.first().map(String::as_str).unwrap_or("small");
    let iters: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(5);
    let presets: Vec<&str> = match which {
        "all" => vec!["small", "pi0"],
        other => vec![other],
    };
    let mut rows = Vec::new();
    for name in presets {
        let cfg = Pi0Config::preset(name)?;
        for dtype in [WeightDtype::F32, WeightDtype::Bf16] {
            let n = if name == "pi0" { iters.min(2) } else { iters };
            rows.push(bench::policy(
                name,
                &cfg,
                dtype,
                n,
                bench::Observed::full(&cfg),
            )?);
        }
    }
    print!(
        "{}",
        bench::format_table(&rows, bench::matmul_gflops(2048)?)
    );
    Ok(())
}
