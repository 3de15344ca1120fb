//! `cargo run --release -p low_level --example bench_policy -- [small|pi0|all] [iters] [f32|bf16]`:
//! prints the π0 policy latency table (random weights, f32 and bf16, or the one named).

use low_level::tools::bench;
use low_level::{Pi0Config, WeightDtype};

fn main() -> Result<(), low_level::Error> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let which = args.first().map(String::as_str).unwrap_or("all");
    let iters: usize = args.get(1).and_then(|s| s.parse().ok()).unwrap_or(3);
    let dtypes = match args.get(2) {
        None => vec![WeightDtype::F32, WeightDtype::Bf16],
        Some(d) => vec![d.parse::<WeightDtype>()?],
    };
    let mut rows = Vec::new();
    let presets: Vec<&str> = match which {
        "all" => vec!["small", "pi0"],
        other => vec![other],
    };
    for name in presets {
        let cfg = Pi0Config::preset(name)?;
        for &dtype in &dtypes {
            let n = if name == "pi0" { iters.min(2) } else { iters };
            let r = bench::policy(name, &cfg, dtype, n, bench::Observed::full(&cfg))?;
            eprintln!(
                "{}",
                bench::format_table(std::slice::from_ref(&r), 0.0)
                    .lines()
                    .nth(1)
                    .unwrap_or("")
            );
            rows.push(r);
        }
    }
    let gf = bench::matmul_gflops(2048)?;
    print!("{}", bench::format_table(&rows, gf));
    Ok(())
}
